"""Timestamp conversions: message stamps (sec, nanosec) <-> integer nanoseconds <-> seconds.

One home for every layer (bag readers, the synchroniser, the bag writer, the node), so a frame
read from a bag and the same message received live get bit-identical float stamps. Stamps are
duck-typed (`sec` plus `nanosec`, or ROS 1's `nsec`): rclpy and rosbags messages both work, and
only `dad_ros.ros.messages.sec_to_stamp`, which builds an rclpy `Time`, needs ROS.
"""

from __future__ import annotations

from typing import Protocol

NS_PER_S = 1_000_000_000


class StampLike(Protocol):
    """A builtin_interfaces/Time-like stamp: `sec` and `nanosec` (ROS 1: `nsec`).

    Only `sec` is declared: the nanoseconds field has two names, so it is looked up.
    """

    @property
    def sec(self) -> int:
        """Whole seconds."""
        ...


def stamp_to_ns(stamp: StampLike) -> int:
    """Integer nanoseconds of a builtin_interfaces/Time-like object (sec, nanosec fields)."""
    nanosec = getattr(stamp, 'nanosec', None)
    if nanosec is None:  # ROS 1 style field name
        nanosec = getattr(stamp, 'nsec', 0)
    return int(stamp.sec) * NS_PER_S + int(nanosec or 0)


def ns_to_sec(ns: int) -> float:
    """Float seconds from integer nanoseconds."""
    return ns / 1e9


def stamp_to_sec(stamp: StampLike) -> float:
    """Float seconds of a message stamp, the unit LIO-SAM and the map use."""
    return ns_to_sec(stamp_to_ns(stamp))


def sec_to_ns(seconds: float) -> int:
    """Integer nanoseconds from float seconds, rounded to the nearest nanosecond."""
    return int(round(seconds * 1e9))


def split_stamp(seconds: float) -> tuple[int, int]:
    """(sec, nanosec) fields of a time given in float seconds."""
    ns = sec_to_ns(seconds)
    return ns // NS_PER_S, ns % NS_PER_S


def header_stamp_ns(msg: object) -> int | None:
    """Header stamp of a message in nanoseconds, or None when it has no header."""
    header = getattr(msg, 'header', None)
    stamp = getattr(header, 'stamp', None)
    if stamp is None:
        return None
    return stamp_to_ns(stamp)
