"""colcon builds the package, and the executable `ros2 run dad_ros vpr_node` would run works."""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_FILES = ('setup.py', 'setup.cfg', 'package.xml', 'resource', 'dad_ros', 'params',
                 'launch', 'models')

pytestmark = pytest.mark.ros


def test_launch_file_compiles_and_names_the_installed_executable() -> None:
    path = ROOT / 'launch' / 'vpr.launch.py'
    text = path.read_text()
    tree = ast.parse(text, filename=str(path))
    functions = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
    assert 'generate_launch_description' in functions
    assert "executable='vpr_node'" in text and "package='dad_ros'" in text
    assert "'vpr_node.yaml'" in text and "'params'" in text


def _copy_package(dest: Path) -> None:
    dest.mkdir(parents=True)
    for name in PACKAGE_FILES:
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=shutil.ignore_patterns('__pycache__'))
        elif src.exists():
            shutil.copy2(src, dest / name)


@pytest.fixture(scope='module')
def installed(tmp_path_factory) -> dict[str, str]:
    """Build into a temporary workspace; returns the environment `source setup.bash` gives."""
    pytest.importorskip('colcon_core')
    ws = tmp_path_factory.mktemp('ws')
    _copy_package(ws / 'src' / 'dad_ros')
    env = {k: v for k, v in os.environ.items() if not k.startswith(('AMENT', 'COLCON'))}
    env['PYTHONDONTWRITEBYTECODE'] = '1'
    # Run colcon with the project interpreter so the scripts' shebang has rclpy and torch.
    result = subprocess.run(
        [sys.executable, '-m', 'colcon', '--log-base', str(ws / 'log'), 'build',
         '--build-base', str(ws / 'build'), '--install-base', str(ws / 'install'),
         '--base-paths', str(ws / 'src')],
        cwd=ws, env=env, capture_output=True, text=True, timeout=300, check=False)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    prefix = ws / 'install' / 'dad_ros'
    site = prefix / 'lib' / f'python{sys.version_info.major}.{sys.version_info.minor}' / \
        'site-packages'
    env['AMENT_PREFIX_PATH'] = os.pathsep.join([str(prefix), sys.prefix])
    env['PYTHONPATH'] = str(site)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = '91'
    env['PREFIX'] = str(prefix)
    return env


def _ros2_run_path(env: dict[str, str]) -> Path:
    """What `ros2 run dad_ros vpr_node` executes: ament prefix of dad_ros / lib / dad_ros."""
    code = ('from ament_index_python.packages import get_package_prefix;'
            'print(get_package_prefix("dad_ros"))')
    out = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == env['PREFIX']
    return Path(out) / 'lib' / 'dad_ros' / 'vpr_node'


def test_install_layout(installed) -> None:
    prefix = Path(installed['PREFIX'])
    share = prefix / 'share' / 'dad_ros'
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'dad_ros').exists()
    assert (share / 'package.xml').exists()
    assert (share / 'params' / 'vpr_node.yaml').read_text() == \
        (ROOT / 'params' / 'vpr_node.yaml').read_text()
    assert (share / 'launch' / 'vpr.launch.py').exists()
    for exe in ('vpr_node', 'dad_ros'):
        path = prefix / 'lib' / 'dad_ros' / exe
        assert path.exists() and os.access(path, os.X_OK), exe


def test_ros2_run_executable_starts_from_the_install(installed) -> None:
    exe = _ros2_run_path(installed)
    result = subprocess.run([str(exe), '--help'], env=installed, capture_output=True, text=True,
                            timeout=120, check=False)
    assert result.returncode == 0, result.stderr
    assert 'keyframe_min_interval_s' in result.stdout
    # The installed tree is complete on its own: with the venv's editable-install finder
    # (a meta-path hook that would shadow PYTHONPATH here) removed, it imports from there.
    code = ('import sys; sys.meta_path[:] = [f for f in sys.meta_path '
            'if "editable" not in getattr(f, "__module__", "")]; '
            'import dad_ros.ros.vpr_node as m, dad_ros.pipeline.recognizer; print(m.__file__)')
    where = subprocess.run([sys.executable, '-c', code], env=installed, capture_output=True,
                           text=True, check=True, cwd=installed['PREFIX']).stdout
    assert where.startswith(installed['PREFIX'])


def test_installed_node_refuses_a_missing_checkpoint_in_one_line(installed, tmp_path) -> None:
    exe = _ros2_run_path(installed)
    params = Path(installed['PREFIX']) / 'share' / 'dad_ros' / 'params' / 'vpr_node.yaml'
    result = subprocess.run(
        [str(exe), '--ros-args', '--params-file', str(params), '-p',
         f'base_checkpoint:={tmp_path / "missing.ckpt"}', '-p',
         f'map_path:={tmp_path / "map"}'],
        env=installed, capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 2
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert 'base_checkpoint' in lines[0] and 'missing.ckpt' in lines[0]
    assert not (tmp_path / 'map').exists()
