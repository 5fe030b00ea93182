"""Checkpoint I/O: shape inference, strict errors, DAD and RGB-finetune files, fingerprints."""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from pathlib import Path

import pytest
import torch

from dad_ros.errors import CheckpointError
from dad_ros.model import (
    PRESETS,
    build_model,
    fingerprint,
    load_dad,
    load_rgb_finetune,
    load_salad,
    preprocessor_from_config,
    save_dad,
    save_rgb_finetune,
    save_salad,
)
from dad_ros.model.checkpoint import base_state_dict, infer_config

TINY = PRESETS['tiny']
# Tiny stand-ins for every released shape: (clusters, cluster dim, token dim) of the 8448-d,
# 2048+64 and 512+32 heads, plus a SwiGLU (ViT-g style) backbone and a ViT-S-like width.
VARIANTS = {
    '8448-like': dataclasses.replace(TINY, num_clusters=64, cluster_dim=128, token_dim=256),
    '2048+64-like': dataclasses.replace(TINY, num_clusters=32, cluster_dim=64, token_dim=64),
    '512+32-like': dataclasses.replace(TINY, num_clusters=16, cluster_dim=32, token_dim=32),
    'swiglu': PRESETS['tiny-swiglu'],
    'wide-3-blocks': dataclasses.replace(TINY, embed_dim=192, depth=3, hidden=96,
                                          num_heads=0, mlp_hidden=0),
}


@pytest.fixture
def images() -> torch.Tensor:
    return torch.randn(2, 3, 126, 126, generator=torch.Generator().manual_seed(2))


@pytest.mark.parametrize('name', list(VARIANTS))
def test_salad_round_trip_infers_the_architecture(tmp_path: Path, name: str, images) -> None:
    config = VARIANTS[name]
    model = build_model(config, seed=4)
    path = save_salad(model, tmp_path / 'salad.ckpt')
    raw = torch.load(path, weights_only=True)
    assert list(raw) == list(base_state_dict(model))
    assert all(k.startswith(('backbone.model.', 'aggregator.')) for k in raw)
    loaded = load_salad(path)
    assert loaded.config == config
    assert loaded.descriptor_dim == config.descriptor_dim
    assert loaded.base_fingerprint == model.base_fingerprint
    assert not loaded.training
    torch.testing.assert_close(loaded.teacher(images), model.teacher(images), atol=0, rtol=0)
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind


def test_lightning_wrapper_prefixes_and_pos_emb_alias(tmp_path: Path, images) -> None:
    model = build_model('tiny', seed=4)
    state = OrderedDict(('model.module.' + k.replace('pos_embed', 'pos_emb'), v)
                        for k, v in base_state_dict(model).items())
    path = tmp_path / 'lightning.ckpt'
    torch.save({'state_dict': state, 'epoch': 3}, path)
    loaded = load_salad(path)
    torch.testing.assert_close(loaded.teacher(images), model.teacher(images), atol=0, rtol=0)


def test_half_precision_file_loads_as_float32(tmp_path: Path) -> None:
    model = build_model('tiny', seed=4)
    path = tmp_path / 'half.ckpt'
    torch.save({k: v.half() for k, v in base_state_dict(model).items()}, path)
    loaded = load_salad(path)
    assert loaded.backbone.pos_embed.dtype == torch.float32


def test_plain_dinov2_checkpoint_needs_an_explicit_random_head(tmp_path: Path) -> None:
    model = build_model('tiny', seed=4)
    path = tmp_path / 'dinov2_vit_tiny14_pretrain.pth'
    torch.save(model.backbone.state_dict(), path)
    with pytest.raises(CheckpointError, match='plain DINOv2 backbone without SALAD aggregator'):
        load_salad(path)
    loaded = load_salad(path, aggregator='random')
    assert loaded.config.embed_dim == 128 and loaded.config.num_clusters == 64
    torch.testing.assert_close(loaded.backbone.state_dict(), model.backbone.state_dict())


