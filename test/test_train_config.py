"""TrainConfig: YAML defaults, flag overrides and validation."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from dad_ros.errors import ConfigError
from dad_ros.train.config import (
    TrainConfig,
    add_config_arguments,
    config_from_args,
    given_options,
)

ROOT = Path(__file__).resolve().parents[1]


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    parser.add_argument('--config', default=None)
    add_config_arguments(parser)
    return parser.parse_args(argv)


def test_params_yaml_matches_dataclass_defaults() -> None:
    assert TrainConfig.from_yaml(ROOT / 'params' / 'train.yaml') == TrainConfig()


def test_flags_override_yaml_and_only_given_flags_count(tmp_path: Path) -> None:
    yaml_path = tmp_path / 'c.yaml'
    yaml_path.write_text('lr: 0.01\nepochs: 3\nmilestones: [1, 2]\nbase: tiny\n')
    args = parse(['--config', str(yaml_path), '--epochs', '7', '--bag', 'a', '--bag', 'b', 'c',
                  '--no-teacher-cache', '--image-size', '126'])
    cfg = config_from_args(args)
    assert cfg.lr == 0.01 and cfg.epochs == 7 and cfg.milestones == [1, 2]
    assert cfg.bags == ['a', 'b', 'c'] and cfg.teacher_cache is False
    assert cfg.image_size == [126] and cfg.preprocess()['image_size'] == [126, 126]
    assert sorted(given_options(args)) == ['bags', 'epochs', 'image_size', 'teacher_cache']


def test_mode_dependent_defaults() -> None:
    assert TrainConfig(mode='salad').resolved_image_size() == [224, 224]
    assert TrainConfig().resolved_image_size() == [322, 322]
    assert TrainConfig(mode='salad').resolved_min_positives() == 4
    assert TrainConfig().resolved_min_positives() == 1


def test_yaml_errors_name_the_problem(tmp_path: Path) -> None:
    bad = tmp_path / 'bad.yaml'
    bad.write_text('learning_rate: 1\n')
    with pytest.raises(ConfigError, match='unknown training options: learning_rate'):
        TrainConfig.from_yaml(bad)
    bad.write_text('epochs: many\n')
    with pytest.raises(ConfigError, match='epochs expects int'):
        TrainConfig.from_yaml(bad)
    bad.write_text('[1, 2\n')
    with pytest.raises(ConfigError, match='not valid YAML'):
        TrainConfig.from_yaml(bad)
    with pytest.raises(ConfigError, match='cannot read'):
        TrainConfig.from_yaml(tmp_path / 'missing.yaml')


@pytest.mark.parametrize(('change', 'message'), [
    ({'bags': []}, '--bag or --sequence'),
    ({'base': ''}, '--base'),
    ({'negatives': 5, 'negative_pool': 2}, 'negatives <= negative_pool'),
    ({'gamma': 0.0}, 'gamma'),
    ({'mode': 'other'}, 'mode must be'),
])
def test_validation_refuses_bad_settings(change: dict, message: str) -> None:
    cfg = TrainConfig(bags=['x'], base='tiny').replace(**change)
    with pytest.raises(ConfigError, match=message):
        cfg.validate()


def test_round_trip_through_yaml(tmp_path: Path) -> None:
    cfg = TrainConfig(bags=['x'], base='tiny', image_size=[56, 56], milestones=[3])
    path = cfg.write_yaml(tmp_path / 'config.yaml')
    assert TrainConfig.from_yaml(path) == cfg
