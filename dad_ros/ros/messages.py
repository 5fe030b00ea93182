"""Build the node's output messages from plain recognizer results (and stamps from headers).

Kept apart from the node so each layout (LIO-SAM's two doubles, the labelled candidate matrix,
RViz markers, diagnostics) is one small function with its own test.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, Pose, PoseArray
from std_msgs.msg import ColorRGBA, Float64MultiArray, MultiArrayDimension
from visualization_msgs.msg import Marker, MarkerArray

from dad_ros.util.stamps import split_stamp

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


def candidates_message(candidates: Sequence[Any]) -> Float64MultiArray:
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


def parse_candidates(msg: Any) -> list[dict[str, float]]:
    """Rows of a `~/candidates` message as dicts (for tools and tests that consume it)."""
    names = msg.layout.dim[1].label.split(',')
    k = msg.layout.dim[1].size
    data = list(msg.data)
    return [dict(zip(names, data[i:i + k], strict=True)) for i in range(0, len(data), k)]


def pose_message(pose: Any) -> Pose:
    """Convert a dad_ros Pose to geometry_msgs/Pose (position xyz, orientation xyzw)."""
    msg = Pose()
    x, y, z = (float(v) for v in pose.position)
    qx, qy, qz, qw = (float(v) for v in pose.orientation)
    msg.position.x, msg.position.y, msg.position.z = x, y, z
    msg.orientation.x, msg.orientation.y = qx, qy
    msg.orientation.z, msg.orientation.w = qz, qw
    return msg


def candidate_poses_message(stamp: float, frame_id: str, poses: Iterable[Any]) -> PoseArray:
    """Pack the stored poses of the matched keyframes, stamped with the query's stamp."""
    msg = PoseArray()
    msg.header.stamp = sec_to_stamp(stamp)
    msg.header.frame_id = frame_id
    msg.poses = [pose_message(p) for p in poses]
    return msg


def _point(position: Any) -> Point:
    x, y, z = (float(v) for v in position)
    return Point(x=x, y=y, z=z)


def markers_message(stamp: float, frame_id: str, marker_id: int, query_position: Any,
                    matches: Sequence[tuple[Any, float]]) -> MarkerArray:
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


def _format(value: Any) -> str:
    if isinstance(value, float):
        return 'nan' if math.isnan(value) else f'{value:.4g}'
    return str(value)


def diagnostics_message(stamp: Any, name: str, level: int | bytes, message: str,
                        values: Mapping[str, Any], hardware_id: str = '') -> DiagnosticArray:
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