def _saved(tmp_path: Path, edit) -> Path:
    state = dict(base_state_dict(build_model('tiny', seed=4)))
    edit(state)
    path = tmp_path / 'edited.ckpt'
    torch.save(state, path)
    return path


def test_missing_key_is_listed(tmp_path: Path) -> None:
    path = _saved(tmp_path, lambda s: s.pop('backbone.model.blocks.1.ls2.gamma'))
    with pytest.raises(CheckpointError, match=r'missing keys: backbone\.model\.blocks\.1\.ls2'):
        load_salad(path)


def test_unexpected_key_is_listed(tmp_path: Path) -> None:
    def add(state):
        state['backbone.model.register_tokens'] = torch.zeros(1, 4, 128)
        state['loss_fn.weight'] = torch.zeros(1)

    with pytest.raises(CheckpointError, match=r'unexpected keys: backbone\.model\.register_'
                                              r'tokens, loss_fn\.weight'):
        load_salad(_saved(tmp_path, add))


def test_mis_shaped_key_is_listed(tmp_path: Path) -> None:
    def bad(state):
        state['aggregator.score.0.bias'] = torch.zeros(63)

    with pytest.raises(CheckpointError, match=r'mis-shaped keys: aggregator\.score\.0\.bias '
                                              r'\(file \[63\], model \[64\]\)'):
        load_salad(_saved(tmp_path, bad))


def test_unreadable_files_give_one_line_errors(tmp_path: Path) -> None:
    garbage = tmp_path / 'garbage.ckpt'
    garbage.write_bytes(b'\x00not a checkpoint' * 50)
    with pytest.raises(CheckpointError, match='garbage.ckpt is not a readable PyTorch') as err:
        load_salad(garbage)
    assert '\n' not in str(err.value)
    with pytest.raises(CheckpointError, match='missing.ckpt does not exist'):
        load_salad(tmp_path / 'missing.ckpt')
    tensor = tmp_path / 'tensor.pt'
    torch.save(torch.zeros(3), tensor)
    with pytest.raises(CheckpointError, match='holds no state dict'):
        load_salad(tensor)
    other = tmp_path / 'other.pt'
    torch.save({'fc.weight': torch.zeros(2, 2)}, other)
    with pytest.raises(CheckpointError, match='neither SALAD nor DINOv2 weights'):
        load_salad(other)


@pytest.mark.parametrize('pos_shape', [(1, 0, 64), (1, 1, 64), (1, 6, 64), (50, 64)])
def test_a_position_embedding_without_a_square_grid_is_one_line(tmp_path: Path,
                                                                pos_shape) -> None:
    def edit(state) -> None:
        state['backbone.model.pos_embed'] = torch.zeros(pos_shape)

    with pytest.raises(CheckpointError, match=r'pos_embed .* does not hold a square patch '
                       'grid') as err:
        load_salad(_saved(tmp_path, edit))
    assert '\n' not in str(err.value)


def test_salad_and_dav2_read_one_vit_alike() -> None:
    from dad_ros.depth import build_dav2
    from dad_ros.model.checkpoint import infer_vit_config

    with torch.device('meta'):
        dav2 = build_dav2('tiny').state_dict()
        salad = base_state_dict(build_model(dataclasses.replace(
            TINY, **infer_vit_config(dav2, 'pretrained.'), num_heads=0)))
    assert infer_vit_config(salad, 'backbone.model.') == infer_vit_config(dav2, 'pretrained.')


def test_infer_config_reads_every_dimension() -> None:
    with torch.device('meta'):
        model = build_model('vitb14-512-32')
    assert infer_config(base_state_dict(model)) == PRESETS['vitb14-512-32']


# ----------------------------------------------------------------------------- DAD / RGB-FT


@pytest.fixture
def salad_file(tmp_path: Path) -> Path:
    return save_salad(build_model('tiny', seed=4), tmp_path / 'base.ckpt')


