"""Deprecated import path: the recognizer lives in `dad_ros.pipeline.recognizer`.

Kept for one release so code importing `dad_ros.recognizer` keeps working; it warns once on
import and is removed in the next release. (A package, not `recognizer.py`, so git records the
module as moved to `pipeline/recognizer.py`.)
"""

from __future__ import annotations

import warnings

from dad_ros.pipeline import recognizer as _moved
from dad_ros.pipeline.recognizer import *  # noqa: F403

warnings.warn('dad_ros.recognizer is deprecated: import dad_ros.pipeline.recognizer',
              DeprecationWarning, stacklevel=2)


def __getattr__(name: str) -> object:
    """Private names of the moved module too, as before the move."""
    return getattr(_moved, name)
