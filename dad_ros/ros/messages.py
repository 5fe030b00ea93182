"""Build the node's output messages from plain recognizer results (and stamps from headers).

Kept apart from the node so each layout (LIO-SAM's two doubles, the labelled candidate matrix,
the labelled loop-edge matrix and its PoseWithCovarianceStamped view, RViz markers,
diagnostics) is one small function with its own test.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import TYPE_CHECKING

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, Pose, PoseArray, PoseWithCovarianceStamped
from std_msgs.msg import ColorRGBA, Float64MultiArray, MultiArrayDimension
from visualization_msgs.msg import Marker, MarkerArray

from dad_ros.util.se3 import split_transform
from dad_ros.util.stamps import split_stamp
from dad_ros.verify.edge import EDGE_FIELDS, EDGE_LABEL, LoopEdge

if TYPE_CHECKING:
    from dad_ros.data.frame import Pose as FramePose
    from dad_ros.mapping.loop_closure import Candidate

#: Column order of `~/candidates` rows; the second layout dimension's label lists them.
CANDIDATE_FIELDS = ('query_stamp', 'match_stamp', 'score', 'query_id', 'match_id',
                    'match_session', 'rank')


def sec_to_stamp(seconds: float) -> Time:
    """Return a builtin_interfaces/Time for `seconds`, rounded to the nanosecond."""
    sec, nanosec = split_stamp(seconds)
    return Time(sec=sec, nanosec=nanosec)


def loop_closure_message(query_stamp: float, match_stamp: float) -> Float64MultiArray:
    """LIO-SAM's external loop input: exactly `[t_query, t_match]` in seconds, no layout."""
    return Float64MultiArray(data=[float(query_stamp), float(match_stamp)])


def candidates_message(candidates: Sequence[Candidate]) -> Float64MultiArray:
    """Pack candidates as an N x K row-major matrix with a labelled layout (CANDIDATE_FIELDS)."""
    k = len(CANDIDATE_FIELDS)
    msg = Float64MultiArray()
    msg.layout.data_offset = 0
    msg.layout.dim = [
        MultiArrayDimension(label='candidates', size=len(candidates), stride=len(candidates) * k),
        MultiArrayDimension(label=','.join(CANDIDATE_FIELDS), size=k, stride=k),
    ]
    msg.data = [float(getattr(c, name)) for c in candidates for name in CANDIDATE_FIELDS]
    return msg


def parse_candidates(msg: Float64MultiArray) -> list[dict[str, float]]:
    """Rows of a `~/candidates` message as dicts (for tools and tests that consume it)."""
    names = msg.layout.dim[1].label.split(',')
    k = msg.layout.dim[1].size
    data = list(msg.data)
    return [dict(zip(names, data[i:i + k], strict=True)) for i in range(0, len(data), k)]


def edges_message(edges: Sequence[LoopEdge]) -> Float64MultiArray:
    """Verified loops as an N x 51 row-major matrix of `LoopEdge.to_row` rows.

    Labelled like `~/candidates`: dim[0] label `EDGE_LABEL` (it doubles as the format version),
    size N; dim[1] label the comma-joined `EDGE_FIELDS`, size 51.
    """
    k = len(EDGE_FIELDS)
    msg = Float64MultiArray()
    msg.layout.data_offset = 0
    msg.layout.dim = [
        MultiArrayDimension(label=EDGE_LABEL, size=len(edges), stride=len(edges) * k),
        MultiArrayDimension(label=','.join(EDGE_FIELDS), size=k, stride=k),
    ]
    msg.data = [value for edge in edges for value in edge.to_row()]
    return msg


def parse_edges(msg: Float64MultiArray) -> list[LoopEdge]:
    """The edges of a `~/loop_closure_edges` message.

    Raises:
        ValueError: another layout (label, field names or sizes), e.g. a newer format.

    """
    dims = list(msg.layout.dim)
    if len(dims) != 2 or dims[0].label != EDGE_LABEL or dims[1].label != ','.join(EDGE_FIELDS):
        labels = [d.label for d in dims]
        raise ValueError(f'not a {EDGE_LABEL} message (layout labels {labels})')
    k, data = dims[1].size, list(msg.data)
    if k != len(EDGE_FIELDS) or len(data) != dims[0].size * k:
        raise ValueError(f'edge message of {len(data)} values does not hold {dims[0].size} '
                         f'rows of {len(EDGE_FIELDS)}')
    return [LoopEdge.from_row(data[i:i + k]) for i in range(0, len(data), k)]


