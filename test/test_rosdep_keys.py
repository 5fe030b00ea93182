"""package.xml names only keys `rosdep install` resolves (pinned copy of ros/rosdistro)."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
KEYS = Path(__file__).with_name('data') / 'rosdep_keys.yaml'
DEPEND_TAGS = ('depend', 'build_depend', 'buildtool_depend', 'exec_depend', 'test_depend',
               'build_export_depend', 'doc_depend')


def _keys() -> dict[str, Any]:
    return yaml.safe_load(KEYS.read_text(encoding='utf-8'))


def _package_keys() -> list[str]:
    root = ET.parse(ROOT / 'package.xml').getroot()
    return [el.text.strip() for tag in DEPEND_TAGS for el in root.iter(tag) if el.text]


def _workspace_packages() -> set[str]:
    """Packages this repository holds (`rosdep install --ignore-src` skips them)."""
    return {ET.parse(p).getroot().findtext('name', '').strip()
            for p in ROOT.glob('interfaces/*/package.xml')}


def _ubuntu_rule(entry: Any, release: str) -> Any:
    """What rosdep installs on Ubuntu `release` for one python.yaml entry (None: nothing)."""
    rule = entry.get('ubuntu', entry.get('*')) if isinstance(entry, dict) else None
    if isinstance(rule, dict) and not ({'pip', 'apt'} & set(rule)):
        rule = rule.get(release, rule.get('*'))
    return rule


def test_pinned_copy_names_its_source() -> None:
    """The pinned copy says which ros/rosdistro commit it was taken from."""
    source = _keys()['source']
    repo, commit = source.split('@')
    assert repo == 'ros/rosdistro'
    assert len(commit) == 40


@pytest.mark.parametrize('key', _package_keys())
def test_every_package_xml_key_exists(key: str) -> None:
    """Each dependency is a Jazzy package or a rosdep/python.yaml key."""
    keys = _keys()
    if key in _workspace_packages():
        return  # built from source beside dad_ros, never looked up
    assert key in keys['ros_packages'] or key in keys['system_keys'], (
        f'{key} is not a rosdep key (not in ros/rosdistro jazzy/distribution.yaml or '
        'rosdep/python.yaml): rosdep install would fail')


@pytest.mark.parametrize('key', [k for k in _package_keys() if k.startswith('python3-')])
def test_system_keys_resolve_on_noble(key: str) -> None:
    """Jazzy's Ubuntu (noble) has an install rule for every system key."""
    assert _ubuntu_rule(_keys()['system_keys'][key], 'noble'), f'{key}: no rule for noble'


def test_the_old_pip_keys_are_gone() -> None:
    """python3-torch-pip and python3-faiss-pip never existed in rosdep (issue 22)."""
    keys = _package_keys()
    assert 'python3-torch' in keys and 'python3-faiss' in keys
    assert not {'python3-torch-pip', 'python3-faiss-pip'} & set(keys)
