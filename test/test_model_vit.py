"""DINOv2-compatible ViT: key layout, sizes, position-embedding interpolation, attention."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dad_ros.errors import ModelConfigError
from dad_ros.model import PRESETS, build_model, interpolate_pos_embed
from dad_ros.model.checkpoint import base_state_dict
from dad_ros.model.layers import Attention

BLOCK_KEYS = ('norm1.weight', 'norm1.bias', 'attn.qkv.weight', 'attn.qkv.bias',
              'attn.proj.weight', 'attn.proj.bias', 'ls1.gamma', 'norm2.weight', 'norm2.bias',
              'mlp.fc1.weight', 'mlp.fc1.bias', 'mlp.fc2.weight', 'mlp.fc2.bias', 'ls2.gamma')


def spec_keys_vitb14() -> list[tuple[str, tuple[int, ...]]]:
    """The 188 official keys and shapes of dino_salad.ckpt, from the spec's tables."""
    d, hid = 768, 3072
    shapes = {'norm1.weight': (d,), 'norm1.bias': (d,), 'attn.qkv.weight': (3 * d, d),
              'attn.qkv.bias': (3 * d,), 'attn.proj.weight': (d, d), 'attn.proj.bias': (d,),
              'ls1.gamma': (d,), 'norm2.weight': (d,), 'norm2.bias': (d,),
              'mlp.fc1.weight': (hid, d), 'mlp.fc1.bias': (hid,), 'mlp.fc2.weight': (d, hid),
              'mlp.fc2.bias': (d,), 'ls2.gamma': (d,)}
    keys = [('cls_token', (1, 1, d)), ('pos_embed', (1, 1370, d)), ('mask_token', (1, d)),
            ('patch_embed.proj.weight', (d, 3, 14, 14)), ('patch_embed.proj.bias', (d,))]
    for i in range(12):
        keys += [(f'blocks.{i}.{k}', shapes[k]) for k in BLOCK_KEYS]
    keys += [('norm.weight', (d,)), ('norm.bias', (d,))]
    keys = [('backbone.model.' + k, s) for k, s in keys]
    agg = [('dust_bin', ()), ('token_features.0.weight', (512, d)),
           ('token_features.0.bias', (512,)), ('token_features.2.weight', (256, 512)),
           ('token_features.2.bias', (256,)), ('cluster_features.0.weight', (512, d, 1, 1)),
           ('cluster_features.0.bias', (512,)), ('cluster_features.3.weight', (128, 512, 1, 1)),
           ('cluster_features.3.bias', (128,)), ('score.0.weight', (512, d, 1, 1)),
           ('score.0.bias', (512,)), ('score.3.weight', (64, 512, 1, 1)),
           ('score.3.bias', (64,))]
    return keys + [('aggregator.' + k, s) for k, s in agg]


def meta_model(preset: str):
    with torch.device('meta'):
        return build_model(preset)


def test_vitb14_keys_and_order_match_the_official_layout() -> None:
    model = meta_model('vitb14')
    expected = spec_keys_vitb14()
    assert len(expected) == 188
    got = [(k, tuple(v.shape)) for k, v in base_state_dict(model).items()]
    assert got == expected
    assert len(model.backbone.state_dict()) == 175
    assert model.descriptor_dim == 8448


@pytest.mark.parametrize(('preset', 'params', 'keys'), [
    ('vits14', 22_056_576, 175),
    ('vitb14', 86_580_480, 175),
    ('vitl14', 304_368_640, 343),
    ('vitg14', 1_136_480_768, 567),
])
def test_backbone_parameter_counts(preset: str, params: int, keys: int) -> None:
    model = meta_model(preset)
    assert sum(p.numel() for p in model.backbone.parameters()) == params
    assert len(model.backbone.state_dict()) == keys
    assert sum(p.numel() for p in model.aggregator.parameters()) == (
        1_411_009 + 512 * (PRESETS[preset].embed_dim - 768) * 3)


def test_vitg14_uses_swiglu_keys() -> None:
    sd = meta_model('vitg14').backbone.state_dict()
    assert tuple(sd['blocks.0.mlp.w12.weight'].shape) == (8192, 1536)
    assert tuple(sd['blocks.0.mlp.w3.weight'].shape) == (1536, 4096)
    assert 'blocks.0.mlp.fc1.weight' not in sd


def test_small_released_heads() -> None:
    assert meta_model('vitb14-512-32').descriptor_dim == 512 + 32
    assert meta_model('vitb14-2048-64').descriptor_dim == 2048 + 64


# ---------------------------------------------------------------- pos-embed interpolation


def _cubic(d: float, a: float = -0.75) -> float:
    d = abs(d)
    if d <= 1:
        return (a + 2) * d**3 - (a + 3) * d**2 + 1
    if d < 2:
        return a * d**3 - 5 * a * d**2 + 8 * a * d - 4 * a
    return 0.0


