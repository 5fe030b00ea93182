"""NodeConfig: the node's settings validated without ROS, and the shipped params YAML."""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path

import pytest
import yaml
from hypothesis import given
from hypothesis import strategies as st

from dad_ros.errors import ConfigError
from dad_ros.pipeline.node_config import (
    DEPRECATED_NAMES,
    PARAMETERS,
    SPECS,
    NodeConfig,
    load_params_yaml,
    param,
    parameter_table,
)

ROOT = Path(__file__).resolve().parents[1]
PARAMS_YAML = ROOT / 'params' / 'vpr_node.yaml'

FIXED_NAMES = ('base_checkpoint', 'dad_checkpoint', 'map_path', 'rgb_topic', 'depth_topic',
               'odom_topic', 'device', 'image_size', 'min_score', 'top_k', 'exclude_recent_s',
               'keyframe_min_interval_s', 'keyframe_min_distance_m')


def test_fixed_parameter_names_exist() -> None:
    for name in FIXED_NAMES:
        assert name in SPECS


def test_parameter_table_is_the_dataclass_fields() -> None:
    hints = typing.get_type_hints(NodeConfig)
    params = [f for f in dataclasses.fields(NodeConfig) if f.name != 'extra']
    assert [f.name for f in params] == [spec.name for spec in PARAMETERS]
    for f, spec in zip(params, PARAMETERS, strict=True):
        assert f.default == spec.default, spec.name
        # What mypy sees (the annotation) is what the node declares and checks.
        if spec.is_array:
            assert typing.get_origin(hints[spec.name]) is tuple, spec.name
            assert typing.get_args(hints[spec.name]) == (float, ...), spec.name
        else:
            assert hints[spec.name] is spec.kind, spec.name
        assert spec.description


@pytest.mark.parametrize(('annotation', 'default', 'kwargs', 'match'), [
    ('float', 1, {}, 'annotated float but its default 1 is int'),
    ('int', 1, {'low': 0}, 'give both low and high'),
    ('tuple[float, ...]', (1.0, 2), {}, 'tuple of floats'),
    ('tuple[float, ...]', (), {}, 'non-empty tuple'),
    ('float', (1.0,), {}, 'annotated float but its default'),
])
def test_a_mistyped_parameter_field_fails_at_definition(annotation, default, kwargs,
                                                        match) -> None:
    cls = dataclasses.make_dataclass(
        'Bad', [('x', annotation, param(default, 'x', **kwargs))], frozen=True)
    with pytest.raises(TypeError, match=match):
        parameter_table(cls)
    assert parameter_table(dataclasses.make_dataclass(
        'Good', [('x', 'float', param(1.0, 'x', low=0.0, high=2.0))]))[0].high == 2.0


def test_shipped_yaml_has_every_parameter_with_its_default() -> None:
    data = yaml.safe_load(PARAMS_YAML.read_text())
    params = data['/**']['ros__parameters']
    assert list(params) == [spec.name for spec in PARAMETERS]
    config = NodeConfig.from_yaml(PARAMS_YAML)
    assert config == NodeConfig()
    for spec in PARAMETERS:
        # rclpy refuses an int for a double parameter: floats must be written as floats.
        if spec.is_array:
            assert all(type(v) is float for v in params[spec.name]), spec.name
        else:
            assert type(params[spec.name]) is spec.kind, spec.name


@pytest.mark.parametrize('spec', [s for s in PARAMETERS if s.low is not None],
                         ids=lambda s: s.name)
def test_out_of_range_values_are_rejected(spec) -> None:
    below = spec.low - (1 if spec.kind is int else 1e-3 * max(1.0, abs(spec.low)))
    above = spec.high + (1 if spec.kind is int else 1e-3 * max(1.0, abs(spec.high)))
    for value in (below, above):
        with pytest.raises(ConfigError, match=f'{spec.name} .* out of range'):
            NodeConfig.from_mapping({spec.name: spec.kind(value)})
    assert getattr(NodeConfig.from_mapping({spec.name: spec.low}), spec.name) == spec.low
    assert getattr(NodeConfig.from_mapping({spec.name: spec.high}), spec.name) == spec.high


