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
