"""The subscription side of the node: which incoming frames become keyframes, with which pose.

`KeyframeGate` combines the keyframe rule (`KeyframePolicy`: time and travelled distance), the
odometry lookup (`OdometryCache`) and the detection of a restarted input (a looped bag), so
the node's callbacks and the offline replay decide alike.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dad_ros.pipeline.node_config import NodeConfig

if TYPE_CHECKING:
    from numpy.typing import ArrayLike, NDArray

    from dad_ros.data.frame import Pose

#: A backwards stamp jump larger than this (s) means the input restarted (a looped bag).
TIME_JUMP_S = 1.0


class KeyframePolicy:
    """Keeps a frame when enough time passed *and* enough path was travelled since the last.

    Distance is the path length summed over every offered frame with a position, so turning
    on the spot or driving a circle counts what was driven, not the straight-line offset.
    Without positions only the time rule applies.
    """

    def __init__(self, min_interval_s: float = 0.0, min_distance_m: float = 0.0) -> None:
        self.min_interval_s = min_interval_s
        self.min_distance_m = min_distance_m
        self.reset()

    def reset(self) -> None:
        """Forget the last keyframe: the next frame is always kept."""
        self._last_stamp: float | None = None
        self._last_position: NDArray[np.float64] | None = None
        self._travelled = 0.0

    def accept(self, stamp: float, position: ArrayLike | None = None) -> bool:
        """Decide on one frame (in stamp order); returns True if it becomes a keyframe."""
        xyz = None if position is None else np.asarray(position, dtype=np.float64)
        if xyz is not None and not np.all(np.isfinite(xyz)):
            xyz = None
        if xyz is not None and self._last_position is not None:
            self._travelled += float(np.linalg.norm(xyz - self._last_position))
        if xyz is not None:
            self._last_position = xyz
        if self._last_stamp is not None:
            if stamp - self._last_stamp < self.min_interval_s:
                return False
            if (self.min_distance_m > 0 and xyz is not None
                    and self._travelled < self.min_distance_m):
                return False
        self._last_stamp = stamp
        self._travelled = 0.0
        return True


class OdometryCache:
    """Recent odometry poses, looked up by the stamp nearest a frame's stamp (thread-safe)."""

    def __init__(self, size: int = 512) -> None:
        self._items: deque[tuple[float, Pose, str]] = deque(maxlen=size)
        self._lock = threading.Lock()

    def add(self, stamp: float, pose: Pose, frame_id: str) -> None:
        """Store one pose (a dad_ros.data Pose) and the frame it is expressed in."""
        with self._lock:
            self._items.append((stamp, pose, frame_id))

    def nearest(self, stamp: float, max_age: float) -> tuple[Pose, str] | None:
        """Return the pose closest in time to `stamp` if within `max_age` seconds."""
        with self._lock:
            if not self._items:
                return None
            best = min(self._items, key=lambda item: abs(item[0] - stamp))
        if abs(best[0] - stamp) > max_age:
            return None
        return best[1], best[2]

    def clear(self) -> None:
        """Forget every pose (a bag loop restarted time)."""
        with self._lock:
            self._items.clear()


@dataclass(frozen=True)
class Offer:
    """A frame the gate kept: its odometry pose (and frame) if known, and its timeline."""

    located: tuple[Pose, str] | None
    epoch: int

    @property
    def pose(self) -> Pose | None:
        """The keyframe's pose, or None without odometry."""
        return None if self.located is None else self.located[0]


class KeyframeGate:
    """Which incoming frames become keyframes; the subscription side of the node.

    Frames are offered in arrival order with their header stamps. A stamp more than
    `TIME_JUMP_S` before the previous one means the input restarted (a looped bag): keyframing
    and the odometry cache start afresh and `epoch` increases, which tells the recognizer to
    restart its loop-closure timeline too. Callers serialise `offer` and `add_odometry` (the
    node runs them in one callback group); `reset` may come from another thread.
    """

    def __init__(self, config: NodeConfig) -> None:
        self.policy = KeyframePolicy(config.keyframe_min_interval_s,
                                     config.keyframe_min_distance_m)
        self.odometry = OdometryCache()
        self.config = config
        self.epoch = 0
        self._last_stamp: float | None = None

    def update(self, config: NodeConfig) -> None:
        """Take new settings (keyframe interval and distance, odometry age)."""
        self.config = config
        self.policy.min_interval_s = config.keyframe_min_interval_s
        self.policy.min_distance_m = config.keyframe_min_distance_m

    def add_odometry(self, stamp: float, pose: Pose, frame_id: str) -> None:
        """Record one odometry pose for the frames around `stamp`."""
        self.odometry.add(stamp, pose, frame_id)

    def offer(self, stamp: float) -> Offer | None:
        """Decide on one frame; returns its Offer when it becomes a keyframe, else None."""
        if self._last_stamp is not None and stamp < self._last_stamp - TIME_JUMP_S:
            self.policy.reset()
            self.odometry.clear()
            self.epoch += 1
        self._last_stamp = stamp
        located = (self.odometry.nearest(stamp, self.config.odom_max_age_s)
                   if self.config.odom_topic else None)
        pose = None if located is None else located[0]
        if not self.policy.accept(stamp, None if pose is None else pose.position):
            return None
        return Offer(located, self.epoch)

    def reset(self) -> None:
        """Forget the last keyframe (after a map reset): the next frame is kept."""
        self.policy.reset()
