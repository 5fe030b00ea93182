"""The development lock: every dependency pinned exactly, and the project venv built from it."""

from __future__ import annotations

import ast
import sys
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / 'requirements' / 'lock.txt'


def _lock() -> dict[str, str]:
    pins: dict[str, str] = {}
    for line in LOCK.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith('#'):
            continue
        name, sep, version = line.partition('==')
        assert sep and version and ';' not in line, f'lock line {line!r} is not an exact pin'
        pins[canonicalize_name(name)] = version
    return pins


def _setup_requirements() -> list[Requirement]:
    """install_requires and every extra, read from setup.py's source (not a stale install)."""
    tree = ast.parse((ROOT / 'setup.py').read_text())
    reqs: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.keyword) and node.arg == 'install_requires':
            reqs += ast.literal_eval(node.value)
        if isinstance(node, ast.keyword) and node.arg == 'extras_require':
            for extra in ast.literal_eval(node.value).values():
                reqs += extra
    assert reqs, 'setup.py lists no requirements: the parser no longer finds them'
    return [Requirement(r) for r in reqs]


def test_every_declared_requirement_is_pinned_within_its_range() -> None:
    pins = _lock()
    for req in _setup_requirements():
        name = canonicalize_name(req.name)
        assert name in pins, f'{req.name} is in setup.py but not in requirements/lock.txt'
        assert req.specifier.contains(Version(pins[name]), prereleases=True), (
            f'lock pins {req.name}=={pins[name]} outside setup.py\'s range {req.specifier}')


def test_tools_whose_rules_gate_ci_are_pinned() -> None:
    pins = _lock()
    for tool in ('mypy', 'ruff', 'pytest', 'hypothesis', 'torch', 'numpy',
                 'opencv-python-headless', 'pip', 'setuptools'):
        assert tool in pins, f'{tool} must be pinned in requirements/lock.txt'


def test_user_ranges_are_bounded_above() -> None:
    """Users get ranges, not pins, but a new major release must not arrive unreviewed."""
    for req in _setup_requirements():
        if req.name.startswith('ros-jazzy') or req.name in {'setuptools'}:
            continue  # the ROS wheels follow the distro; setuptools is capped already
        if any(spec.operator in {'<', '<=', '==', '~='} for spec in req.specifier):
            continue
        if req.name in {'pytest', 'hypothesis', 'psutil', 'ruff', 'mypy', 'types-PyYAML',
                        'types-tqdm', 'colcon-core', 'colcon-ros', 'colcon-python-setup-py'}:
            continue  # development tools: exact in the lock, which is what developers use
        pytest.fail(f'{req} has no upper bound')


@pytest.mark.skipif(Path(sys.prefix).resolve() != (ROOT / '.venv').resolve(),
                    reason='runs only in the project venv that make install builds from the lock')
def test_project_venv_matches_the_lock() -> None:
    wrong = []
    for name, version in _lock().items():
        try:
            installed = metadata.version(name)
        except metadata.PackageNotFoundError:
            wrong.append(f'{name} missing (lock {version})')
            continue
        if Version(installed).public != Version(version).public:
            wrong.append(f'{name} {installed} (lock {version})')
    assert not wrong, 'the venv drifted from requirements/lock.txt (make clean install): ' + \
        ', '.join(wrong)
