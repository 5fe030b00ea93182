"""Errors of the data layer (all are DadRosError, so the CLI reports them in one line)."""

from __future__ import annotations

from dad_ros.errors import BagDataError, ImageFormatError


class SequenceError(BagDataError):
    """A WildCross sequence folder is missing, inconsistent or cannot be written."""


__all__ = ['BagDataError', 'ImageFormatError', 'SequenceError']
