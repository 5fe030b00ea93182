"""The data layer: frames from live messages, bags and WildCross folders.

ROS-free: everything works on message fields. Light names are imported here; the readers load
on first use so `import dad_ros.data` stays cheap.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dad_ros.data.frame import Frame, Intrinsics, Pose
from dad_ros.data.images import (
    depth_to_image,
    fill_image,
    image_to_depth,
    image_to_rgb,
    rgb_to_image,
)
from dad_ros.data.stream import FrameStream, ReadStats
from dad_ros.data.sync import ApproximateTimeSynchronizer
from dad_ros.util.lazy import lazy_getattr

_LAZY = {
    'open_frames': 'dad_ros.data.source',
    'read_bag': 'dad_ros.data.bag',
    'BagReader': 'dad_ros.data.bag',
    'read_sequence': 'dad_ros.data.sequence',
    'write_sequence': 'dad_ros.data.sequence',
    'SequenceReader': 'dad_ros.data.sequence',
    'BagWriter': 'dad_ros.data.bagwrite',
}

__all__ = [
    'ApproximateTimeSynchronizer',
    'BagReader',
    'BagWriter',
    'Frame',
    'FrameStream',
    'Intrinsics',
    'Pose',
    'ReadStats',
    'SequenceReader',
    'depth_to_image',
    'fill_image',
    'image_to_depth',
    'image_to_rgb',
    'open_frames',
    'read_bag',
    'read_sequence',
    'rgb_to_image',
    'write_sequence',
]


if TYPE_CHECKING:
    from dad_ros.data.bag import BagReader, read_bag
    from dad_ros.data.bagwrite import BagWriter
    from dad_ros.data.sequence import SequenceReader, read_sequence, write_sequence
    from dad_ros.data.source import open_frames

__getattr__ = lazy_getattr(__name__, _LAZY)