@pytest.mark.parametrize('spec', [s for s in PARAMETERS if s.choices], ids=lambda s: s.name)
def test_choices_are_enforced(spec) -> None:
    for listed in spec.choices:
        choice = listed.replace('cuda:N', 'cuda:1')  # the device list shows a pattern
        assert getattr(NodeConfig.from_mapping({spec.name: choice}), spec.name) == choice
    with pytest.raises(ConfigError, match=f'{spec.name} .* not one of'):
        NodeConfig.from_mapping({spec.name: 'bogus'})


@pytest.mark.parametrize(('name', 'value'), [
    ('top_k', 2.5), ('top_k', True), ('min_score', 'high'), ('insert_keyframes', 1),
    ('rgb_topic', 3), ('min_score', float('nan')),
])
def test_wrong_types_are_rejected(name, value) -> None:
    with pytest.raises(ConfigError, match=name):
        NodeConfig.from_mapping({name: value})


def test_int_is_accepted_for_float_parameters() -> None:
    config = NodeConfig.from_mapping({'min_score': 1, 'exclude_recent_s': 10})
    assert config.min_score == 1.0 and isinstance(config.min_score, float)
    assert config.exclude_recent_s == 10.0


def test_unknown_parameter_names_a_hint() -> None:
    with pytest.raises(ConfigError, match=r'unknown parameter top_kk .*top_k'):
        NodeConfig.from_mapping({'top_kk': 3})
    config = NodeConfig.from_mapping({'top_kk': 3}, strict=False)
    assert config.extra == {'top_kk': 3}


@pytest.mark.parametrize('old, new, value', [('consistency_frames', 'match_consistency_frames', 3),
                                            ('depth_max_m', 'depth_metric_range_m', 20.0),
                                            ('max_depth_m', 'depth_clip_m', 30.0)])
def test_deprecated_names_set_the_new_parameter_with_a_warning(old, new, value) -> None:
    assert DEPRECATED_NAMES[old] == new
    with pytest.warns(FutureWarning, match=f'parameter {old} is deprecated: use {new}$'):
        config = NodeConfig.from_mapping({old: value})
    assert getattr(config, new) == value != SPECS[new].default
    assert config.extra == {}


def test_the_new_name_wins_over_its_deprecated_alias(tmp_path) -> None:
    path = tmp_path / 'old.yaml'
    path.write_text('vpr_node:\n  ros__parameters:\n    consistency_frames: 4\n'
                    '    match_consistency_frames: 2\n    max_depth_m: 30.0\n')
    with pytest.warns(FutureWarning) as caught:
        config = NodeConfig.from_yaml(path)
    assert (config.match_consistency_frames, config.depth_clip_m) == (2, 30.0)
    assert sorted(str(w.message) for w in caught) == [
        'parameter consistency_frames is deprecated: use match_consistency_frames (both are '
        'given: match_consistency_frames wins)',
        'parameter max_depth_m is deprecated: use depth_clip_m']


def test_deprecated_names_are_checked_like_the_new_ones() -> None:
    with pytest.warns(FutureWarning), pytest.raises(ConfigError, match='match_consistency_frames'):
        NodeConfig.from_mapping({'consistency_frames': 0})
    with pytest.raises(ConfigError, match='unknown parameter consistency_framez'):
        NodeConfig.from_mapping({'consistency_framez': 2})


def test_ros_parameters_go_to_extra() -> None:
    config = NodeConfig.from_mapping({'use_sim_time': True, 'top_k': 3})
    assert config.top_k == 3
    assert config.extra == {'use_sim_time': True}


def test_dad_without_depth_needs_teacher_fallback() -> None:
    with pytest.raises(ConfigError, match='depth_topic is empty'):
        NodeConfig(dad_checkpoint='dad.pt', depth_topic='')
    config = NodeConfig(dad_checkpoint='dad.pt', depth_topic='', teacher_without_depth=True)
    assert not config.use_depth
    assert NodeConfig(dad_checkpoint='dad.pt').use_depth
    assert not NodeConfig().use_depth


