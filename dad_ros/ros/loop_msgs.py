"""LoopRecord <-> `dad_ros_interfaces` messages, and a bounded history for get_loop_closures.

The reading direction is ROS-free (`dad_ros.verify.loop_record`, shared with the bag readers);
this module builds the rclpy messages and keeps what the node published, so a back end that
starts late can ask for it.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Iterable, Sequence
from types import ModuleType
from typing import TYPE_CHECKING

from builtin_interfaces.msg import Time

from dad_ros.errors import ConfigError
from dad_ros.util.se3 import split_transform
from dad_ros.util.stamps import NS_PER_S, stamp_to_ns
from dad_ros.verify.loop_record import (
    LOOP_CLOSURE_VERSION,
    LoopRecord,
    record_from_message,
    records_from_array,
)

if TYPE_CHECKING:
    from dad_ros_interfaces.msg import LoopClosure, LoopClosureArray

__all__ = ['LoopHistory', 'interfaces', 'loop_closure_array', 'loop_closure_message',
           'ns_to_time', 'record_from_message', 'records_from_array']

#: How many published loop closures the node keeps for `~/get_loop_closures`.
HISTORY_SIZE = 10_000


def interfaces() -> ModuleType:
    """The generated `dad_ros_interfaces.msg` module, or a one-line error on how to build it."""
    try:
        from dad_ros_interfaces import msg
    except ImportError as err:
        raise ConfigError(f'dad_ros_interfaces is not importable ({err}): run `make install` '
                          '(it builds interfaces/dad_ros_interfaces into install/), or build '
                          'it with colcon and source install/setup.bash') from None
    return msg


def ns_to_time(ns: int) -> Time:
    """builtin_interfaces/Time of integer nanoseconds, exactly."""
    return Time(sec=int(ns) // NS_PER_S, nanosec=int(ns) % NS_PER_S)


def loop_closure_message(record: LoopRecord, frame_id: str) -> LoopClosure:
    """The typed LoopClosure of one record; header = query stamp and `frame_id` (base frame)."""
    msg = interfaces().LoopClosure()
    edge = record.edge
    msg.version = LOOP_CLOSURE_VERSION
    msg.header.stamp = ns_to_time(record.query_stamp_ns)
    msg.header.frame_id = frame_id
    msg.query_stamp = ns_to_time(record.query_stamp_ns)
    msg.match_stamp = ns_to_time(record.match_stamp_ns)
    msg.query_id, msg.match_id = int(edge.query_id), int(edge.match_id)
    msg.query_robot, msg.match_robot = record.query_robot, record.match_robot
    msg.query_session, msg.match_session = int(record.query_session), int(record.match_session)
    xyz, quat = split_transform(edge.T_match_query)
    pose = msg.t_match_query.pose
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in xyz)
    o = pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in quat)
    msg.t_match_query.covariance = [float(v) for v in edge.covariance.ravel()]
    msg.inliers, msg.matches = int(edge.inliers), int(edge.matches)
    msg.score, msg.rms = float(edge.score), float(edge.rms)
    return msg


def loop_closure_array(records: Sequence[LoopRecord], frame_id: str,
                       stamp_ns: int | None = None) -> LoopClosureArray:
    """A LoopClosureArray; header stamp = `stamp_ns`, else the latest query stamp (else 0)."""
    msg = interfaces().LoopClosureArray()
    if stamp_ns is None:
        stamp_ns = max((r.query_stamp_ns for r in records), default=0)
    msg.header.stamp = ns_to_time(stamp_ns)
    msg.header.frame_id = frame_id
    msg.loop_closures = [loop_closure_message(r, frame_id) for r in records]
    return msg


class LoopHistory:
    """The last `size` published loop closures (thread-safe: worker adds, services read)."""

    def __init__(self, size: int = HISTORY_SIZE) -> None:
        self._lock = threading.Lock()
        self._items: deque[LoopRecord] = deque(maxlen=size)

    def extend(self, records: Iterable[LoopRecord]) -> None:
        """Remember newly published records (the oldest fall out past `size`)."""
        with self._lock:
            self._items.extend(records)

    def clear(self) -> None:
        """Forget everything (the map was reset: its keyframe ids are gone)."""
        with self._lock:
            self._items.clear()

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

    def select(self, since: Time | None = None, keyframe_id: int = -1) -> list[LoopRecord]:
        """Records with query stamp >= `since` (a Time; None: all) that touch the keyframe."""
        since_ns = 0 if since is None else stamp_to_ns(since)
        with self._lock:
            items = list(self._items)
        return [r for r in items if r.query_stamp_ns >= since_ns
                and (keyframe_id < 0 or r.involves(keyframe_id))]
