"""Errors of the loop-closure and pose-graph evaluation."""

from __future__ import annotations

from dad_ros.errors import DadRosError


class LoopDataError(DadRosError, ValueError):
    """An edges/candidates file or a ground-truth trajectory the evaluation cannot use.

    Also a ValueError: the pure helpers raised ValueError before they had a family.
    """


class MissingDependencyError(DadRosError):
    """An optional dependency (an extra of setup.py) that this tool needs is not installed."""