def _axis_matrix(out: int, side: int, inv_scale: float) -> np.ndarray:
    """Bicubic resampling matrix [out, side] from the spec's formulas (clamped taps)."""
    mat = np.zeros((out, side))
    for j in range(out):
        src = (j + 0.5) * inv_scale - 0.5
        base = math.floor(src)
        t = src - base
        weights = (_cubic(t + 1), _cubic(t), _cubic(1 - t), _cubic(2 - t))
        for off, w in zip(range(-1, 3), weights, strict=True):
            mat[j, min(max(base + off, 0), side - 1)] += w
    return mat


def reference_interp(pe: torch.Tensor, h0: int, w0: int, offset: float) -> np.ndarray:
    side = math.isqrt(pe.shape[1] - 1)
    grid = pe[0, 1:].double().numpy().reshape(side, side, -1)
    rows = _axis_matrix(h0, side, side / (h0 + offset))
    cols = _axis_matrix(w0, side, side / (w0 + offset))
    out = np.einsum('ia,jb,abd->ijd', rows, cols, grid).reshape(h0 * w0, -1)
    return np.concatenate([pe[0, :1].double().numpy(), out])


@pytest.fixture(scope='module')
def pos_embed() -> torch.Tensor:
    gen = torch.Generator().manual_seed(1)
    return torch.randn(1, 1 + 37 * 37, 8, generator=gen) * 0.02


def test_identity_at_native_square_grid(pos_embed: torch.Tensor) -> None:
    assert interpolate_pos_embed(pos_embed, 37, 37, square_native=True) is pos_embed


@pytest.mark.parametrize(('h0', 'w0'), [(23, 23), (16, 16), (9, 23), (37, 37), (40, 31)])
def test_interpolation_uses_scale_factor_semantics(pos_embed: torch.Tensor, h0: int,
                                                   w0: int) -> None:
    got = interpolate_pos_embed(pos_embed, h0, w0, square_native=False)
    assert got.shape == (1, 1 + h0 * w0, 8)
    ref = reference_interp(pos_embed, h0, w0, offset=0.1)
    np.testing.assert_allclose(got[0].double().numpy(), ref, atol=1e-6)
    if (h0, w0) != (37, 37):
        size_based = reference_interp(pos_embed, h0, w0, offset=0.0)
        assert np.abs(size_based - ref).max() > 1e-3


def test_interpolation_keeps_dtype(pos_embed: torch.Tensor) -> None:
    got = interpolate_pos_embed(pos_embed.double(), 23, 23, square_native=True)
    assert got.dtype == torch.float64


def test_position_embedding_cache_follows_parameter_changes() -> None:
    vit = build_model('tiny', seed=0).backbone
    with torch.no_grad():
        first = vit.position_embedding(126, 126)
        assert vit.position_embedding(126, 126) is first
        assert vit.position_embedding(126, 252).shape[1] == 1 + 9 * 18
        vit.pos_embed.add_(1.0)
        second = vit.position_embedding(126, 126)
    assert second is not first
    torch.testing.assert_close(second, first + 1.0, atol=1e-5, rtol=0)


def test_trainable_pos_embed_gets_gradient_through_interpolation() -> None:
    vit = build_model('tiny', seed=0).backbone
    with torch.no_grad():
        vit.position_embedding(126, 126)  # fill the cache
    vit.position_embedding(126, 126).sum().backward()
    assert vit.pos_embed.grad is not None and vit.pos_embed.grad.abs().sum() > 0


@pytest.mark.parametrize('size', [(100, 126), (126, 13), (0, 14)])
def test_sizes_that_are_not_patch_multiples_are_refused(size: tuple[int, int]) -> None:
    vit = build_model('tiny', seed=0).backbone
    with pytest.raises(ModelConfigError, match='multiple of the patch size 14'):
        vit(torch.zeros(1, 3, *size))


def test_feature_map_layout_is_row_major() -> None:
    vit = build_model('tiny', seed=0).backbone
    x = torch.randn(2, 3, 126, 168)
    feats, cls = vit(x)
    tokens = vit.forward_tokens(vit.prepare_tokens(x))
    assert feats.shape == (2, 128, 9, 12) and cls.shape == (2, 128)
    torch.testing.assert_close(feats[:, :, 2, 5], tokens[:, 1 + 2 * 12 + 5])
    torch.testing.assert_close(cls, tokens[:, 0])


def test_attention_matches_explicit_softmax() -> None:
    torch.manual_seed(0)
    attn = Attention(128, 2)
    x = torch.randn(2, 10, 128)
    qkv = attn.qkv(x).reshape(2, 10, 3, 2, 64).permute(2, 0, 3, 1, 4)
    q, k, v = qkv[0], qkv[1], qkv[2]
    weights = F.softmax((q * 64**-0.5) @ k.transpose(-2, -1), dim=-1)
    ref = attn.proj((weights @ v).transpose(1, 2).reshape(2, 10, 128))
    torch.testing.assert_close(attn(x), ref, atol=1e-6, rtol=1e-5)
