"""Deprecated import path: the recognizer lives in `dad_ros.pipeline` now.

`PlaceRecognizer`/`Query` in `pipeline.recognizer`, the keyframe gate (`KeyframeGate`,
`KeyframePolicy`, `OdometryCache`, `Offer`) in `pipeline.gate`, the config adapters
(`selector_config`, `step_config`, `open_depth_provider`, `weights_fingerprint`) in
`pipeline.assemble`.

Kept for one release so code importing `dad_ros.recognizer` keeps working; it warns once on
import and is removed in the next release. (A package, not `recognizer.py`, so git records the
module as moved to `pipeline/recognizer.py`.)
"""

from __future__ import annotations

import warnings

from dad_ros.pipeline import assemble as _assemble
from dad_ros.pipeline import gate as _gate
from dad_ros.pipeline import recognizer as _moved
from dad_ros.pipeline.assemble import *  # noqa: F403
from dad_ros.pipeline.gate import *  # noqa: F403
from dad_ros.pipeline.recognizer import *  # noqa: F403

warnings.warn('dad_ros.recognizer is deprecated: import dad_ros.pipeline.recognizer, '
              '.gate or .assemble', DeprecationWarning, stacklevel=2)


def __getattr__(name: str) -> object:
    """Private names of the moved modules too, as before the move."""
    for module in (_moved, _gate, _assemble):
        if hasattr(module, name):
            return getattr(module, name)
    raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
