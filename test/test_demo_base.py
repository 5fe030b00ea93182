"""The bundled base model's recipe (scripts/demo_base.py) on a miniature: runs, deterministic."""

from __future__ import annotations

import dataclasses
import json
import shutil

import pytest
import torch
from script_support import load_script

pytestmark = pytest.mark.slow


@pytest.fixture(scope='module')
def demo_base():
    return load_script('demo_base')


def _mini(demo_base):
    return dataclasses.replace(
        demo_base.RECIPE, seeds=(101, 102), traversals=1, frames=40, size='64x48',
        path_length=60.0, image_size=56, pretrain_steps=3, pretrain_batch=8,
        pretrain_warmup=2, steps=3, warmup=1, places_per_batch=3, views=2, min_positives=1)


def test_the_recipe_is_deterministic_and_trains_the_model(demo_base, tmp_path) -> None:
    from dad_ros.model import build_model, load_salad

    recipe = _mini(demo_base)
    first = demo_base.make_base(tmp_path / 'a', recipe)
    shutil.copytree(tmp_path / 'a' / 'data', tmp_path / 'b' / 'data', symlinks=True)
    again = demo_base.make_base(tmp_path / 'b', recipe)  # reuses the rendered forests
    fp = load_salad(first).base_fingerprint
    assert fp == load_salad(again).base_fingerprint
    config = load_salad(first).config
    assert fp != build_model(config, seed=recipe.seed).base_fingerprint  # it trained
    log = [json.loads(line) for line in (tmp_path / 'a' / 'log.jsonl').read_text().splitlines()]
    assert any(r.get('stage') == 'places' and r.get('places', 0) > 0 for r in log)
    assert json.loads((tmp_path / 'a' / 'recipe.json').read_text())['seeds'] == [101, 102]
    # a forest rendered otherwise than the recipe says is refused
    (tmp_path / 'b' / 'data' / 'B102' / 'synth.json').write_text(json.dumps(
        {'seed': 102, 'frames': 40, 'size': [64, 48], 'path_length': 60.0, 'fps': 1.0,
         'speed': 2.0, 'detail': 1.0, 'traversals': {'B102-01': {}}}))
    from dad_ros.errors import ConfigError

    with pytest.raises(ConfigError, match='another rendering'):
        demo_base.make_base(tmp_path / 'b', recipe)


def test_supcon_prefers_views_of_one_place(demo_base) -> None:
    labels = torch.tensor([0, 0, 1, 1])
    positions = torch.tensor([[0.0, 0, 0], [1, 0, 0], [500, 0, 0], [501, 0, 0]])
    together = torch.tensor([[1.0, 0], [1, 0.05], [0, 1], [0.05, 1]])
    apart = torch.tensor([[1.0, 0], [0, 1], [1, 0.05], [0.05, 1]])
    good = demo_base.supcon_loss(together, labels, positions, 0.05, 50.0)
    bad = demo_base.supcon_loss(apart, labels, positions, 0.05, 50.0)
    assert float(good) < 0.01 < float(bad)


def test_texture_target_is_per_patch_and_blind_to_a_brightness_offset(demo_base) -> None:
    gen = torch.Generator().manual_seed(0)
    rgb = torch.randn(2, 3, 28, 42, generator=gen)
    target = demo_base.texture_target(rgb, 14)
    assert target.shape == (2, 1, 28, 42)
    tiles = target.unfold(2, 14, 14).unfold(3, 14, 14)  # [2, 1, 2, 3, 14, 14]
    assert tiles.mean(dim=(-1, -2)).abs().max() < 1e-5  # zero mean in every patch
    from dad_ros.model.preprocess import IMAGENET_STD

    brighter = rgb + 0.1 / torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)  # +0.1 in [0, 1] RGB
    assert torch.allclose(demo_base.texture_target(brighter, 14), target, atol=1e-4)
    assert not torch.allclose(demo_base.texture_target(rgb.flip(-1), 14), target, atol=1e-2)


class _RgbOnlyStore:
    """A frame store without depth (what `load_store(..., need_depth=False)` gives)."""

    def __init__(self, n: int) -> None:
        self.rgb = torch.randn(n, 3, 56, 56, generator=torch.Generator().manual_seed(1))

    def __len__(self) -> int:
        return len(self.rgb)

    def gather(self, idx):
        return self.rgb[idx].numpy(), None


def _pretrained(demo_base, target: str):
    from dad_ros.model import ModelConfig, build_model

    recipe = dataclasses.replace(demo_base.RECIPE, dense_target=target, pretrain_steps=1,
                                 pretrain_batch=2, pretrain_warmup=1)
    config = ModelConfig(embed_dim=recipe.embed_dim, depth=recipe.depth,
                         num_clusters=recipe.num_clusters, cluster_dim=recipe.cluster_dim,
                         token_dim=recipe.token_dim, hidden=recipe.hidden, dropout=0.0)
    model = build_model(config, seed=0)
    torch.manual_seed(0)
    log: list[dict] = []
    demo_base.pretrain(model, _RgbOnlyStore(8), recipe, log.append)
    return model


def test_the_rgb_only_targets_train_without_depth_and_differ(demo_base) -> None:
    from dad_ros.model import build_model, fingerprint

    models = {t: _pretrained(demo_base, t) for t in ('texture', 'none')}
    fps = {t: fingerprint(m) for t, m in models.items()}
    untrained = fingerprint(build_model(models['none'].config, seed=0))
    assert len({*fps.values(), untrained}) == 3  # both trained, and the texture term counts
    with pytest.raises(AssertionError):  # the depth target cannot run without depth
        _pretrained(demo_base, 'depth')
    from dad_ros.errors import ConfigError

    with pytest.raises(ConfigError, match='dense_target'):
        _pretrained(demo_base, 'colour')
    bundled = dataclasses.asdict(demo_base.RECIPE)
    assert (bundled['dense_target'], bundled['bf16']) == ('depth', True)  # the bundled base
