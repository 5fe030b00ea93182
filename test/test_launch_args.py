"""The launch file's argument logic (dad_ros.ros.launch_args), without `launch` installed."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from dad_ros.ros.launch_args import OVERRIDES, node_settings, normalise_namespace

LAUNCH_FILE = Path(__file__).resolve().parents[1] / 'launch' / 'vpr.launch.py'


def test_defaults_are_root_info_no_respawn() -> None:
    s = node_settings({})
    assert (s.namespace, s.ros_arguments, s.respawn, s.respawn_delay, s.use_sim_time) == (
        '', ['--log-level', 'info'], False, 0.0, False)
    assert s.overrides == {} and s.remappings == []


def test_namespace_log_level_respawn() -> None:
    s = node_settings({'namespace': '/robot1/', 'log_level': 'DEBUG', 'use_respawn': 'True',
                       'use_sim_time': 'true', 'loop_topic': '/lio_loop/loop_closure_detection',
                       'map_path': '/maps/r1', 'rgb_topic': ''})
    assert s.namespace == 'robot1'
    assert s.ros_arguments == ['--log-level', 'debug']
    assert s.respawn and s.respawn_delay == 2.0 and s.use_sim_time
    assert s.overrides == {'map_path': '/maps/r1'}  # empty ones keep the params file's value
    assert s.remappings == [('~/loop_closure', '/lio_loop/loop_closure_detection')]


@pytest.mark.parametrize(('args', 'match'), [
    ({'log_level': 'verbose'}, r"log_level:='verbose': one of debug, info"),
    ({'use_respawn': 'maybe'}, r"use_respawn:='maybe' is not true or false"),
])
def test_bad_arguments_name_the_problem(args, match) -> None:
    with pytest.raises(ValueError, match=match):
        node_settings(args)


@pytest.mark.parametrize(('given', 'expected'), [('', ''), ('/', ''), ('robot1', 'robot1'),
                                                 ('/fleet/robot2/', 'fleet/robot2')])
def test_normalise_namespace(given, expected) -> None:
    assert normalise_namespace(given) == expected


def test_launch_file_declares_every_argument_it_reads() -> None:
    """The launch file (not importable here) declares namespace, log_level, use_respawn."""
    tree = ast.parse(LAUNCH_FILE.read_text())
    declared = {node.args[0].value for node in ast.walk(tree)
                if isinstance(node, ast.Call) and getattr(node.func, 'id', '') ==
                'DeclareLaunchArgument' and node.args and isinstance(node.args[0], ast.Constant)}
    assert {'params_file', 'namespace', 'log_level', 'use_respawn', 'use_sim_time',
            'loop_topic'} <= declared
    assert 'for name in OVERRIDES' in LAUNCH_FILE.read_text() and OVERRIDES
