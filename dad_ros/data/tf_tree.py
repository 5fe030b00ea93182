"""Poses from /tf and /tf_static: compose PARENT <- ... <- CHILD and interpolate (ROS-free).

Many field bags carry odometry and ground truth as TF only. A TF tree gives every frame one
parent; the chain between two frames goes up from each to their common ancestor. Static edges
hold at every time, dynamic edges are interpolated (linear position, slerp rotation) between
their two samples around the asked time and never extrapolated.
"""

from __future__ import annotations

import bisect
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from dad_ros.data.frame import Pose
from dad_ros.data.poses import QuaternionFields, Vector3Fields, interpolate
from dad_ros.errors import BagDataError
from dad_ros.util.se3 import invert, make_transform, split_transform
from dad_ros.util.stamps import StampLike

#: The prefix that turns a pose topic into a TF chain: `tf:odom:base_link`.
TF_PREFIX = 'tf:'
TF_TOPIC = '/tf'
TF_STATIC_TOPIC = '/tf_static'


class _Transform(Protocol):
    @property
    def translation(self) -> Vector3Fields: ...
    @property
    def rotation(self) -> QuaternionFields: ...


class _Stamp(StampLike, Protocol):
    @property
    def nanosec(self) -> int: ...


class _Header(Protocol):
    @property
    def stamp(self) -> _Stamp: ...
    @property
    def frame_id(self) -> str: ...


class _TransformStamped(Protocol):
    @property
    def header(self) -> _Header: ...
    @property
    def child_frame_id(self) -> str: ...
    @property
    def transform(self) -> _Transform: ...


class TfMessage(Protocol):
    """The tf2_msgs/TFMessage fields read here (rosbags and rclpy messages both have them)."""

    @property
    def transforms(self) -> Sequence[_TransformStamped]:
        """One parent <- child transform each, stamped."""
        ...


class TfChainError(BagDataError):
    """The frames asked for are not connected in the TF data (or not at that time)."""


def parse_pose_tf(text: str) -> tuple[str, str]:
    """`PARENT:CHILD` (leading slashes dropped, as tf2 does) -> (parent, child)."""
    parent, sep, child = text.partition(':')
    parent, child = parent.strip().lstrip('/'), child.strip().lstrip('/')
    if not sep or not parent or not child or ':' in child:
        msg = f'--pose-tf {text!r}: give PARENT:CHILD, e.g. odom:base_link'
        raise ValueError(msg)
    if parent == child:
        msg = f'--pose-tf {text!r}: parent and child are the same frame'
        raise ValueError(msg)
    return parent, child


@dataclass
class _Edge:
    """parent <- child samples: static (one transform) or time-sorted dynamic ones."""

    static: Pose | None = None
    stamps: list[float] = field(default_factory=list)
    poses: list[Pose] = field(default_factory=list)

    def add(self, stamp: float, pose: Pose) -> None:
        pos = bisect.bisect_left(self.stamps, stamp)
        if pos < len(self.stamps) and self.stamps[pos] == stamp:
            self.poses[pos] = pose
            return
        self.stamps.insert(pos, stamp)
        self.poses.insert(pos, pose)

    def at(self, stamp: float, max_gap: float) -> Pose | None:
        if self.static is not None:
            return self.static
        s = self.stamps
        if not s or stamp < s[0] or stamp > s[-1]:
            return None
        pos = bisect.bisect_left(s, stamp)
        if s[pos] == stamp:
            return self.poses[pos]
        if s[pos] - s[pos - 1] > max_gap:
            return None
        return interpolate(s[pos - 1], self.poses[pos - 1], s[pos], self.poses[pos], stamp)