@pytest.mark.parametrize('name', ['rgb_topic', 'map_path'])
def test_required_strings(name) -> None:
    with pytest.raises(ConfigError, match=name):
        NodeConfig.from_mapping({name: ''})


def test_replace_validates_again() -> None:
    config = NodeConfig()
    assert config.replace(top_k=7).top_k == 7
    with pytest.raises(ConfigError, match='top_k'):
        config.replace(top_k=0)


@pytest.mark.parametrize(('topic', 'transport', 'expected'), [
    ('/camera/color/image_raw', 'auto', False),
    ('/camera/color/image_raw/compressed', 'auto', True),
    ('/camera/color/image_raw', 'compressed', True),
    ('/camera/color/image_raw/compressed', 'raw', False),
    ('rgb/image', 'auto', False),
    ('rgb/image', 'compressed', True),
])
def test_rgb_transport(topic, transport, expected) -> None:
    config = NodeConfig(rgb_topic=topic, rgb_transport=transport)
    assert config.rgb_compressed is expected


@pytest.mark.parametrize(('topic', 'transport', 'subscribed'), [
    ('rgb/image', 'auto', 'rgb/image'),
    ('rgb/image', 'compressed', 'rgb/image/compressed'),  # as image_transport names it
    ('rgb/image/compressed', 'compressed', 'rgb/image/compressed'),  # not doubled
    ('/cam/image_raw/compressed', 'raw', '/cam/image_raw'),
])
def test_compressed_transport_subscribes_the_image_transport_topic(topic, transport,
                                                                   subscribed) -> None:
    assert NodeConfig(rgb_topic=topic, rgb_transport=transport).rgb_subscription == subscribed


def test_relative_defaults_stay_relative() -> None:
    """rtabmap/cslam-style defaults resolve under the node's namespace; remap them."""
    config = NodeConfig()
    assert (config.rgb_topic, config.depth_topic, config.odom_topic) == (
        'rgb/image', 'depth/image', 'odom')
    assert config.camera_info == 'rgb/camera_info'
    assert NodeConfig(rgb_topic='image').camera_info == 'camera_info'
    assert NodeConfig(rgb_topic='rgb/image/compressed').camera_info == 'rgb/camera_info'
    assert NodeConfig(depth_transport='compressedDepth').depth_subscription == \
        'depth/image/compressedDepth'


def test_depth_transport() -> None:
    assert NodeConfig(depth_topic='/d/image_raw/compressedDepth').depth_compressed
    assert not NodeConfig(depth_topic='/d/image_raw').depth_compressed
    assert NodeConfig(depth_transport='compressedDepth').depth_compressed
    assert NodeConfig(depth_transport='compressedDepth').depth_subscription.endswith(
        '/compressedDepth')


