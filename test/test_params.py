"""The generated settings files match their sources, and the generator writes what it checks."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml

from dad_ros import params
from dad_ros.pipeline.node_config import NODE_NAME, PARAMETERS, NodeConfig
from dad_ros.train.config import TrainConfig

ROOT = Path(__file__).resolve().parents[1]


def test_generated_files_are_up_to_date() -> None:
    stale = [str(p.relative_to(ROOT)) for p in params.stale(ROOT)]
    assert stale == [], f'regenerate with `make params`: {stale}'


def copy_tree(tmp_path: Path) -> Path:
    for name in ('params', 'docs'):
        shutil.copytree(ROOT / name, tmp_path / name)
    return tmp_path


def test_check_fails_on_a_hand_edit_and_write_repairs_it(tmp_path, capsys) -> None:
    root = copy_tree(tmp_path)
    node_yaml = root / 'params' / 'vpr_node.yaml'
    node_yaml.write_text(node_yaml.read_text().replace('top_k: 5', 'top_k: 6'))
    docs = root / 'docs' / 'node.md'
    docs.write_text(docs.read_text().replace('| `top_k` | `5` |', '| `top_k` | `7` |'))
    assert params.main(['--check', '--root', str(root)]) == 1
    err = capsys.readouterr().err
    assert 'vpr_node.yaml is stale' in err and 'node.md is stale' in err
    assert 'train.yaml' not in err
    assert params.main(['--root', str(root)]) == 0
    assert params.stale(root) == []
    assert NodeConfig.from_yaml(node_yaml).top_k == NodeConfig().top_k


def test_node_yaml_round_trips_every_default_with_its_type() -> None:
    text = params.node_yaml()
    values = yaml.safe_load(text)['/**']['ros__parameters']
    assert list(values) == [spec.name for spec in PARAMETERS]
    for spec in PARAMETERS:
        # rclpy refuses an int for a double parameter: floats must read back as floats.
        if spec.is_array:  # a YAML list of floats
            assert all(type(v) is float for v in values[spec.name]), spec.name
            assert tuple(values[spec.name]) == spec.default, spec.name
            continue
        assert type(values[spec.name]) is spec.kind, spec.name
        assert values[spec.name] == spec.default, spec.name


def test_node_yaml_comments_carry_description_and_range() -> None:
    lines = params.node_yaml().splitlines()
    index = next(i for i, line in enumerate(lines) if line.strip().startswith('qos_depth:'))
    comment = ' '.join(line.strip().lstrip('# ') for line in lines[index - 2:index]
                       if line.strip().startswith('#'))
    assert 'history depth' in comment and '[1, 1000]' in comment and 'read-only' in comment
    assert all(len(line) <= params.WIDTH for line in lines)


def test_a_small_float_default_stays_a_float_in_yaml() -> None:
    # PyYAML reads a bare 1e-06 as a string; the generator must write a form it reads as float.
    assert yaml.safe_load(params._scalar(1e-6)) == 1e-6
    assert yaml.safe_load(params._scalar(1e6)) == 1e6


def test_train_yaml_round_trips_the_defaults() -> None:
    data = yaml.safe_load(params.train_yaml())
    assert TrainConfig.from_mapping(data) == TrainConfig()
    assert '# --- preprocessing' in params.train_yaml()


def test_params_yaml_reads_back_with_the_declared_types(tmp_path) -> None:
    values = {'map_path': "/tmp/it's a map", 'min_score': 1, 'top_k': 7, 'verify': 'on',
              'insert_keyframes': False, 'camera_intrinsics': [100, 100, 80, 60]}
    path = tmp_path / 'params.yaml'
    path.write_text(params.params_yaml(values))
    read = yaml.safe_load(path.read_text())[NODE_NAME]['ros__parameters']
    # an int given for a double parameter is written as a float (rclpy would refuse 1)
    assert type(read['min_score']) is float and read['min_score'] == 1.0
    assert read['camera_intrinsics'] == [100.0, 100.0, 80.0, 60.0]
    assert all(type(v) is float for v in read['camera_intrinsics'])
    config = NodeConfig.from_yaml(path)
    assert (config.map_path, config.top_k, config.verify) == ("/tmp/it's a map", 7, 'on')
    assert config.insert_keyframes is False and config.min_score == 1.0


def test_params_yaml_writes_a_deprecated_name_as_its_replacement() -> None:
    with pytest.warns(FutureWarning, match='max_depth_m is deprecated: use depth_clip_m'):
        text = params.params_yaml({'max_depth_m': 30, 'top_k': 2})
    assert yaml.safe_load(text)[NODE_NAME]['ros__parameters'] == {'depth_clip_m': 30.0,
                                                                  'top_k': 2}


def test_params_yaml_refuses_what_the_node_would_refuse() -> None:
    from dad_ros.errors import ConfigError

    with pytest.raises(ConfigError, match='unknown parameter top_kk'):
        params.params_yaml({'top_kk': 5})
    with pytest.raises(ConfigError, match='min_score'):
        params.params_yaml({'min_score': 3.0})
