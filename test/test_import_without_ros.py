"""The core must import on machines without ROS: only dad_ros.ros may touch rclpy."""

from __future__ import annotations

import pkgutil
import subprocess
import sys
from pathlib import Path

import dad_ros

ROS_MODULES = ('rclpy', 'sensor_msgs', 'std_msgs', 'geometry_msgs', 'nav_msgs',
               'visualization_msgs', 'diagnostic_msgs', 'std_srvs', 'rosgraph_msgs',
               'message_filters', 'cv_bridge', 'dad_ros_interfaces', 'lifecycle_msgs',
               'builtin_interfaces')


def core_modules() -> list[str]:
    root = Path(dad_ros.__file__).parent
    names = []
    for info in pkgutil.walk_packages([str(root)], prefix='dad_ros.'):
        if info.name.startswith('dad_ros.ros') or info.name == 'dad_ros.__main__':
            continue
        names.append(info.name)
    return names


def test_core_imports_with_ros_blocked() -> None:
    modules = core_modules()
    assert 'dad_ros.cli' in modules
    script = f"""
import importlib, sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in {ROS_MODULES!r}:
            raise ImportError('blocked ROS import: ' + name)
        return None
sys.meta_path.insert(0, Block())
for name in {modules!r}:
    importlib.import_module(name)
print('ok', len({modules!r}))
"""
    result = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                            check=False)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith('ok')


def test_cli_help_lists_every_command_with_its_help(capsys) -> None:
    import importlib

    from dad_ros.cli import COMMANDS, main

    try:
        main(['--help'])
    except SystemExit as exc:
        assert exc.code == 0
    out = capsys.readouterr().out
    for name in COMMANDS:
        summary = importlib.import_module(f'dad_ros.commands.{name}').HELP
        # argparse wraps the summary; its first words follow the command name.
        assert f'{name}  ' in out or f'{name}\n' in out, name
        assert ' '.join(summary.split()[:3]) in ' '.join(out.split()), name
