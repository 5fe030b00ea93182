"""Errors of the descriptor map: one family under MapError so callers can catch them together."""

from __future__ import annotations

from dad_ros.errors import MapError

__all__ = ['MapCorruptError', 'MapError', 'MapLockedError', 'MapMismatchError']


class MapCorruptError(MapError):
    """A map file (manifest, database or index) is unreadable, truncated or inconsistent."""


class MapMismatchError(MapError):
    """The map was built for another descriptor dimension or model fingerprint."""


class MapLockedError(MapError):
    """Another process holds the map open for writing."""
