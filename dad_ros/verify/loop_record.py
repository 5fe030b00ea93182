"""LoopRecord: a LoopEdge plus what the typed `dad_ros_interfaces/LoopClosure` adds to it.

`LoopEdge` carries float seconds (the map's unit, about 2.4e-7 s apart at today's epoch), so a
stamp read back from it cannot name a keyframe exactly. The typed message carries integer
nanoseconds, the robot and the map session of both ends; this record holds them next to the
edge. `from_message` reads rclpy and rosbags messages alike (same field names), so the
evaluation tools read typed topics from bags without ROS.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, TypedDict, cast

import numpy as np

from dad_ros.data.poses import PoseFields, Vector3Fields
from dad_ros.util.se3 import make_transform
from dad_ros.util.stamps import NS_PER_S, ns_to_sec, sec_to_ns, stamp_to_ns
from dad_ros.verify.edge import LoopEdge

if TYPE_CHECKING:
    from collections.abc import Sequence

    from typing_extensions import Unpack

    from dad_ros.util.stamps import StampLike


class RecordEnds(TypedDict, total=False):
    """The robot and session of each end, as `LoopRecord.from_edge` takes them."""

    query_robot: str
    match_robot: str
    query_session: int
    match_session: int


class _PoseWithCovariance(Protocol):
    @property
    def pose(self) -> PoseFields: ...
    @property
    def covariance(self) -> Sequence[float]: ...


class LoopClosureLike(Protocol):
    """The dad_ros_interfaces/LoopClosure fields read here (rclpy and rosbags messages)."""

    version: int
    query_id: int
    match_id: int
    inliers: int
    matches: int
    score: float
    rms: float
    query_robot: str
    match_robot: str
    query_session: int
    match_session: int

    @property
    def query_stamp(self) -> StampLike:
        """When the query keyframe was taken."""
        ...

    @property
    def match_stamp(self) -> StampLike:
        """When the matched map keyframe was taken."""
        ...

    @property
    def t_match_query(self) -> _PoseWithCovariance:
        """The query camera in the match camera's frame, with its covariance."""
        ...


#: The `version` this release writes into every LoopClosure (LoopClosure.VERSION).
LOOP_CLOSURE_VERSION = 1
#: Map attachment holding a keyframe's exact stamp (int64 ns, little endian), so a loop to a
#: keyframe of an earlier run still names its stamp exactly (the map's own stamp is seconds).
STAMP_ATTACHMENT = 'stamp_ns'
#: Message type names, as rosbags and `ros2 topic` spell them.
LOOP_CLOSURE_TYPE = 'dad_ros_interfaces/msg/LoopClosure'
LOOP_CLOSURE_ARRAY_TYPE = 'dad_ros_interfaces/msg/LoopClosureArray'


@dataclass(frozen=True)
class LoopRecord:
    """One typed loop closure: the edge, exact stamps (ns), robots and sessions of both ends."""

    edge: LoopEdge
    query_stamp_ns: int
    match_stamp_ns: int
    query_robot: str = ''
    match_robot: str = ''
    query_session: int = -1
    match_session: int = -1

    def __post_init__(self) -> None:
        for name in ('query_stamp_ns', 'match_stamp_ns'):
            value = getattr(self, name)
            if not 0 <= value < (2 ** 31) * NS_PER_S:
                raise ValueError(f'{name} must fit builtin_interfaces/Time, got {value}')

    @classmethod
    def from_edge(cls, edge: LoopEdge, query_stamp_ns: int | None = None,
                  match_stamp_ns: int | None = None, **ends: Unpack[RecordEnds]) -> LoopRecord:
        """Wrap an edge; stamps not given exactly are the edge's seconds rounded to the ns."""
        q = sec_to_ns(edge.query_stamp) if query_stamp_ns is None else int(query_stamp_ns)
        m = sec_to_ns(edge.match_stamp) if match_stamp_ns is None else int(match_stamp_ns)
        return cls(edge=edge, query_stamp_ns=q, match_stamp_ns=m, **ends)

    def involves(self, keyframe_id: int) -> bool:
        """True when `keyframe_id` is either end (the get_loop_closures filter)."""
        return keyframe_id in (self.edge.query_id, self.edge.match_id)


def encode_stamp(ns: int) -> bytes:
    """The STAMP_ATTACHMENT blob of a stamp in nanoseconds."""
    return int(ns).to_bytes(8, 'little', signed=True)


def decode_stamp(blob: bytes | None) -> int | None:
    """Inverse of `encode_stamp`; None for no (or a malformed) blob."""
    if blob is None or len(blob) != 8:
        return None
    return int.from_bytes(blob, 'little', signed=True)


def _vector(xyz: Vector3Fields) -> list[float]:
    return [float(xyz.x), float(xyz.y), float(xyz.z)]


def record_from_message(msg: LoopClosureLike) -> LoopRecord:
    """A LoopRecord from a LoopClosure message (rclpy or rosbags).

    Raises:
        ValueError: another layout version, or a transform / covariance a LoopEdge refuses.

    """
    version = int(msg.version)
    if version != LOOP_CLOSURE_VERSION:
        raise ValueError(f'LoopClosure version {version} is not {LOOP_CLOSURE_VERSION} '
                         '(written by another dad_ros release)')
    pose = msg.t_match_query.pose
    o = pose.orientation
    q_ns, m_ns = stamp_to_ns(msg.query_stamp), stamp_to_ns(msg.match_stamp)
    edge = LoopEdge(
        query_stamp=ns_to_sec(q_ns), match_stamp=ns_to_sec(m_ns), query_id=int(msg.query_id),
        match_id=int(msg.match_id),
        T_match_query=make_transform(_vector(pose.position),
                                     [float(o.x), float(o.y), float(o.z), float(o.w)]),
        covariance=np.asarray(msg.t_match_query.covariance, dtype=np.float64).reshape(6, 6),
        inliers=int(msg.inliers), matches=int(msg.matches), score=float(msg.score),
        rms=float(msg.rms))
    return LoopRecord(edge=edge, query_stamp_ns=q_ns, match_stamp_ns=m_ns,
                      query_robot=str(msg.query_robot), match_robot=str(msg.match_robot),
                      query_session=int(msg.query_session), match_session=int(msg.match_session))


def records_from_array(msg: object) -> list[LoopRecord]:
    """Every loop closure of a LoopClosureArray message (rclpy or rosbags).

    Any message class fits (a bag's are built from its own definitions at run time): the
    fields are read by name.

    Raises:
        ValueError: not a LoopClosureArray, or a loop closure `record_from_message` refuses.

    """
    items = getattr(msg, 'loop_closures', None)
    if items is None:
        raise ValueError(f'a {type(msg).__name__} message is not a LoopClosureArray '
                         '(no loop_closures field)')
    return [record_from_message(cast('LoopClosureLike', item)) for item in items]