def test_dad_round_trip(tmp_path: Path, salad_file: Path, images) -> None:
    model = load_salad(salad_file)
    with torch.no_grad():
        model.depth_embed.weight.mul_(-3.0)
        model.depth_embed.bias.normal_()
        model.alpha.fill_(0.25)
    config = {'lambda': 0.05, 'data': tmp_path,
              'preprocess': {'image_size': [126, 126], 'resize': 'tensor', 'max_depth': 30.0}}
    path = save_dad(model, tmp_path / 'dad.pt', config)
    raw = torch.load(path, weights_only=True)
    assert raw['format'] == 'dad_ros.dad/1'
    assert set(raw) == {'format', 'depth_embed', 'alpha', 'config', 'base_fingerprint'}
    assert raw['base_fingerprint'] == fingerprint(torch.load(salad_file, weights_only=True))
    fresh = load_salad(salad_file)
    got = load_dad(fresh, path)
    assert got['lambda'] == 0.05 and got['data'] == str(tmp_path)
    pre = preprocessor_from_config(got)
    assert (pre.image_size, pre.resize, pre.max_depth, pre.depth_norm) == (
        (126, 126), 'tensor', 30.0, 'metric')
    depth = torch.rand(2, 1, 126, 126)
    torch.testing.assert_close(fresh.student(images, depth), model.student(images, depth),
                               atol=0, rtol=0)
    assert fresh.alpha.item() == 0.25


def test_dad_refuses_other_base_weights(tmp_path: Path, salad_file: Path) -> None:
    model = load_salad(salad_file)
    path = save_dad(model, tmp_path / 'dad.pt', {})
    other = build_model('tiny', seed=5)
    with pytest.raises(CheckpointError, match=(
            rf'trained on base weights {model.base_fingerprint[:16]}.*loaded model is '
            rf'{other.base_fingerprint[:16]}')):
        load_dad(other, path)
    config = load_dad(other, path, allow_base_mismatch=True)
    assert config['preprocess']['image_size'] == [322, 322]


def test_dad_loader_refuses_other_formats(tmp_path: Path, salad_file: Path) -> None:
    model = load_salad(salad_file)
    with pytest.raises(CheckpointError, match=r'is not a dad_ros\.dad/1 checkpoint'):
        load_dad(model, salad_file)
    rgbft = save_rgb_finetune(model, tmp_path / 'rgbft.pt', {})
    with pytest.raises(CheckpointError, match=r"format 'dad_ros\.rgbft/1'"):
        load_dad(model, rgbft)


def test_rgb_finetune_round_trip(tmp_path: Path, salad_file: Path, images) -> None:
    model = load_salad(salad_file)
    with torch.no_grad():
        model.backbone.patch_embed.proj.weight.mul_(1.5)
    path = save_rgb_finetune(model, tmp_path / 'rgbft.pt', {'epochs': 2})
    raw = torch.load(path, weights_only=True)
    assert raw['format'] == 'dad_ros.rgbft/1' and set(raw['patch_embed']) == {
        'proj.weight', 'proj.bias'}
    fresh = load_salad(salad_file)
    before = fresh.base_fingerprint
    assert load_rgb_finetune(fresh, path)['epochs'] == 2
    torch.testing.assert_close(fresh.teacher(images), model.teacher(images), atol=0, rtol=0)
    assert fresh.base_fingerprint == before


def test_fingerprint_is_stable_and_sensitive(salad_file: Path) -> None:
    state = torch.load(salad_file, weights_only=True)
    first = fingerprint(state)
    assert first == fingerprint(dict(reversed(list(state.items()))))
    assert len(first) == 64 and int(first, 16) >= 0
    state['aggregator.dust_bin'] = state['aggregator.dust_bin'] + 1e-3
    assert fingerprint(state) != first
    state = torch.load(salad_file, weights_only=True)
    state['aggregator.dust_bin'] = state['aggregator.dust_bin'].double()
    assert fingerprint(state) != first
