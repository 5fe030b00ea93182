"""DAD student/teacher: depth fusion, initialisation, freezing and gradient flow."""

from __future__ import annotations

import pytest
import torch

from dad_ros.errors import ConfigError, ModelConfigError
from dad_ros.model import ModelConfig, build_model, make_depth_embed, set_trainable
from dad_ros.model.presets import resolve_config


@pytest.fixture
def batch() -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(7)
    return torch.randn(2, 3, 126, 126, generator=gen), torch.rand(2, 1, 126, 126, generator=gen)


def test_forward_without_depth_is_the_teacher(batch) -> None:
    model = build_model('tiny', seed=0)
    rgb, depth = batch
    torch.testing.assert_close(model(rgb), model.teacher(rgb), atol=0, rtol=0)
    torch.testing.assert_close(model(rgb, depth), model.student(rgb, depth), atol=0, rtol=0)
    assert model.alpha.item() == pytest.approx(0.01)
    zs = model.student(rgb, depth)
    torch.testing.assert_close(zs.norm(dim=1), torch.ones(2))
    assert (zs - model.teacher(rgb)).abs().max() > 1e-5


def test_depth_tokens_are_added_before_cls_and_position_embedding(batch) -> None:
    model = build_model('tiny', seed=0)
    rgb, depth = batch
    vit = model.backbone
    extra = model.alpha * model.depth_embed(depth).flatten(2).transpose(1, 2)
    tokens = vit.patch_embed(rgb) + extra
    tokens = torch.cat([vit.cls_token.expand(2, -1, -1), tokens], 1)
    tokens = vit.forward_tokens(tokens + vit.position_embedding(126, 126))
    feats = tokens[:, 1:].reshape(2, 9, 9, -1).permute(0, 3, 1, 2)
    manual = model.aggregator(feats, tokens[:, 0])
    torch.testing.assert_close(model.student(rgb, depth), manual, atol=1e-6, rtol=0)


def test_rgb_sum_init_and_zero_init(batch) -> None:
    model = build_model('tiny', seed=0)
    rgb, depth = batch
    # rgb_sum: a depth map is first embedded exactly like the grey image d in all 3 channels,
    # without the RGB bias (so invalid depth, 0, adds nothing).
    proj = model.backbone.patch_embed.proj
    with torch.no_grad():
        grey = proj(depth.expand(-1, 3, -1, -1)) - proj.bias[None, :, None, None]
        torch.testing.assert_close(model.depth_embed(depth), grey, atol=1e-5, rtol=1e-5)
        assert torch.count_nonzero(model.depth_embed(torch.zeros_like(depth))) == 0
    assert model.depth_embed.weight.shape == (128, 1, 14, 14)
    zero = build_model('tiny', seed=0, depth_init='zero')
    torch.testing.assert_close(zero.student(rgb, depth), zero.teacher(rgb), atol=0, rtol=0)
    rand = build_model('tiny', seed=0, depth_init='random')
    assert not torch.allclose(rand.depth_embed.weight, model.depth_embed.weight)
    with pytest.raises(ModelConfigError, match='depth init must be one of'):
        make_depth_embed(model.backbone.patch_embed.proj, 'ones')


def test_gradient_reaches_depth_embed_through_frozen_blocks(batch) -> None:
    model = build_model('tiny', seed=0)
    rgb, depth = batch
    with torch.inference_mode():
        model.teacher(rgb)  # an inference-mode forward first must not poison the caches
    names = set_trainable(model, 'dad')
    assert set(names) == {'alpha', 'depth_embed.weight', 'depth_embed.bias'}
    model.train()
    target = model.teacher_target(rgb)
    assert not target.requires_grad
    zs = model.student(rgb, depth)
    loss = (1 - torch.nn.functional.cosine_similarity(zs, target.roll(1, 0))).mean()
    loss.backward()
    assert model.alpha.grad is not None and model.alpha.grad.abs() > 0
    assert model.depth_embed.weight.grad.abs().sum() > 0
    assert model.depth_embed.bias.grad.abs().sum() > 0
    others = [n for n, p in model.named_parameters()
              if p.grad is not None and not n.startswith(('alpha', 'depth_embed'))]
    assert others == []


@pytest.mark.parametrize(('mode', 'prefixes'), [
    ('dad', ('alpha', 'depth_embed.')),
    ('rgb-finetune', ('backbone.patch_embed.',)),
    ('salad', ('backbone.blocks.1.', 'aggregator.')),
    ('none', ()),
])
def test_trainable_sets(mode: str, prefixes: tuple[str, ...]) -> None:
    model = build_model('tiny', seed=0)
    names = set_trainable(model, mode, num_blocks=1)
    expected = [n for n, _ in model.named_parameters() if n.startswith(prefixes)] if prefixes \
        else []
    assert names == expected
    assert 'backbone.norm.weight' not in names


def test_salad_mode_trains_last_blocks(batch) -> None:
    model = build_model('tiny', seed=0)
    set_trainable(model, 'salad', num_blocks=1)
    model.teacher(batch[0]).sum().backward()
    assert model.backbone.blocks[1].attn.qkv.weight.grad is not None
    assert model.backbone.blocks[0].attn.qkv.weight.grad is None
    with pytest.raises(ConfigError, match='num_blocks must be in 1..2'):
        set_trainable(model, 'salad', num_blocks=3)
    with pytest.raises(ConfigError, match='training mode must be one of'):
        set_trainable(model, 'everything')


def test_depth_shape_errors(batch) -> None:
    model = build_model('tiny', seed=0)
    rgb, depth = batch
    with pytest.raises(ModelConfigError, match='does not match RGB batch'):
        model.student(rgb, depth[:1])
    with pytest.raises(ModelConfigError, match=r'expected depth input \[B, 1, H, W\]'):
        model.student(rgb, depth[:, 0])


def test_seeded_builds_are_reproducible_and_leave_global_rng_alone() -> None:
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    a = build_model('tiny', seed=1)
    assert torch.equal(torch.rand(3), expected)
    b = build_model('tiny', seed=1)
    c = build_model('tiny', seed=2)
    assert a.base_fingerprint == b.base_fingerprint != c.base_fingerprint


def test_config_validation_and_presets() -> None:
    cfg = resolve_config('vitg14')
    assert (cfg.num_heads, cfg.mlp_hidden, cfg.descriptor_dim) == (24, 4096, 8448)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ModelConfigError, match='unknown model preset'):
        resolve_config('vitx14')
    with pytest.raises(ModelConfigError, match='ffn must be one of'):
        ModelConfig(ffn='gelu')
    with pytest.raises(ModelConfigError, match='unknown model config keys: width'):
        ModelConfig.from_dict({'width': 3})


def test_depth_embed_shape_is_validated() -> None:
    from dad_ros.model import DadModel

    model = build_model('tiny', seed=0)
    with pytest.raises(ModelConfigError, match='depth_embed must be Conv2d'):
        DadModel(model.backbone, model.aggregator, torch.nn.Conv2d(1, 128, 14, stride=7),
                 model.config)
