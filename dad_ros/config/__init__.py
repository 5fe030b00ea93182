"""Deprecated import path: the node settings live in `dad_ros.pipeline.node_config`.

Kept for one release so code importing `dad_ros.config` keeps working; it warns once on import
and is removed in the next release. (A package, not `config.py`, so git records the module as
moved to `pipeline/node_config.py`.)
"""

from __future__ import annotations

import warnings

from dad_ros.pipeline import node_config as _moved
from dad_ros.pipeline.node_config import *  # noqa: F403

warnings.warn('dad_ros.config is deprecated: import dad_ros.pipeline.node_config',
              DeprecationWarning, stacklevel=2)


def __getattr__(name: str) -> object:
    """Private names of the moved module too (`_flatten`, ...), as before the move."""
    return getattr(_moved, name)
