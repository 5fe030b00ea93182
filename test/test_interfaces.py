"""dad_ros_interfaces: built by make install, exact stamps through rclpy and through a bag.

These tests fail (never skip) when the package is missing: CI must notice a broken build.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest
from node_support import ros_context

from dad_ros.util.se3 import make_transform
from dad_ros.verify.edge import LoopEdge
from dad_ros.verify.loop_record import LOOP_CLOSURE_ARRAY_TYPE, LoopRecord

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / 'interfaces' / 'dad_ros_interfaces'
#: Two stamps 1 ns apart at today's epoch: equal as float seconds, different as Time.
Q_NS = 1_766_380_000_123_456_789
M_NS = 1_766_379_000_987_654_321


def _interfaces():
    try:
        import dad_ros_interfaces.msg
        import dad_ros_interfaces.srv
    except ImportError as err:  # fail, not skip: CI must see a missing build
        pytest.fail(f'dad_ros_interfaces is not importable ({err}): `make install` builds it')
    return dad_ros_interfaces


def _record(q_ns: int = Q_NS, m_ns: int = M_NS, query_id: int = 7) -> LoopRecord:
    rng = np.random.default_rng(query_id)
    a = rng.normal(size=(6, 6))
    cov = a @ a.T * 1e-3 + np.eye(6) * 1e-4
    t = make_transform([1.5, -0.25, 0.125], [0.0, 0.0, np.sin(0.2), np.cos(0.2)])
    edge = LoopEdge(query_stamp=q_ns / 1e9, match_stamp=m_ns / 1e9, query_id=query_id,
                    match_id=2, T_match_query=t, covariance=cov, inliers=41, matches=90,
                    score=0.83, rms=1.25)
    return LoopRecord.from_edge(edge, q_ns, m_ns, query_robot='husky', match_robot='husky',
                                query_session=3, match_session=1)


def _same(a: LoopRecord, b: LoopRecord) -> None:
    assert (a.query_stamp_ns, a.match_stamp_ns) == (b.query_stamp_ns, b.match_stamp_ns)
    assert (a.query_robot, a.match_robot, a.query_session, a.match_session) == \
        (b.query_robot, b.match_robot, b.query_session, b.match_session)
    ea, eb = a.edge, b.edge
    assert (ea.query_id, ea.match_id, ea.inliers, ea.matches) == \
        (eb.query_id, eb.match_id, eb.inliers, eb.matches)
    assert (ea.score, ea.rms) == (eb.score, eb.rms)
    np.testing.assert_allclose(ea.T_match_query, eb.T_match_query, atol=1e-12)
    np.testing.assert_array_equal(ea.covariance, eb.covariance)


def test_the_installed_package_is_built_from_these_definitions() -> None:
    pkg = _interfaces()
    assert pkg.msg.LoopClosure.VERSION == 1
    assert pkg.srv.SetMode.Request.LOCALISATION == 'localisation'
    assert pkg.srv.GetLoopClosures.Request().keyframe_id == -1
    share = Path(sys.prefix) / 'share' / 'dad_ros_interfaces'
    for path in sorted(SOURCE.glob('*/*.msg')) + sorted(SOURCE.glob('*/*.srv')):
        installed = share / path.parent.name / path.name
        assert installed.read_text() == path.read_text(), \
            f'{installed} is stale: run make install'


def test_a_record_round_trips_through_the_message_with_exact_stamps() -> None:
    _interfaces()
    from dad_ros.ros.loop_msgs import loop_closure_array, records_from_array

    record = _record(Q_NS, Q_NS + 1)
    assert record.edge.query_stamp == (Q_NS + 1) / 1e9  # a float cannot tell them apart
    msg = loop_closure_array([record], 'base_link')
    (item,) = msg.loop_closures
    assert (item.match_stamp.sec, item.match_stamp.nanosec) == (1_766_380_000, 123_456_790)
    assert item.header.frame_id == 'base_link' and item.version == 1
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_766_380_000, 123_456_789)
    (back,) = records_from_array(msg)
    _same(record, back)


def test_a_message_of_another_version_is_refused() -> None:
    _interfaces()
    from dad_ros.ros.loop_msgs import loop_closure_message, record_from_message

    msg = loop_closure_message(_record(), 'base_link')
    msg.version = 2
    with pytest.raises(ValueError, match='version 2'):
        record_from_message(msg)


def test_rclpy_publishes_and_receives_the_array_with_exact_stamps() -> None:
    pkg = _interfaces()
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from dad_ros.ros.loop_msgs import loop_closure_array, records_from_array

    records = [_record(Q_NS, M_NS, 7), _record(Q_NS + 1, M_NS - 1, 8)]
    got: list = []
    with ros_context() as context:
        node = Node('interfaces_test', context=context)
        node.create_subscription(pkg.msg.LoopClosureArray, 'loops', got.append, 10)
        pub = node.create_publisher(pkg.msg.LoopClosureArray, 'loops', 10)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)

        deadline = time.monotonic() + 20
        while not got and time.monotonic() < deadline:
            pub.publish(loop_closure_array(records, 'base_link'))
            executor.spin_once(timeout_sec=0.2)
        executor.shutdown()
        node.destroy_node()
    assert got, 'no LoopClosureArray came back within 20 s'
    back = records_from_array(got[0])
    assert len(back) == 2
    for a, b in zip(records, back, strict=True):
        _same(a, b)


def _write_bag(path: Path, messages: list, topic: str = '/vpr_node/loop_closures') -> Path:
    """Record rclpy-serialised messages (what `ros2 bag record` stores) with rosbags."""
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import Writer

    from dad_ros.eval.loops.loop_bag import loop_typestore

    store = loop_typestore()
    with Writer(path, version=9) as writer:
        conn = writer.add_connection(topic, LOOP_CLOSURE_ARRAY_TYPE, typestore=store)
        for i, msg in enumerate(messages):
            writer.write(conn, Q_NS + i, serialize_message(msg))
    return path


def test_a_bag_of_the_typed_topic_reads_back_exactly_without_ros(tmp_path) -> None:
    _interfaces()
    from dad_ros.eval.loops.loop_bag import read_loop_records
    from dad_ros.eval.loops.scoring import read_edges
    from dad_ros.ros.loop_msgs import loop_closure_array

    first, second = _record(Q_NS, M_NS, 7), _record(Q_NS + 1, M_NS + 1, 8)
    bag = _write_bag(tmp_path / 'bag', [loop_closure_array([first], 'base_link'),
                                        loop_closure_array([second], 'base_link')])
    back = read_loop_records(bag)
    assert len(back) == 2
    _same(first, back[0])
    _same(second, back[1])
    edges = read_edges(bag)  # what `dad_ros posegraph --edges BAG` reads
    assert [e.query_id for e in edges] == [7, 8]


def test_a_bag_without_the_typed_topic_is_refused_in_one_line(tmp_path) -> None:
    from rosbags.rosbag2 import Writer

    from dad_ros.errors import BagDataError
    from dad_ros.eval.loops.loop_bag import loop_typestore, read_loop_records

    with Writer(tmp_path / 'bag', version=9) as writer:
        writer.add_connection('/x', 'std_msgs/msg/String', typestore=loop_typestore())
    with pytest.raises(BagDataError, match='0 dad_ros_interfaces/msg/LoopClosureArray topics'):
        read_loop_records(tmp_path / 'bag')
