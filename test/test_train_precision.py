"""Training precision: the --precision flag (and deprecated --amp), auto, and a bf16 step."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest
import torch

from dad_ros.errors import ConfigError
from dad_ros.model import build_model
from dad_ros.model import precision as model_precision
from dad_ros.train.config import AMP_NOTE, TrainConfig, add_config_arguments, config_from_args
from dad_ros.train.losses import dad_loss
from dad_ros.train.modes import get_mode
from dad_ros.train.precision import (
    StepPrecision,
    from_storage,
    resolve_step_precision,
    to_storage,
)

CPU = torch.device('cpu')


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    parser.add_argument('--config', default=None)
    add_config_arguments(parser)
    return parser.parse_args(argv)


def test_precision_flag_and_the_deprecated_amp_alias(tmp_path: Path) -> None:
    assert TrainConfig().precision == 'auto'
    notes: list[str] = []
    assert config_from_args(parse(['--precision', 'bf16']), notes=notes).precision == 'bf16'
    assert notes == []
    assert config_from_args(parse(['--amp', 'off']), notes=notes).precision == 'fp32'
    assert notes == [AMP_NOTE]
    both = parse(['--amp', 'bf16', '--precision', 'fp32'])
    assert config_from_args(both).precision == 'fp32'  # the new flag wins
    with pytest.raises(SystemExit):
        parse(['--precision', 'fp8'])
    # Older YAML files (params/train.yaml, run directories, resume files) hold `amp`.
    old = tmp_path / 'old.yaml'
    old.write_text('amp: off\nepochs: 2\n')  # YAML reads an unquoted off as false
    notes = []
    assert TrainConfig.from_yaml(old, notes).precision == 'fp32' and notes == [AMP_NOTE]
    old.write_text('amp: fp16\nprecision: bf16\n')
    assert TrainConfig.from_yaml(old).precision == 'bf16'
    old.write_text('amp: fast\n')
    with pytest.raises(ConfigError, match='amp .deprecated, use precision. must be one of'):
        TrainConfig.from_yaml(old)
    old.write_text('precision: fp64\n')
    cfg = TrainConfig.from_yaml(old).replace(base='tiny', bags=['a'])
    with pytest.raises(ConfigError, match="precision must be one of fp32, bf16, fp16, auto, "
                       "got 'fp64'"):
        cfg.validate()


def test_auto_follows_the_cpu_flags_and_fp16_needs_fast_fp16(monkeypatch: pytest.MonkeyPatch
                                                              ) -> None:
    monkeypatch.setattr(model_precision, 'cpu_flags', lambda: frozenset({'avx512f'}))
    assert resolve_step_precision('auto', CPU).name == 'fp32'
    assert resolve_step_precision('auto', CPU).dtype is None
    assert 'auto chose fp32' in resolve_step_precision('auto', CPU).reason
    assert resolve_step_precision('bf16', CPU).dtype == torch.bfloat16  # asked: honoured
    with pytest.raises(ConfigError, match='precision fp16 needs fast fp16'):
        resolve_step_precision('fp16', CPU)
    monkeypatch.setattr(model_precision, 'cpu_flags', lambda: frozenset({'amx_bf16'}))
    auto = resolve_step_precision('auto', CPU)
    assert (auto.name, auto.dtype) == ('bf16', torch.bfloat16)
    assert 'amx_bf16' in auto.reason
    assert not auto.grad_scaler().is_enabled()  # bf16 needs no loss scaling
    assert resolve_step_precision('fp32', CPU).storage_dtype == torch.float32


def _dad_model(precision: StepPrecision) -> tuple[torch.nn.Module, list[torch.nn.Parameter]]:
    model = build_model('tiny', seed=0)
    trainable = get_mode('dad').trainable(model, TrainConfig(base='tiny'))
    precision.reduce_frozen(model)
    return model, trainable


def _step(precision: StepPrecision) -> tuple[torch.nn.Module, torch.optim.AdamW, torch.Tensor,
                                             list[torch.Tensor]]:
    """One DAD step (triplet + alignment) on fixed inputs; returns the model, optimiser, z."""
    model, trainable = _dad_model(precision)
    optimizer = torch.optim.AdamW(trainable, lr=1e-3)
    g = torch.Generator().manual_seed(0)
    rgb = torch.randn(6, 3, 56, 56, generator=g)
    depth = torch.rand(6, 1, 56, 56, generator=g)
    with precision.autocast():
        z = model.student(rgb, depth)
        zt = model.teacher_target(rgb)
    assert z.dtype == torch.float32 and zt.dtype == torch.float32  # combine ran in fp32
    out = dad_loss(z[:2], z[2:4], z[4:].unsqueeze(1), z, zt, 0.1, 0.05, 'euclidean')
    optimizer.zero_grad()
    out.total.backward()
    grads = [p.grad.clone() for p in trainable if p.grad is not None]
    optimizer.step()
    return model, optimizer, z.detach(), grads


def test_a_bf16_step_keeps_trained_weights_and_optimiser_state_in_fp32() -> None:
    bf16 = StepPrecision('cpu', 'bf16')
    model, optimizer, z, grads = _step(bf16)
    dtypes = {n: p.dtype for n, p in model.named_parameters()}
    trained = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trained == {'alpha', 'depth_embed.weight', 'depth_embed.bias'}
    assert all(dtypes[n] == torch.float32 for n in trained)
    for state in optimizer.state.values():
        assert state['exp_avg'].dtype == torch.float32
        assert state['exp_avg_sq'].dtype == torch.float32
    # the ViT's frozen matrices are bf16; its norms, scales, position table and all of SALAD
    # are not
    assert dtypes['backbone.blocks.0.attn.qkv.weight'] == torch.bfloat16
    assert dtypes['backbone.patch_embed.proj.weight'] == torch.bfloat16
    for name in ('backbone.pos_embed', 'backbone.norm.weight', 'backbone.blocks.0.norm1.bias',
                 'backbone.blocks.0.ls1.gamma', 'backbone.cls_token', 'aggregator.dust_bin',
                 'aggregator.score.0.weight', 'aggregator.token_features.2.bias'):
        assert dtypes[name] == torch.float32, name
    # the same step in fp32: descriptors and gradients agree to bf16's resolution
    _, _, z32, grads32 = _step(StepPrecision('cpu', 'fp32'))
    assert torch.nn.functional.cosine_similarity(z, z32).min() > 0.9999
    for g, g32 in zip(grads, grads32, strict=True):
        assert torch.nn.functional.cosine_similarity(g.flatten(), g32.flatten(), dim=0) > 0.98


def test_fp32_runs_unchanged() -> None:
    fp32 = StepPrecision('cpu', 'fp32')
    model, _ = _dad_model(fp32)
    assert {p.dtype for p in model.parameters()} == {torch.float32}
    reference = build_model('tiny', seed=0)
    rgb = torch.randn(2, 3, 56, 56, generator=torch.Generator().manual_seed(1))
    with torch.no_grad(), fp32.autocast():
        assert torch.equal(model.teacher(rgb), reference.teacher(rgb))


def test_descriptor_storage_halves_in_bf16() -> None:
    z = torch.nn.functional.normalize(torch.randn(10, 160), dim=1)
    bf16, fp32 = StepPrecision('cpu', 'bf16'), StepPrecision('cpu', 'fp32')
    stored = to_storage(z, bf16)
    assert stored.dtype == np.int16 and stored.nbytes == to_storage(z, fp32).nbytes // 2
    back = from_storage(stored, bf16)
    assert back.dtype == torch.bfloat16
    torch.testing.assert_close(back.float(), z, rtol=2 ** -8, atol=0)
    assert torch.equal(from_storage(to_storage(z, fp32), fp32), z)
    with pytest.raises(ValueError, match='cached descriptors are float32, expected int16'):
        from_storage(to_storage(z, fp32), bf16)


def test_resume_refuses_a_precision_the_saved_run_did_not_compute_in() -> None:
    from types import SimpleNamespace

    from dad_ros.train.resume import check_precision

    def state(device: str, name: str) -> SimpleNamespace:
        return SimpleNamespace(device=torch.device(device),
                               precision=StepPrecision(device, name, f'auto chose {name}'))

    check_precision(state('cpu', 'bf16'), {'precision': 'bf16'})  # type: ignore[arg-type]
    # `--precision auto` on both runs, resolved differently (another device or CPU)
    with pytest.raises(ConfigError, match='computed in fp32 and this resume resolves bf16 '
                       r'\(auto chose bf16\); pass --precision fp32'):
        check_precision(state('cpu', 'bf16'), {'precision': 'fp32'})  # type: ignore[arg-type]
    # a resume file from before `precision`: `amp` never applied on a CPU, so it was fp32
    with pytest.raises(ConfigError, match='computed in fp32'):
        check_precision(state('cpu', 'bf16'), {})  # type: ignore[arg-type]
    check_precision(state('cpu', 'fp32'), {})  # type: ignore[arg-type]
    check_precision(state('cuda', 'bf16'), {})  # type: ignore[arg-type]  # unknown: trusted


def test_fp16_is_loss_scaled_on_the_device_it_runs_on() -> None:
    assert StepPrecision('cpu', 'fp16').grad_scaler().is_enabled()
    assert not StepPrecision('cpu', 'bf16').grad_scaler().is_enabled()
    assert not StepPrecision('cpu', 'fp32').grad_scaler().is_enabled()