def test_map_dir_expands_home(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv('HOME', str(tmp_path))
    assert NodeConfig(map_path='~/m').map_dir == tmp_path / 'm'


def test_default_map_dir_lives_under_ros_home(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv('HOME', str(tmp_path))
    monkeypatch.delenv('ROS_HOME', raising=False)
    assert NodeConfig().map_dir == tmp_path / '.ros' / 'dad_ros' / 'map'
    monkeypatch.setenv('ROS_HOME', str(tmp_path / 'rh'))
    assert NodeConfig().map_dir == tmp_path / 'rh' / 'dad_ros' / 'map'
    with pytest.raises(ConfigError, match=r'map_path .*only \{ros_home\} and \{namespace\}'):
        NodeConfig(map_path='{robot}/map')


def test_yaml_wildcard_block_is_overridden_by_node_block(tmp_path) -> None:
    path = tmp_path / 'p.yaml'
    path.write_text('/**:\n  ros__parameters:\n    top_k: 3\n    use_sim_time: true\n'
                    'vpr_node:\n  ros__parameters:\n    top_k: 4\n    min_score: 0.9\n')
    values = load_params_yaml(path)
    assert values == {'top_k': 4, 'use_sim_time': True, 'min_score': 0.9}
    config = NodeConfig.from_yaml(path)
    assert (config.top_k, config.min_score) == (4, 0.9)


@pytest.mark.parametrize(('text', 'match'), [
    ('other:\n  ros__parameters: {}\n', 'no vpr_node: ros__parameters'),
    ('vpr_node:\n  top_k: 3\n', 'no ros__parameters'),
    ('- 1\n- 2\n', 'not a mapping'),
    ('vpr_node: [unclosed\n', 'cannot read'),
])
def test_bad_yaml_files(tmp_path, text, match) -> None:
    path = tmp_path / 'p.yaml'
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        NodeConfig.from_yaml(path)


def test_missing_yaml_file(tmp_path) -> None:
    with pytest.raises(ConfigError, match='does not exist'):
        NodeConfig.from_yaml(tmp_path / 'nope.yaml')


@given(st.dictionaries(st.sampled_from([s.name for s in PARAMETERS if s.kind is float]),
                       st.floats(allow_nan=False, allow_infinity=False, width=64)))
def test_float_parameters_accept_exactly_their_range(values) -> None:
    in_range = all(SPECS[n].low <= v <= SPECS[n].high for n, v in values.items())
    if in_range:
        config = NodeConfig.from_mapping(values)
        assert all(getattr(config, n) == v for n, v in values.items())
    else:
        with pytest.raises(ConfigError, match='out of range'):
            NodeConfig.from_mapping(values)


def test_double_arrays_take_any_sequence_of_numbers_of_their_length() -> None:
    import array

    config = NodeConfig.from_mapping({'camera_intrinsics': [300, 301.5, 159.5, 119.5]})
    assert config.camera_intrinsics == (300.0, 301.5, 159.5, 119.5)
    assert all(type(v) is float for v in config.camera_intrinsics)
    # rclpy hands double arrays back as array.array('d')
    values = array.array('d', [0.1, 0.0, 0.2, 0.0, 0.0, 0.0, 1.0])
    assert NodeConfig(camera_to_base=values).camera_to_base == tuple(values)
    for bad, match in [([1.0, 2.0], 'needs 4 numbers, got 2'), ('1 2 3 4', 'list of 4'),
                       ([1.0, True, 0.0, 0.0], 'list of 4'), ([1.0, 1.0, float('nan'), 1.0],
                                                            'finite'),
                       ([-1.0, 1.0, 0.0, 0.0], 'fx and fy must be positive')]:
        with pytest.raises(ConfigError, match=match):
            NodeConfig.from_mapping({'camera_intrinsics': bad})
    with pytest.raises(ConfigError, match='unit quaternion'):
        NodeConfig(camera_to_base=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))


def test_verification_follows_depth_and_the_camera_info_topic_follows_rgb() -> None:
    assert not NodeConfig().verifies  # no DAD checkpoint: no depth, loops go out unverified
    dad = NodeConfig(dad_checkpoint='dad.pt')
    assert dad.verifies and dad.subscribes_depth
    assert not dad.replace(verify='off').verifies
    teacher = NodeConfig(verify='on')
    assert teacher.verifies and teacher.subscribes_depth and not teacher.use_depth
    with pytest.raises(ConfigError, match='verify is on but depth_topic is empty'):
        NodeConfig(verify='on', depth_topic='')
    # DAv2 depth is not metric enough to lift features: verification uses the sensor's depth
    dav2 = NodeConfig(dad_checkpoint='dad.pt', depth_source='dav2', depth_checkpoint='v.pth')
    assert not dav2.verifies and not dav2.subscribes_depth
    assert dav2.replace(verify='on').verifies and dav2.replace(verify='on').subscribes_depth
    assert NodeConfig(rgb_topic='/camera/color/image_raw').camera_info == \
        '/camera/color/camera_info'
    assert NodeConfig(rgb_topic='/cam/image_raw/compressed').camera_info == '/cam/camera_info'
    assert NodeConfig(camera_info_topic='/k').camera_info == '/k'
    assert NodeConfig().default_camera_to_base
