"""Packages whose public names load on first use (PEP 562), so `import dad_ros.x` stays cheap.

A package lists ``{name: module}`` and sets ``__getattr__ = lazy_getattr(__name__, LAZY)``;
it also imports the same names under ``if TYPE_CHECKING:`` so type checkers see real types
instead of ``Any``.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Mapping


def lazy_getattr(package: str, names: Mapping[str, str]) -> Callable[[str], object]:
    """A module ``__getattr__`` that imports ``names[name]`` when ``name`` is first used.

    The value is then stored in the package, so later lookups are plain attribute reads.
    """
    def __getattr__(name: str) -> object:
        module = names.get(name)
        if module is None:
            raise AttributeError(f'module {package!r} has no attribute {name!r}')
        value = getattr(importlib.import_module(module), name)
        setattr(sys.modules[package], name, value)
        return value

    return __getattr__
