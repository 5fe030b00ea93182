"""Output message layouts: LIO-SAM's pair, the labelled candidate matrix, poses, markers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from dad_ros.data import Pose

pytestmark = pytest.mark.ros


@dataclass
class Cand:
    query_stamp: float
    match_stamp: float
    score: float
    query_id: int
    match_id: int
    match_session: int
    rank: int


def test_loop_closure_is_exactly_two_seconds_values() -> None:
    from dad_ros.ros.messages import loop_closure_message

    msg = loop_closure_message(1_700_000_123.456789, 1_700_000_001.25)
    assert list(msg.data) == [1_700_000_123.456789, 1_700_000_001.25]
    assert len(msg.layout.dim) == 0  # LIO-SAM ignores the layout; keep it empty


def test_candidates_matrix_has_labelled_layout_and_round_trips() -> None:
    from dad_ros.ros.messages import CANDIDATE_FIELDS, candidates_message, parse_candidates

    cands = [Cand(10.5, 2.25, 0.91, 7, 3, 1, 1), Cand(10.5, 4.0, 0.85, 7, 5, 0, 2)]
    msg = candidates_message(cands)
    rows, cols = msg.layout.dim
    assert (rows.label, rows.size, rows.stride) == ('candidates', 2, 2 * len(CANDIDATE_FIELDS))
    assert cols.label.split(',') == list(CANDIDATE_FIELDS)
    assert (cols.size, cols.stride) == (len(CANDIDATE_FIELDS), len(CANDIDATE_FIELDS))
    assert msg.layout.data_offset == 0
    parsed = parse_candidates(msg)
    assert parsed[0] == {'query_stamp': 10.5, 'match_stamp': 2.25, 'score': 0.91,
                         'query_id': 7, 'match_id': 3, 'match_session': 1, 'rank': 1}
    assert parsed[1]['match_id'] == 5
    empty = candidates_message([])
    assert empty.layout.dim[0].size == 0 and len(empty.data) == 0


@given(st.floats(0, 4e9, allow_nan=False))
def test_stamp_round_trip_to_the_nanosecond(seconds) -> None:
    from dad_ros.ros.messages import sec_to_stamp
    from dad_ros.util.stamps import stamp_to_sec

    stamp = sec_to_stamp(seconds)
    assert 0 <= stamp.nanosec < 1_000_000_000
    assert abs(stamp_to_sec(stamp) - seconds) <= 1e-9 + abs(seconds) * 1e-15


def test_pose_array_and_markers() -> None:
    from visualization_msgs.msg import Marker

    from dad_ros.ros.messages import candidate_poses_message, markers_message

    poses = [Pose(np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 0.0, 1.0])),
             Pose(np.array([4.0, 5.0, 6.0]), np.array([0.0, 0.0, 1.0, 0.0]))]
    msg = candidate_poses_message(12.5, 'odom', poses)
    assert msg.header.frame_id == 'odom'
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (12, 500_000_000)
    assert [p.position.y for p in msg.poses] == [2.0, 5.0]
    assert msg.poses[1].orientation.z == 1.0
    markers = markers_message(12.5, 'odom', 4, np.array([0.0, 0.0, 0.0]),
                              [(poses[0].position, 0.9), (poses[1].position, 0.7)])
    lines, text = markers.markers
    assert lines.type == Marker.LINE_LIST and lines.id == 4 and len(lines.points) == 4
    assert (lines.points[1].x, lines.points[3].z) == (1.0, 6.0)
    assert len(lines.colors) == 4
    assert text.type == Marker.TEXT_VIEW_FACING and text.text == '0.90'


def test_diagnostics_message() -> None:
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticStatus

    from dad_ros.ros.messages import diagnostics_message

    msg = diagnostics_message(Time(sec=3), 'vpr_node: place recognition', DiagnosticStatus.WARN,
                              'drops', {'map_size': 12, 'latency_ms': 1.23456,
                                        'last_score': float('nan')})
    status = msg.status[0]
    assert status.level == DiagnosticStatus.WARN and status.message == 'drops'
    assert {kv.key: kv.value for kv in status.values} == {
        'map_size': '12', 'latency_ms': '1.235', 'last_score': 'nan'}


def _edge(query_stamp=1_700_000_123.5, match_stamp=1_700_000_001.25):
    from dad_ros.util.se3 import make_transform
    from dad_ros.verify import LoopEdge

    t = make_transform([1.0, -0.5, 0.1], [0.0, 0.0, np.sin(0.2), np.cos(0.2)])
    a = np.arange(36, dtype=float).reshape(6, 6) * 1e-4
    cov = a @ a.T + np.eye(6) * 1e-3
    return LoopEdge(query_stamp, match_stamp, 12, 3, t, cov, inliers=57, matches=120,
                    score=0.83, rms=0.04)


def test_edges_matrix_has_the_versioned_51_column_layout_and_round_trips() -> None:
    from dad_ros.ros.messages import edges_message, parse_edges
    from dad_ros.verify import EDGE_FIELDS, EDGE_LABEL

    edges = [_edge(), _edge(1_700_000_124.0, 1_700_000_002.0)]
    msg = edges_message(edges)
    rows, cols = msg.layout.dim
    assert (rows.label, rows.size, rows.stride) == (EDGE_LABEL, 2, 2 * 51)
    assert rows.label == 'edges:dad_ros.loop_edge/1'
    assert cols.label.split(',') == list(EDGE_FIELDS) and (cols.size, cols.stride) == (51, 51)
    assert cols.label.split(',')[:11] == ['query_stamp', 'match_stamp', 'query_id', 'match_id',
                                          'x', 'y', 'z', 'qx', 'qy', 'qz', 'qw']
    assert len(msg.data) == 102 and msg.layout.data_offset == 0
    assert list(msg.data[:51]) == edges[0].to_row()
    back = parse_edges(msg)
    np.testing.assert_allclose(back[1].T_match_query, edges[1].T_match_query, atol=1e-12)
    np.testing.assert_allclose(back[0].covariance, edges[0].covariance)
    assert back[0].inliers == 57 and back[0].query_id == 12
    msg.layout.dim[0].label = 'edges:dad_ros.loop_edge/2'
    with pytest.raises(ValueError, match='not a edges:dad_ros.loop_edge/1 message'):
        parse_edges(msg)


def test_edge_pose_view_carries_the_transform_and_covariance() -> None:
    from dad_ros.ros.messages import edge_pose_message
    from dad_ros.util.se3 import make_transform
    from dad_ros.util.stamps import stamp_to_sec

    edge = _edge()
    msg = edge_pose_message(edge, 'base_link')
    assert msg.header.frame_id == 'base_link'
    # true header: the pose is in base_link as it was at the match keyframe
    assert stamp_to_sec(msg.header.stamp) == pytest.approx(edge.match_stamp, abs=1e-6)
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    np.testing.assert_allclose(make_transform([p.x, p.y, p.z], [q.x, q.y, q.z, q.w]),
                               edge.T_match_query, atol=1e-12)
    np.testing.assert_allclose(np.array(msg.pose.covariance).reshape(6, 6), edge.covariance)


def test_a_bag_frame_and_the_node_see_the_same_stamp(tmp_path) -> None:
    """BagReader's frame stamp equals what vpr_node computes from the played rclpy message."""
    from rosbags.highlevel import AnyReader

    from dad_ros.data.bag import read_bag
    from dad_ros.data.bagwrite import BagWriter, typestore
    from dad_ros.data.frame import Frame
    from dad_ros.ros.convert import to_rclpy
    from dad_ros.util.stamps import stamp_to_sec

    stamps = [1_700_000_000.123456789, 1_700_000_000.2 + 37e-9, 1_700_000_001.999999999]
    with BagWriter(tmp_path / 'bag', depth_topic=None, pose_topic=None) as writer:
        for stamp in stamps:
            writer.write_frame(Frame(stamp=stamp, rgb=np.zeros((4, 4, 3), np.uint8)))
    from_bag = [frame.stamp for frame in read_bag(tmp_path / 'bag')]
    node_side = []
    with AnyReader([tmp_path / 'bag'], default_typestore=typestore()) as reader:
        rgb = [c for c in reader.connections if c.msgtype == 'sensor_msgs/msg/Image']
        for conn, _, raw in reader.messages(connections=rgb):
            played = to_rclpy(reader.deserialize(raw, conn.msgtype), conn.msgtype)  # `play`
            node_side.append(stamp_to_sec(played.header.stamp))  # vpr_node's conversion
    assert from_bag == node_side and len(node_side) == len(stamps)
    assert max(abs(a - b) for a, b in zip(from_bag, stamps, strict=True)) < 1e-6