def edge_pose_message(edge: LoopEdge, base_frame: str) -> PoseWithCovarianceStamped:
    """The convenience view of one edge: T_match_query with its covariance.

    The pose of the query's base in the base frame *as it was at the match keyframe*, so the
    header says exactly that: `frame_id` the base frame, `stamp` the match stamp (a TF lookup
    of base_frame at that time places it right while the odometry still holds that time). The
    query stamp is in `~/loop_closure_edges`, the contract for pose graphs. The covariance
    is the edge's, row-major over (x, y, z, rx, ry, rz): REP 103's
    order, perturbation on the right (in the query's base frame).
    """
    msg = PoseWithCovarianceStamped()
    msg.header.stamp = sec_to_stamp(edge.match_stamp)
    msg.header.frame_id = base_frame
    xyz, quat = split_transform(edge.T_match_query)
    pose = msg.pose.pose
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in xyz)
    pose.orientation.x, pose.orientation.y = float(quat[0]), float(quat[1])
    pose.orientation.z, pose.orientation.w = float(quat[2]), float(quat[3])
    msg.pose.covariance = [float(v) for v in edge.covariance.ravel()]
    return msg


def pose_message(pose: FramePose) -> Pose:
    """Convert a dad_ros Pose to geometry_msgs/Pose (position xyz, orientation xyzw)."""
    msg = Pose()
    x, y, z = (float(v) for v in pose.position)
    qx, qy, qz, qw = (float(v) for v in pose.orientation)
    msg.position.x, msg.position.y, msg.position.z = x, y, z
    msg.orientation.x, msg.orientation.y = qx, qy
    msg.orientation.z, msg.orientation.w = qz, qw
    return msg


def candidate_poses_message(stamp: float, frame_id: str, poses: Iterable[FramePose],
                            ) -> PoseArray:
    """Pack the stored poses of the matched keyframes, stamped with the query's stamp."""
    msg = PoseArray()
    msg.header.stamp = sec_to_stamp(stamp)
    msg.header.frame_id = frame_id
    msg.poses = [pose_message(p) for p in poses]
    return msg


def _point(position: Iterable[float]) -> Point:
    x, y, z = (float(v) for v in position)
    return Point(x=x, y=y, z=z)


def markers_message(stamp: float, frame_id: str, marker_id: int,
                    query_position: Iterable[float],
                    matches: Sequence[tuple[Iterable[float], float]]) -> MarkerArray:
    """RViz lines from the query's position to each match's, plus the best score as text.

    Args:
        stamp: query stamp (s).
        frame_id: frame of the positions.
        marker_id: unique per query so earlier loop edges stay visible.
        query_position: xyz of the query keyframe.
        matches: (xyz of the match, score) pairs, best first.

    """
    header_stamp = sec_to_stamp(stamp)
    lines = Marker()
    lines.header.stamp = header_stamp
    lines.header.frame_id = frame_id
    lines.ns = 'loop_closures'
    lines.id = marker_id
    lines.type = Marker.LINE_LIST
    lines.action = Marker.ADD
    lines.pose.orientation.w = 1.0
    lines.scale.x = 0.1
    lines.color = ColorRGBA(r=1.0, g=0.2, b=0.2, a=1.0)
    for position, score in matches:
        lines.points.extend([_point(query_position), _point(position)])
        shade = max(0.0, min(1.0, float(score)))
        colour = ColorRGBA(r=1.0, g=1.0 - shade, b=0.2, a=1.0)
        lines.colors.extend([colour, colour])
    text = Marker()
    text.header = lines.header
    text.ns = 'loop_closure_scores'
    text.id = marker_id
    text.type = Marker.TEXT_VIEW_FACING
    text.action = Marker.ADD
    text.pose.position = _point(query_position)
    text.pose.position.z += 1.0
    text.pose.orientation.w = 1.0
    text.scale.z = 0.5
    text.color = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
    text.text = f'{matches[0][1]:.2f}' if matches else ''
    return MarkerArray(markers=[lines, text])


def _format(value: object) -> str:
    if isinstance(value, float):
        return 'nan' if math.isnan(value) else f'{value:.4g}'
    return str(value)


def diagnostics_message(stamp: Time, name: str, level: int | bytes, message: str,
                        values: Mapping[str, object], hardware_id: str = '',
                        ) -> DiagnosticArray:
    """One DiagnosticStatus in a DiagnosticArray; `level` is DiagnosticStatus.OK/WARN/ERROR."""
    status = DiagnosticStatus()
    status.level = level if isinstance(level, bytes) else bytes([level])
    status.name = name
    status.message = message
    status.hardware_id = hardware_id
    status.values = [KeyValue(key=k, value=_format(v)) for k, v in values.items()]
    msg = DiagnosticArray()
    msg.header.stamp = stamp
    msg.status = [status]
    return msg
