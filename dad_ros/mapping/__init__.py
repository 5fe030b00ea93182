"""Persistent descriptor map, loop-closure candidate selection and retrieval metrics (ROS-free).

Importing this package is cheap: faiss and SQLite load only when a map is opened.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dad_ros.util.lazy import lazy_getattr

__all__ = [
    'Candidate',
    'CandidateSelector',
    'DescriptorMap',
    'IndexConfig',
    'MapCorruptError',
    'MapError',
    'MapLockedError',
    'MapMismatchError',
    'MapOptions',
    'Match',
    'Record',
    'SelectorConfig',
]

_LAZY = {
    'DescriptorMap': 'dad_ros.mapping.descriptor_map',
    'MapOptions': 'dad_ros.mapping.descriptor_map',
    'Match': 'dad_ros.mapping.records',
    'Record': 'dad_ros.mapping.records',
    'IndexConfig': 'dad_ros.mapping.index',
    'Candidate': 'dad_ros.mapping.loop_closure',
    'CandidateSelector': 'dad_ros.mapping.loop_closure',
    'SelectorConfig': 'dad_ros.mapping.selector_config',
    'MapCorruptError': 'dad_ros.mapping.errors',
    'MapError': 'dad_ros.mapping.errors',
    'MapLockedError': 'dad_ros.mapping.errors',
    'MapMismatchError': 'dad_ros.mapping.errors',
}

if TYPE_CHECKING:
    from dad_ros.mapping.descriptor_map import DescriptorMap, MapOptions
    from dad_ros.mapping.errors import (
        MapCorruptError,
        MapError,
        MapLockedError,
        MapMismatchError,
    )
    from dad_ros.mapping.index import IndexConfig
    from dad_ros.mapping.loop_closure import Candidate, CandidateSelector
    from dad_ros.mapping.records import Match, Record
    from dad_ros.mapping.selector_config import SelectorConfig


__getattr__ = lazy_getattr(__name__, _LAZY)
