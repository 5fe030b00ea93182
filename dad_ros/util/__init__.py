"""Small helpers every subpackage shares: durable file writes and device resolution.

One home each, so a fix (an fsync, a clearer error) lands everywhere at once.
"""

from dad_ros.util.atomic import atomic_path, atomic_write, fsync_directory, temporary_sibling
from dad_ros.util.device import resolve_device

__all__ = ['atomic_path', 'atomic_write', 'fsync_directory', 'resolve_device',
           'temporary_sibling']
