"""Depth Anything V2 network: architectures, key layout, DPT blocks, size rule, output ranges."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dad_ros.depth import (
    ENCODERS,
    DepthEstimator,
    build_dav2,
    default_layers,
    network_size,
    prepare,
)
from dad_ros.depth.dpt import ResidualConvUnit
from dad_ros.depth.model import DepthAnythingV2, random_state
from dad_ros.errors import ConfigError, ImageFormatError, ModelConfigError


def meta_state(name: str) -> dict[str, torch.Size]:
    with torch.device('meta'):
        return {k: v.shape for k, v in build_dav2(name).state_dict().items()}


@pytest.mark.parametrize(('name', 'tensors', 'params'), [
    ('vits', 239, 24_785_089), ('vitb', 239, 97_470_785), ('vitl', 407, 335_315_649),
    ('vitg', 631, 1_258_132_225)])
def test_official_architectures_match_the_authors_counts(name, tensors, params) -> None:
    shapes = meta_state(name)
    assert len(shapes) == tensors
    assert sum(math.prod(s) for s in shapes.values()) == params


def test_key_layout_is_the_released_one() -> None:
    shapes = meta_state('vitb')
    keys = list(shapes)
    assert keys[:5] == ['pretrained.cls_token', 'pretrained.pos_embed', 'pretrained.mask_token',
                        'pretrained.patch_embed.proj.weight', 'pretrained.patch_embed.proj.bias']
    assert shapes['pretrained.pos_embed'] == (1, 1370, 768)
    assert 'pretrained.norm.weight' in shapes and 'pretrained.blocks.11.ls2.gamma' in shapes
    head = [k[len('depth_head.'):] for k in keys if k.startswith('depth_head.')]
    assert {k.split('.')[1] for k in head if k.startswith('resize_layers.')} == {'0', '1', '3'}
    assert shapes['depth_head.resize_layers.0.weight'] == (96, 96, 4, 4)  # ConvTranspose: in, out
    assert shapes['depth_head.scratch.layer1_rn.weight'] == (128, 96, 3, 3)
    assert 'depth_head.scratch.layer1_rn.bias' not in shapes
    assert 'depth_head.scratch.refinenet4.resConfUnit1.conv1.weight' in shapes  # unused, kept
    assert [k for k in head if k.startswith('scratch.output_conv2')] == [
        'scratch.output_conv2.0.weight', 'scratch.output_conv2.0.bias',
        'scratch.output_conv2.2.weight', 'scratch.output_conv2.2.bias']
    assert shapes['depth_head.scratch.output_conv2.0.weight'] == (32, 64, 3, 3)
    assert not any('readout' in k for k in keys)


def test_block_indices() -> None:
    assert default_layers(12) == (2, 5, 8, 11)
    assert default_layers(24) == (4, 11, 17, 23)
    assert default_layers(40) == (9, 19, 29, 39)
    assert default_layers(4) == (0, 1, 2, 3)
    assert default_layers(8) == (1, 3, 5, 7)
    assert ENCODERS['vitl'].layers == (4, 11, 17, 23)
    with pytest.raises(ModelConfigError, match='at least 4 blocks'):
        default_layers(3)


def test_intermediate_layers_are_normed_patch_tokens_of_those_blocks() -> None:
    model = build_dav2('tiny', seed=3)
    model.load_state_dict(random_state('tiny', seed=3))
    vit = model.pretrained
    x = torch.randn(2, 3, 42, 56)
    with torch.no_grad():
        got = vit.intermediate_layers(x, (2, 5, 8, 11))
        tokens = vit.prepare_tokens(x)
        expected = []
        for i, block in enumerate(vit.blocks):
            tokens = block(tokens)
            if i in (2, 5, 8, 11):
                expected.append(vit.norm(tokens)[:, 1:])
    assert [t.shape for t in got] == [(2, 12, 16)] * 4
    for a, b in zip(got, expected, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    with pytest.raises(ModelConfigError, match='block indices'):
        vit.intermediate_layers(x, (2, 12))


def test_residual_unit_adds_the_unrectified_input() -> None:
    unit = ResidualConvUnit(4)
    for p in unit.parameters():
        torch.nn.init.zeros_(p)
    x = torch.randn(1, 4, 5, 5)
    assert (x < 0).any()
    with torch.no_grad():
        torch.testing.assert_close(unit(x), x, rtol=0, atol=0)  # an in-place ReLU gives relu(x)


# ----------------------------------------------------------------------- the size rule


@pytest.mark.parametrize(('image', 'size', 'expected'), [
    ((180, 240), 518, (518, 686)),
    ((250, 180), 518, (714, 518)),
    ((72, 200), 518, (518, 1442)),
    ((74, 101), 518, (518, 700)),    # 37 * 101 / 74 = 50.5 patches: half to even (not 714)
    ((2, 5), 518, (518, 1288)),      # 92.5 patches -> 92
    ((2, 3), 266, (266, 392)),       # 28.5 patches -> 28 (not 406)
    ((280, 300), 266, (266, 280)),   # a slight downscale
    ((266, 266), 266, (266, 266)),
    ((101, 101), 500, (504, 504)),   # 500 is not a multiple of 14: rounds to 504
    ((101, 101), 510, (518, 518)),   # 504 < 510: the lower bound lifts it to 518
    ((1, 1), 14, (14, 14)),
])
def test_network_size_follows_the_authors_rule(image, size, expected) -> None:
    assert network_size(*image, size) == expected


def test_network_size_refuses_sizes_without_patches() -> None:
    with pytest.raises(ModelConfigError, match='gives no 14-pixel patch'):
        network_size(100, 100, 13)
    with pytest.raises(ModelConfigError, match='nothing to resize'):
        network_size(0, 100, 518)


def test_prepare_normalises_a_flat_image_exactly() -> None:
    rgb = np.full((30, 41, 3), (128, 64, 200), dtype=np.uint8)
    x = prepare(rgb, 266)
    assert x.shape == (3, 266, 364) and x.dtype == np.float32 and x.flags.c_contiguous
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    expected = ((np.array([128, 64, 200]) / 255.0 - mean) / std).astype(np.float32)
    np.testing.assert_allclose(x.reshape(3, -1).T, np.broadcast_to(expected, (266 * 364, 3)),
                               rtol=0, atol=1e-6)


def test_prepare_keeps_rgb_order_and_refuses_bad_arrays() -> None:
    rgb = np.zeros((20, 20, 3), dtype=np.uint8)
    rgb[..., 0] = 255
    x = prepare(rgb, 28)
    assert x[0].min() > 2 and x[1].max() < -2  # red is channel 0: no BGR swap on RGB input
    for bad in (rgb.astype(np.float32), rgb[..., 0], np.zeros((0, 4, 3), np.uint8)):
        with pytest.raises(ImageFormatError):
            prepare(bad, 28)


# ------------------------------------------------------------------------ the outputs


@pytest.fixture(scope='module')
def tiny_state() -> dict[str, torch.Tensor]:
    return random_state('tiny', seed=5)


def tiny(kind: str, max_depth: float | None, state) -> DepthAnythingV2:
    model = build_dav2('tiny', kind, max_depth)
    model.load_state_dict(state)
    return model


def test_relative_and_metric_output_ranges(tiny_state) -> None:
    rgb = np.random.default_rng(0).integers(0, 256, (33, 47, 3), dtype=np.uint8)
    rel = DepthEstimator(tiny('relative', None, tiny_state), 56).infer(rgb)
    m20 = DepthEstimator(tiny('metric', 20.0, tiny_state), 56).infer(rgb)
    m5 = DepthEstimator(tiny('metric', 5.0, tiny_state), 56).infer(rgb)
    for depth in (rel, m20, m5):
        assert depth.shape == (33, 47) and depth.dtype == np.float32
    assert rel.min() >= 0 and rel.max() > 0 and (rel == 0).mean() < 0.5
    assert 0 < m20.min() and m20.max() < 20 and m20.std() > 0.1
    np.testing.assert_allclose(m5, m20 / 4, rtol=1e-6)  # sigmoid x max_depth
    assert not np.allclose(rel, m20 / 20)


def test_kind_and_max_depth_are_checked() -> None:
    with pytest.raises(ConfigError, match='metric models only'):
        build_dav2('tiny', 'relative', 20.0)
    with pytest.raises(ConfigError, match='positive maximum depth'):
        build_dav2('tiny', 'metric')
    with pytest.raises(ConfigError, match='positive maximum depth'):
        build_dav2('tiny', 'metric', float('nan'))
    with pytest.raises(ConfigError, match='depth kind must be'):
        build_dav2('tiny', 'disparity')


def test_bf16_is_close_but_not_the_reference(tiny_state) -> None:
    rgb = np.random.default_rng(2).integers(0, 256, (28, 28, 3), dtype=np.uint8)
    model = tiny('metric', 20.0, tiny_state)
    full = DepthEstimator(model, 28).infer(rgb)
    half = DepthEstimator(model, 28, precision='bf16').infer(rgb)
    err = np.abs(half - full).max() / np.abs(full).max()
    assert half.dtype == np.float32 and 0 < err < 0.1


def test_fingerprint_names_weights_kind_range_size_and_precision(tiny_state) -> None:
    def fp(kind='metric', max_depth=20.0, size=28, precision='fp32', state=tiny_state):
        return DepthEstimator(tiny(kind, max_depth, state), size, precision=precision)

    base = fp()
    assert base.fingerprint == fp().fingerprint and len(base.fingerprint) == 64
    other = random_state('tiny', seed=6)
    variants = [fp(max_depth=80.0), fp('relative', None), fp(size=42), fp(precision='bf16'),
                fp(state=other)]
    prints = {v.fingerprint for v in variants}
    assert len(prints) == len(variants) and base.fingerprint not in prints
    record = base.describe()
    assert record['kind'] == 'metric' and record['max_depth'] == 20.0
    assert record['fingerprint'] == base.fingerprint and record['input_size'] == 28


def test_precision_names_and_auto_are_the_package_wide_ones(tiny_state, monkeypatch) -> None:
    from dad_ros.model import precision

    model = tiny('metric', 20.0, tiny_state)
    monkeypatch.setattr(precision, 'cpu_flags', lambda: frozenset({'avx512f'}))
    plain = DepthEstimator(model, 28, precision='auto')
    assert plain.precision == 'fp32' and plain.fingerprint == DepthEstimator(model, 28).fingerprint
    with pytest.raises(ConfigError, match='precision fp16 needs fast fp16'):
        DepthEstimator(model, 28, precision='fp16')
    monkeypatch.setattr(precision, 'cpu_flags', lambda: frozenset({'amx_bf16', 'amx_fp16'}))
    auto = DepthEstimator(model, 28, precision='auto')
    assert auto.precision == 'bf16' and auto.describe()['precision'] == 'bf16'
    fp16 = DepthEstimator(model, 28, precision='fp16')  # a CPU with AMX-FP16 has it
    assert len({plain.fingerprint, auto.fingerprint, fp16.fingerprint}) == 3
    rgb = np.random.default_rng(2).integers(0, 256, (28, 28, 3), dtype=np.uint8)
    np.testing.assert_array_equal(auto.infer(rgb),
                                  DepthEstimator(model, 28, precision='bf16').infer(rgb))


def test_estimator_refuses_bad_settings(tiny_state) -> None:
    model = tiny('relative', None, tiny_state)
    with pytest.raises(ConfigError, match='precision must be one of fp32, bf16, fp16, auto'):
        DepthEstimator(model, 28, precision='fp8')
    with pytest.raises(ModelConfigError, match='no 14-pixel patch'):
        DepthEstimator(model, 0)
    with pytest.raises(ImageFormatError):
        DepthEstimator(model, 28).infer(np.zeros((10, 10), np.uint8))
