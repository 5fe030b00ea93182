"""Poses from odometry-like messages, and their interpolation at image stamps.

Images and odometry are never stamped at the same instants, so a frame's pose is interpolated
between the two pose messages around it: position linearly, orientation by slerp. Frames outside
the covered time span (or inside a gap longer than `max_gap`) get no pose.
"""

from __future__ import annotations

import bisect
from typing import Protocol, cast

import numpy as np
import numpy.typing as npt

from dad_ros.data.frame import Pose
from dad_ros.util.stamps import header_stamp_ns

#: Message types a pose can be read from.
POSE_TYPES = (
    'nav_msgs/msg/Odometry',
    'geometry_msgs/msg/PoseStamped',
    'geometry_msgs/msg/PoseWithCovarianceStamped',
)


class Vector3Fields(Protocol):
    """x, y, z: geometry_msgs Point and Vector3 (and a quaternion's vector part) alike."""

    @property
    def x(self) -> float:
        """First component."""
        ...
    @property
    def y(self) -> float:
        """Second component."""
        ...
    @property
    def z(self) -> float:
        """Third component."""
        ...


class QuaternionFields(Vector3Fields, Protocol):
    """geometry_msgs/Quaternion."""

    @property
    def w(self) -> float:
        """Scalar part."""
        ...


class PoseFields(Protocol):
    """geometry_msgs/Pose: what every pose message holds in the end."""

    @property
    def position(self) -> Vector3Fields:
        """Metres."""
        ...
    @property
    def orientation(self) -> QuaternionFields:
        """Unit quaternion."""
        ...


class PoseMessage(Protocol):
    """Odometry, PoseStamped or PoseWithCovarianceStamped, read by field name.

    `pose` is a geometry_msgs/Pose, or a PoseWithCovariance whose own `pose` is one.
    """

    @property
    def pose(self) -> object:
        """A Pose (PoseStamped) or a PoseWithCovariance (the others)."""
        ...


def pose_from_msg(msg: PoseMessage) -> Pose:
    """Read the pose of an Odometry, PoseStamped or PoseWithCovarianceStamped (by fields)."""
    pose = msg.pose
    if hasattr(pose, 'pose'):  # Odometry / PoseWithCovarianceStamped wrap a PoseWithCovariance
        pose = pose.pose
    fields = cast(PoseFields, pose)  # the fields are read by name: any message class fits
    p, q = fields.position, fields.orientation
    return Pose(np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w]))


def slerp(q0: npt.ArrayLike, q1: npt.ArrayLike, t: float) -> npt.NDArray[np.float64]:
    """Spherical linear interpolation of unit quaternions (shortest arc), t in [0, 1]."""
    a = np.asarray(q0, dtype=np.float64)
    b = np.asarray(q1, dtype=np.float64)
    dot = float(np.dot(a, b))
    if dot < 0.0:
        b, dot = -b, -dot
    if dot > 0.9995:  # nearly parallel: lerp is exact enough and avoids dividing by ~0
        q = a + t * (b - a)
        return q / np.linalg.norm(q)
    theta = np.arccos(min(dot, 1.0))
    s = np.sin(theta)
    return (np.sin((1.0 - t) * theta) * a + np.sin(t * theta) * b) / s


def interpolate(stamp0: float, pose0: Pose, stamp1: float, pose1: Pose, stamp: float) -> Pose:
    """Interpolate the pose at `stamp` between two stamped poses (stamp0 <= stamp <= stamp1)."""
    if stamp1 <= stamp0:
        return pose0
    t = (stamp - stamp0) / (stamp1 - stamp0)
    position = pose0.position + t * (pose1.position - pose0.position)
    return Pose(position, slerp(pose0.orientation, pose1.orientation, t))


class PoseTrack:
    """A time-sorted, trimmable list of stamped poses that answers 'where was I at t?'.

    Args:
        max_gap: seconds; a frame between two poses farther apart than this gets no pose.

    """

    def __init__(self, max_gap: float = 1.0) -> None:
        self.max_gap = float(max_gap)
        self._stamps: list[float] = []
        self._poses: list[Pose] = []

    def __len__(self) -> int:
        return len(self._stamps)

    @property
    def start(self) -> float | None:
        """Earliest stamp held."""
        return self._stamps[0] if self._stamps else None

    @property
    def end(self) -> float | None:
        """Latest stamp held."""
        return self._stamps[-1] if self._stamps else None

    def add(self, stamp: float, pose: Pose) -> None:
        """Insert a pose (out-of-order stamps are placed; a repeated stamp replaces)."""
        if not pose.is_finite():
            return
        pos = bisect.bisect_left(self._stamps, stamp)
        if pos < len(self._stamps) and self._stamps[pos] == stamp:
            self._poses[pos] = pose
            return
        self._stamps.insert(pos, stamp)
        self._poses.insert(pos, pose)

    def add_msg(self, msg: PoseMessage) -> float | None:
        """Insert the pose of a message by its header stamp; returns that stamp (s)."""
        ns = header_stamp_ns(msg)
        if ns is None:
            return None
        stamp = ns / 1e9
        self.add(stamp, pose_from_msg(msg))
        return stamp

    def at(self, stamp: float) -> Pose | None:
        """Interpolate the pose at `stamp`; None outside coverage or inside a long gap."""
        stamps = self._stamps
        if not stamps or stamp < stamps[0] or stamp > stamps[-1]:
            return None
        pos = bisect.bisect_left(stamps, stamp)
        if stamps[pos] == stamp:
            return self._poses[pos]
        t0, t1 = stamps[pos - 1], stamps[pos]
        if t1 - t0 > self.max_gap:
            return None
        return interpolate(t0, self._poses[pos - 1], t1, self._poses[pos], stamp)

    def trim(self, before: float) -> None:
        """Forget poses no longer needed for stamps >= `before` (keeps one at or before it)."""
        pos = bisect.bisect_right(self._stamps, before) - 1
        if pos > 0:
            del self._stamps[:pos]
            del self._poses[:pos]
