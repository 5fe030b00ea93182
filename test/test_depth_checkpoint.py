"""Loading Depth Anything V2 files: released layout, training checkpoints, hints, refusals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from dad_ros.depth import (
    ENCODERS,
    DepthEstimator,
    build_dav2,
    file_hint,
    infer_config,
    load_dav2,
    load_dav2_file,
    resolve_kind,
    save_dav2,
)
from dad_ros.depth.model import random_state
from dad_ros.errors import CheckpointError, ConfigError
from dad_ros.model import build_model, save_salad


@pytest.fixture(scope='module')
def state() -> dict[str, torch.Tensor]:
    return random_state('tiny', seed=11)


@pytest.fixture()
def flat(tmp_path: Path, state) -> Path:
    path = tmp_path / 'tiny.pth'
    torch.save(state, path)
    return path


def outputs(model, rgb: np.ndarray) -> np.ndarray:
    return DepthEstimator(model, 28).infer(rgb)


RGB = np.random.default_rng(0).integers(0, 256, (24, 30, 3), dtype=np.uint8)


@pytest.mark.parametrize('name', ['vits', 'vitb', 'vitl', 'vitg', 'tiny'])
def test_architecture_is_inferred_from_shapes(name) -> None:
    with torch.device('meta'):
        shapes = build_dav2(name).state_dict()
    config = infer_config(shapes)
    expected = ENCODERS[name]
    assert config.vit == expected.vit and config.layers == expected.layers
    assert config.features == expected.features
    assert config.out_channels == expected.out_channels
    assert config.encoder == expected.encoder


def test_flat_file_round_trip(tmp_path: Path, state, flat: Path) -> None:
    model = load_dav2(flat, 'relative')
    assert model.training is False and model.config.encoder == 'custom'
    for key, value in model.state_dict().items():
        torch.testing.assert_close(value, state[key], rtol=0, atol=0)
    again = load_dav2(save_dav2(model, tmp_path / 'copy.pth'), 'relative')
    np.testing.assert_array_equal(outputs(again, RGB), outputs(model, RGB))


def test_half_precision_file_loads_as_float32(tmp_path: Path, state) -> None:
    path = tmp_path / 'half.pth'
    torch.save({k: v.half() for k, v in state.items()}, path)
    model = load_dav2(path, 'metric', 20.0)
    assert {v.dtype for v in model.state_dict().values()} == {torch.float32}


def test_missing_unexpected_and_misshaped_keys_are_all_listed(tmp_path: Path, state) -> None:
    broken = dict(state)
    del broken['depth_head.scratch.refinenet4.resConfUnit1.conv1.weight']  # unused, still needed
    broken['depth_head.readout_projects.0.0.weight'] = torch.zeros(16, 32)
    broken['pretrained.blocks.3.attn.qkv.weight'] = torch.zeros(40, 16)
    path = tmp_path / 'broken.pth'
    torch.save(broken, path)
    with pytest.raises(CheckpointError) as info:
        load_dav2(path, 'relative')
    text = str(info.value)
    assert '\n' not in text and str(path) in text
    assert 'missing keys: depth_head.scratch.refinenet4.resConfUnit1.conv1.weight' in text
    assert 'unexpected keys: depth_head.readout_projects.0.0.weight' in text
    assert ('mis-shaped keys: pretrained.blocks.3.attn.qkv.weight (file [40, 16], model '
            '[48, 16])') in text


def test_training_checkpoint_form(tmp_path: Path, state, flat: Path) -> None:
    """metric_depth/train.py: {'model': DDP state dict, 'optimizer', 'epoch', 'previous_best'}."""
    path = tmp_path / 'vits.pth'
    torch.save({'model': {'module.' + k: v for k, v in state.items()},
                'optimizer': {'state': {0: {'step': torch.tensor(3.0)}},
                              'param_groups': [{'lr': 5e-6, 'params': [0]}]},
                'epoch': 3, 'previous_best': {'d1': 0.5, 'abs_rel': 0.1}}, path)
    with pytest.raises(ConfigError, match='WildCross fine-tunes 60 m'):
        load_dav2(path, 'metric')
    with pytest.raises(ConfigError, match=r'is a metric model \(it is a metric_depth/train.py'):
        load_dav2(path, 'relative')
    loaded = load_dav2_file(path, None, 60.0)
    assert loaded.training_checkpoint and loaded.model.kind == 'metric'
    assert loaded.model.max_depth == 60.0 and loaded.warning is None
    np.testing.assert_array_equal(outputs(loaded.model, RGB),
                                  outputs(load_dav2(flat, 'metric', 60.0), RGB))


def test_file_name_hints() -> None:
    assert file_hint('depth_anything_v2_metric_hypersim_vitb.pth').max_depth == 20.0
    assert file_hint('x/depth_anything_v2_metric_vkitti_vitl.pth').max_depth == 80.0
    assert file_hint('depth_anything_v2_vits.pth').kind == 'relative'
    assert file_hint('my_metric_model.pth').kind == 'metric'
    assert file_hint('model.pth').kind is None
    assert resolve_kind('depth_anything_v2_metric_vkitti_vits.pth', None, None) == (
        'metric', 80.0, None)
    assert resolve_kind('depth_anything_v2_vits.pth', None, None) == ('relative', None, None)
    kind, max_depth, warning = resolve_kind('depth_anything_v2_metric_hypersim_vits.pth',
                                            'metric', 30.0)
    assert (kind, max_depth) == ('metric', 30.0)  # the user's value wins, but not silently
    assert warning is not None and 'trained for 20 m' in warning
    with pytest.raises(ConfigError, match='relative or a metric'):
        resolve_kind('model.pth', None, None)
    with pytest.raises(ConfigError, match='is a metric model'):
        resolve_kind('depth_anything_v2_metric_hypersim_vits.pth', 'relative', None)
    with pytest.raises(ConfigError, match='is a relative model'):
        resolve_kind('depth_anything_v2_vitb.pth', 'metric', 20.0)
    with pytest.raises(ConfigError, match='not stored in the file'):
        resolve_kind('model.pth', 'metric', None)
    with pytest.raises(ConfigError, match='metric models only'):
        resolve_kind('model.pth', 'relative', 20.0)


def test_released_metric_name_gives_its_range(tmp_path: Path, state) -> None:
    path = tmp_path / 'depth_anything_v2_metric_hypersim_vits.pth'
    torch.save(state, path)
    estimator = DepthEstimator.load(path, 'metric', input_size=28)
    assert estimator.max_depth == 20.0 and estimator.warning is None
    assert 0 < estimator.infer(RGB).max() < 20


def test_foreign_and_broken_files(tmp_path: Path, state) -> None:
    cases: dict[str, object] = {}
    junk = tmp_path / 'junk.pth'
    junk.write_bytes(b'not a checkpoint at all')
    cases['not a readable PyTorch checkpoint'] = junk
    cases['does not exist'] = tmp_path / 'absent.pth'
    salad = save_salad(build_model('tiny', seed=0), tmp_path / 'salad.ckpt')
    cases['SALAD weights'] = salad
    hf = tmp_path / 'hf.pth'
    torch.save({'backbone.embeddings.cls_token': torch.zeros(1, 1, 4),
                'neck.fusion_stage.layers.0.weight': torch.zeros(2)}, hf)
    cases['Transformers-format'] = hf
    mixed = tmp_path / 'mixed.pth'
    torch.save({**state, 'epoch': 3}, mixed)
    cases['non-tensor entries: epoch'] = mixed
    empty = tmp_path / 'empty.pth'
    torch.save({}, empty)
    cases['holds no state dict'] = empty
    pos = tmp_path / 'pos.pth'
    torch.save({**state, 'pretrained.pos_embed': torch.zeros(1, 1371, 16)}, pos)
    cases['does not hold a square patch grid'] = pos
    no_grid = tmp_path / 'no_grid.pth'
    torch.save({**state, 'pretrained.pos_embed': torch.zeros(1, 0, 16)}, no_grid)
    cases[r'pos_embed \[1, 0, 16\] does not hold'] = no_grid
    for message, path in cases.items():
        with pytest.raises(CheckpointError, match=message) as info:
            load_dav2(path, 'relative')
        assert '\n' not in str(info.value)