class TfTree:
    """Every transform read from /tf and /tf_static, keyed by child frame."""

    def __init__(self, max_gap: float = 1.0) -> None:
        self.max_gap = max_gap
        self._parent: dict[str, str] = {}
        self._edges: dict[str, _Edge] = {}

    def add(self, parent: str, child: str, stamp: float, pose: Pose, *, static: bool) -> None:
        """One transform parent <- child (the pose of child in parent)."""
        parent, child = parent.lstrip('/'), child.lstrip('/')
        if self._parent.get(child, parent) != parent:
            # tf2 keeps the newest parent; a reparented frame in a bag is a broken tree
            self._edges[child] = _Edge()
        self._parent[child] = parent
        edge = self._edges.setdefault(child, _Edge())
        if static:
            edge.static = pose
        else:
            edge.add(stamp, pose)

    def add_msg(self, msg: TfMessage, *, static: bool) -> None:
        """A tf2_msgs/TFMessage (from rosbags or rclpy)."""
        for tf in msg.transforms:
            t, r = tf.transform.translation, tf.transform.rotation
            stamp = tf.header.stamp.sec + tf.header.stamp.nanosec * 1e-9
            self.add(tf.header.frame_id, tf.child_frame_id, stamp,
                     Pose(np.array([t.x, t.y, t.z]), np.array([r.x, r.y, r.z, r.w])),
                     static=static)

    @property
    def frames(self) -> list[str]:
        """Every frame named, sorted."""
        return sorted(set(self._parent) | set(self._parent.values()))

    def _up(self, frame: str) -> list[str]:
        path = [frame]
        while path[-1] in self._parent and len(path) <= len(self._parent):
            path.append(self._parent[path[-1]])
        return path

    def chain(self, parent: str, child: str) -> tuple[list[str], list[str]]:
        """The frames from each end up to the common ancestor; a clear error when apart."""
        known = set(self.frames)
        for name in (parent, child):
            if name not in known:
                msg = (f'no TF frame {name!r} in /tf or /tf_static; frames: '
                       f'{", ".join(self.frames) or "none"}')
                raise TfChainError(msg)
        up_child, up_parent = self._up(child), self._up(parent)
        common = next((f for f in up_child if f in up_parent), None)
        if common is None:
            msg = (f'no TF chain {parent} <- {child}: {child} goes up to {up_child[-1]} '
                   f'({" <- ".join(reversed(up_child))}), {parent} to {up_parent[-1]}; a '
                   'transform between the two trees is missing')
            raise TfChainError(msg)
        return up_child[:up_child.index(common) + 1], up_parent[:up_parent.index(common) + 1]

    def lookup(self, parent: str, child: str, stamp: float) -> Pose | None:
        """The pose of `child` in `parent` at `stamp`; None where a dynamic edge has no data."""
        up_child, up_parent = self.chain(parent, child)
        return self._compose(up_child, up_parent, stamp)

    def _compose(self, up_child: list[str], up_parent: list[str], stamp: float) -> Pose | None:
        root_child = np.eye(4)  # common <- child
        for frame in up_child[:-1]:
            pose = self._edges[frame].at(stamp, self.max_gap)
            if pose is None:
                return None
            root_child = make_transform(pose.position, pose.orientation) @ root_child
        root_parent = np.eye(4)
        for frame in up_parent[:-1]:
            pose = self._edges[frame].at(stamp, self.max_gap)
            if pose is None:
                return None
            root_parent = make_transform(pose.position, pose.orientation) @ root_parent
        xyz, quat = split_transform(invert(root_parent) @ root_child)
        return Pose(xyz, quat)

    def samples(self, parent: str, child: str) -> Iterator[tuple[float, Pose]]:
        """The chain at every stamp of its dynamic edges (each edge interpolated there)."""
        up_child, up_parent = self.chain(parent, child)
        stamps: set[float] = set()
        for frame in [*up_child[:-1], *up_parent[:-1]]:
            stamps.update(self._edges[frame].stamps)
        if not stamps:  # all static: one pose for all time
            pose = self._compose(up_child, up_parent, 0.0)
            if pose is not None:
                yield float('-inf'), pose
            return
        for stamp in sorted(stamps):
            pose = self._compose(up_child, up_parent, stamp)
            if pose is not None:
                yield stamp, pose


def tree_from_messages(messages: Iterable[tuple[str, TfMessage]],
                       max_gap: float = 1.0) -> TfTree:
    """A TfTree from (topic, TFMessage) pairs of /tf and /tf_static."""
    tree = TfTree(max_gap)
    for topic, msg in messages:
        tree.add_msg(msg, static=topic == TF_STATIC_TOPIC)
    return tree
