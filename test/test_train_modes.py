"""Training modes as objects, the learning-rate schedule and the ViT's gradient checkpointing."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from dad_ros.errors import ConfigError
from dad_ros.model import build_model, save_salad
from dad_ros.train.config import CHECKPOINT_NAMES, MODES, TrainConfig
from dad_ros.train.modes import TRAINING_MODES, get_mode
from dad_ros.train.state import lr_schedule


def test_every_cli_mode_is_a_mode_object() -> None:
    assert tuple(TRAINING_MODES) == MODES
    for name, mode in TRAINING_MODES.items():
        assert mode.name == name
        assert mode.checkpoint_name == CHECKPOINT_NAMES[name]
    assert [get_mode(m).best_name for m in MODES] == ['dad_best.pt', 'rgb_finetuned_best.pt',
                                                     'salad_best.ckpt']
    with pytest.raises(ConfigError, match='mode must be one of dad, rgb-finetune, salad'):
        get_mode('everything')


def _trained_names(mode: str, base: str) -> set[str]:
    model = build_model('tiny', seed=0)
    params = get_mode(mode).trainable(model, TrainConfig(base=base, mode=mode, salad_blocks=1))
    by_id = {id(p): n for n, p in model.named_parameters()}
    return {by_id[id(p)] for p in params}


def test_each_mode_trains_its_own_parameters(tmp_path: Path) -> None:
    every = {n for n, _ in build_model('tiny', seed=0).named_parameters()}
    assert _trained_names('dad', 'tiny') == {'alpha', 'depth_embed.weight', 'depth_embed.bias'}
    assert _trained_names('rgb-finetune', 'tiny') == {n for n in every
                                                      if n.startswith('backbone.patch_embed.')}
    assert _trained_names('salad', 'tiny') == every  # a random preset base learns everything
    base = tmp_path / 'base.ckpt'
    save_salad(build_model('tiny', seed=0), base)
    assert _trained_names('salad', str(base)) == {
        n for n in every if n.startswith(('backbone.blocks.1.', 'aggregator.'))}


def test_dad_gives_alpha_and_depth_embedding_their_own_groups() -> None:
    model = build_model('tiny', seed=0)
    cfg = TrainConfig(base='tiny', lr=1e-3, alpha_lr=5e-2)
    mode = get_mode('dad')
    groups = mode.param_groups(model, cfg, mode.trainable(model, cfg))
    assert [g.get('lr') for g in groups] == [1e-3, 5e-2]  # depth_lr falls back to --lr
    assert groups[0]['params'] == list(model.depth_embed.parameters())
    assert groups[1]['params'] == [model.alpha] and groups[1]['weight_decay'] == 0.0
    ft = get_mode('rgb-finetune')
    params = ft.trainable(model, cfg)
    assert ft.param_groups(model, cfg, params) == [{'params': params}]


def test_lr_schedule_warms_up_then_decays_at_milestones() -> None:
    cfg = TrainConfig(base='tiny', warmup_epochs=0.5, milestones=[2, 3], gamma=0.5)
    factor = lr_schedule(cfg, steps_per_epoch=4)
    assert [factor(s) for s in range(4)] == [0.5, 1.0, 1.0, 1.0]
    assert [factor(s) for s in (7, 8, 11, 12)] == [1.0, 0.5, 0.5, 0.25]
    assert lr_schedule(cfg.replace(warmup_epochs=0.0), 4)(0) == 1.0


def test_gradient_checkpointing_recomputes_blocks_with_the_same_result() -> None:
    model = build_model('tiny', seed=0)
    get_mode('dad').trainable(model, TrainConfig(base='tiny'))
    g = torch.Generator().manual_seed(0)
    rgb = torch.randn(2, 3, 56, 56, generator=g)
    depth = torch.rand(2, 1, 56, 56, generator=g)
    calls = []
    for block in model.backbone.blocks:  # counted in forward itself: hooks skip recomputation
        def counted(x: torch.Tensor, forward=block.forward) -> torch.Tensor:
            calls.append(1)
            return forward(x)

        block.forward = counted

    def run(checkpointing: bool) -> tuple[torch.Tensor, list[torch.Tensor], int]:
        model.backbone.grad_checkpointing = checkpointing
        model.zero_grad(set_to_none=True)
        calls.clear()
        z = model.student(rgb, depth)
        z.square().sum().backward()
        grads = [p.grad.clone() for p in (model.alpha, model.depth_embed.weight)
                 if p.grad is not None]
        assert len(grads) == 2
        return z.detach(), grads, len(calls)

    z0, g0, n0 = run(False)
    z1, g1, n1 = run(True)
    depth_blocks = len(model.backbone.blocks)
    assert (n0, n1) == (depth_blocks, 2 * depth_blocks)  # forward, then again in backward
    torch.testing.assert_close(z1, z0, rtol=0, atol=0)
    for a, b in zip(g1, g0, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-9)
    with torch.no_grad():  # nothing to recompute for: the plain forward runs
        calls.clear()
        model.student(rgb, depth)
        assert len(calls) == depth_blocks
