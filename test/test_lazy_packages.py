"""Lazy packages: every lazy name resolves, is exported, and is typed (a TYPE_CHECKING import)."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGES = ('dad_ros.data', 'dad_ros.depth', 'dad_ros.mapping', 'dad_ros.verify')


def _type_checking_names(path: Path) -> set[str]:
    names = set()
    for node in ast.parse(path.read_text(encoding='utf-8')).body:
        if isinstance(node, ast.If) and getattr(node.test, 'id', None) == 'TYPE_CHECKING':
            for item in node.body:
                if isinstance(item, ast.ImportFrom):
                    names.update(alias.asname or alias.name for alias in item.names)
    return names


@pytest.mark.parametrize('name', PACKAGES)
def test_lazy_names_resolve_are_exported_and_typed(name) -> None:
    package = importlib.import_module(name)
    lazy = package._LAZY
    assert set(lazy) <= set(package.__all__)
    assert set(lazy) == _type_checking_names(Path(package.__file__))
    for attr, module in lazy.items():
        assert getattr(package, attr) is getattr(importlib.import_module(module), attr)
    with pytest.raises(AttributeError, match=f'{name}.*no_such_name'):
        package.no_such_name  # noqa: B018


def test_importing_the_packages_loads_none_of_the_heavy_modules() -> None:
    code = ('import sys, dad_ros.data, dad_ros.depth, dad_ros.mapping, dad_ros.verify\n'
            "heavy = [m for m in ('torch', 'faiss', 'cv2', 'rosbags') if m in sys.modules]\n"
            'assert not heavy, heavy\n')
    subprocess.run([sys.executable, '-c', code], check=True)
