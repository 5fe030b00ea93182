"""Map paths under ROS_HOME per namespace, and image_transport topic names (ROS-free)."""

from __future__ import annotations

from pathlib import Path

import pytest

from dad_ros.util import topics
from dad_ros.util.ros_home import DEFAULT_MAP_PATH, namespace_path, resolve_map_path, ros_home


def test_ros_home_defaults_to_dot_ros(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv('HOME', str(tmp_path))
    assert ros_home({}) == tmp_path / '.ros'
    assert ros_home({'ROS_HOME': ''}) == tmp_path / '.ros'  # empty counts as unset
    assert ros_home({'ROS_HOME': '/data/ros'}) == Path('/data/ros')


@pytest.mark.parametrize(('namespace', 'part'), [
    ('', ''), ('/', ''), ('/robot1', '/robot1'), ('robot1/', '/robot1'), ('/a//b', '/a/b')])
def test_namespace_path(namespace, part) -> None:
    assert namespace_path(namespace) == part


def test_two_namespaces_get_two_maps() -> None:
    env = {'ROS_HOME': '/r'}
    one = resolve_map_path(DEFAULT_MAP_PATH, '/robot1', env)
    two = resolve_map_path(DEFAULT_MAP_PATH, '/robot2', env)
    assert one == Path('/r/dad_ros/robot1/map') and two == Path('/r/dad_ros/robot2/map')
    assert resolve_map_path(DEFAULT_MAP_PATH, '/', env) == Path('/r/dad_ros/map')
    assert resolve_map_path('/fixed/map', '/robot1', env) == Path('/fixed/map')


def test_unknown_placeholder_is_refused() -> None:
    with pytest.raises(ValueError, match='only {ros_home} and {namespace}'):
        resolve_map_path('{home}/map')


@pytest.mark.parametrize(('image', 'info'), [
    ('/camera/color/image_raw', '/camera/color/camera_info'),
    ('/camera/color/image_raw/compressed', '/camera/color/camera_info'),
    ('rgb/image', 'rgb/camera_info'),
    ('image', 'camera_info'),
    ('~/image', '~/camera_info'),
    ('/image', '/camera_info'),
])
def test_camera_info_beside_the_image(image, info) -> None:
    assert topics.camera_info_topic(image) == info


def test_transport_of() -> None:
    assert topics.transport_of('rgb/image/compressed') == 'compressed'
    assert topics.transport_of('depth/compressedDepth') == 'compressedDepth'
    assert topics.transport_of('compressed') == 'raw'  # a base name, not a suffix
    assert topics.transport_of('rgb/image') == 'raw'


def test_the_node_keeps_a_fleet_map_uri_and_expands_a_path(monkeypatch, tmp_path) -> None:
    from dad_ros.ros.vpr_node import map_location

    monkeypatch.setenv('ROS_HOME', str(tmp_path))
    uri = 'postgresql://dad@db:5432/fleet?host=/run/dad_ros'
    assert map_location(uri, '/robot1') == uri  # a path would collapse '//'
    assert map_location('{ros_home}/dad_ros{namespace}/map', '/robot1') == \
        str(tmp_path / 'dad_ros' / 'robot1' / 'map')
