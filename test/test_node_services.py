"""vpr_node's operator services over real rclpy: pause/resume, set_mode, new_session.

`~/get_loop_closures` and `~/loop_closures` are exercised with real verified edges in
test_node_verify.py; this file checks the services that change what the node does.
"""

from __future__ import annotations

import numpy as np
import pytest
from node_support import (
    feed_images,
    ros_context,
    spinning,
    tiny_checkpoints,
    tiny_node_overrides,
)

pytestmark = pytest.mark.ros


@pytest.fixture(scope='module')
def checkpoints(tmp_path_factory):
    return tiny_checkpoints(tmp_path_factory.mktemp('ckpt'), dad=False)





def test_pause_resume_set_mode_and_new_session(checkpoints, tmp_path) -> None:
    from dad_ros_interfaces.srv import NewSession, SetMode
    from rclpy.node import Node
    from sensor_msgs.msg import Image
    from std_srvs.srv import Trigger

    from dad_ros.ros.vpr_node import VprNode

    with ros_context() as context:
        overrides = tiny_node_overrides(checkpoints, tmp_path)
        node = VprNode(context=context, parameter_overrides=overrides)
        client = Node('client', context=context)
        pub = client.create_publisher(Image, node.config.rgb_topic, 10)

        def call(kind, name, request):
            cli = client.create_client(kind, f'/vpr_node/{name}')
            assert cli.wait_for_service(timeout_sec=10.0), name
            response = cli.call(request, timeout_sec=10.0)
            assert response is not None, f'{name} did not answer'
            return response

        try:
            with spinning(context, node, client):
                # pause: frames are dropped before the keyframe gate; resume lets them in
                reply = call(Trigger, 'pause', Trigger.Request())
                assert reply.success and reply.message.startswith('paused')
                assert call(Trigger, 'pause', Trigger.Request()).message == 'already paused'
                assert feed_images(pub, 100, lambda: node.stats.frames >= 3)
                assert node.stats.keyframes_offered == 0 and node.stats.keyframes == 0
                reply = call(Trigger, 'resume', Trigger.Request())
                assert reply.success and reply.message == 'resumed'
                assert feed_images(pub, 200, lambda: node.stats.keyframes >= 1)
                # set_mode: localisation switches insert_keyframes off, mapping back on
                localise = SetMode.Request(mode=SetMode.Request.LOCALISATION)
                reply = call(SetMode, 'set_mode', localise)
                assert reply.success and reply.mode == 'localisation'
                assert node.get_parameter('insert_keyframes').value is False
                assert node.config.insert_keyframes is False
                reply = call(SetMode, 'set_mode', SetMode.Request(mode='flying'))
                assert not reply.success and reply.mode == 'localisation'
                assert reply.message == "mode must be one of mapping, localisation, not 'flying'"
                reply = call(SetMode, 'set_mode', SetMode.Request(mode='mapping'))
                assert reply.success and node.get_parameter('insert_keyframes').value is True
                # new_session: the map and the candidate selector move to the next session
                first = node.recognizer.map.session
                reply = call(NewSession, 'new_session', NewSession.Request())
                assert reply.success and reply.session == first + 1
                assert node.recognizer.map.session == node.recognizer.selector.session == \
                    first + 1
        finally:
            node.close()
            node.destroy_node()
    from dad_ros.mapping import DescriptorMap

    with DescriptorMap.open_readonly(tmp_path / 'map') as m:
        assert m.sessions()[-2:] == [first, first + 1]


def test_without_the_interface_package_the_typed_parts_are_left_out(monkeypatch) -> None:
    from rclpy.node import Node

    from dad_ros.errors import ConfigError
    from dad_ros.ros import loop_msgs
    from dad_ros.ros.services import NodeServices

    def missing():
        raise ConfigError('dad_ros_interfaces is not importable (test): run `make install`')

    monkeypatch.setattr(loop_msgs, 'interfaces', missing)
    with ros_context() as context:
        node = Node('vpr_node', namespace='/husky2', context=context)
        services = NodeServices(node)
        names = {node.resolve_service_name(s.srv_name, only_expand=True)
                 for s in node.services}
        node.destroy_node()
    assert services.pub_typed is None and services.robot == 'husky2'
    assert '/husky2/vpr_node/pause' in names and '/husky2/vpr_node/resume' in names
    assert not any(n.endswith(('get_loop_closures', 'new_session', 'set_mode')) for n in names)
    services.publish([object()], 'base_link')  # no typed publisher: nothing to do, no error
    assert len(services.history) == 0


def test_the_history_filters_by_stamp_and_keyframe() -> None:
    from dad_ros.ros.loop_msgs import LoopHistory, ns_to_time
    from dad_ros.util.se3 import make_transform
    from dad_ros.verify.edge import LoopEdge
    from dad_ros.verify.loop_record import LoopRecord

    def record(q_ns: int, query_id: int, match_id: int) -> LoopRecord:
        edge = LoopEdge(query_stamp=q_ns / 1e9, match_stamp=1.0, query_id=query_id,
                        match_id=match_id, T_match_query=make_transform([0, 0, 0], [0, 0, 0, 1]),
                        covariance=np.eye(6), inliers=1, matches=1, score=1.0, rms=0.0)
        return LoopRecord.from_edge(edge, q_ns, 1_000_000_000)

    history = LoopHistory(size=3)
    base = 1_766_380_000_000_000_000
    history.extend([record(base + i, 10 + i, 2) for i in range(4)])  # the oldest falls out
    assert [r.edge.query_id for r in history.select()] == [11, 12, 13]
    assert [r.edge.query_id for r in history.select(ns_to_time(base + 2))] == [12, 13]
    assert [r.edge.query_id for r in history.select(keyframe_id=12)] == [12]
    assert len(history.select(keyframe_id=2)) == 3  # the match end counts too
    assert history.select(ns_to_time(base + 3), keyframe_id=12) == []


def test_a_loop_to_an_earlier_run_names_its_exact_stamp(tmp_path) -> None:
    """The map stores seconds; the stamp attachment keeps the nanoseconds across runs."""
    from types import SimpleNamespace

    from rclpy.node import Node

    from dad_ros.mapping import DescriptorMap
    from dad_ros.ros.services import NodeServices
    from dad_ros.util.se3 import make_transform
    from dad_ros.util.stamps import sec_to_ns
    from dad_ros.verify.edge import LoopEdge
    from dad_ros.verify.loop_record import STAMP_ATTACHMENT, encode_stamp

    exact = 1_766_380_000_123_456_789
    assert sec_to_ns(exact / 1e9) != exact  # what the map's seconds alone would give
    with DescriptorMap.open(tmp_path / 'map', dim=4) as dmap:
        kept = dmap.add(np.full(4, 0.5), exact / 1e9,
                        attachments={STAMP_ATTACHMENT: encode_stamp(exact)})
        old = dmap.add(np.full(4, 0.5), 1000.25)  # a keyframe of a map written before

        def edge(match_id: int, match_stamp: float) -> LoopEdge:
            return LoopEdge(query_stamp=2000.0, match_stamp=match_stamp, query_id=9,
                            match_id=match_id, covariance=np.eye(6), inliers=1, matches=1,
                            T_match_query=make_transform([0, 0, 0], [0, 0, 0, 1]), score=1.0,
                            rms=0.0)

        query = SimpleNamespace(edges=[edge(kept, exact / 1e9), edge(old, 1000.25)],
                                candidates=[SimpleNamespace(match_id=kept, match_session=4,
                                                            match_robot='robot_a')])
        with ros_context() as context:
            node = Node('vpr_node', context=context)
            records = NodeServices(node).records(SimpleNamespace(map=dmap), query,
                                                 2_000_000_000_007)
            node.destroy_node()
    assert [r.match_stamp_ns for r in records] == [exact, 1_000_250_000_000]
    assert [r.query_stamp_ns for r in records] == [2_000_000_000_007] * 2
    assert [r.match_session for r in records] == [4, -1]
    assert records[0].query_session == dmap.session
    # a fleet match names its robot; otherwise both ends are this node's (an embedded map)
    assert [r.match_robot for r in records] == ['robot_a', records[1].query_robot]
    assert records[0].query_robot == records[1].query_robot != 'robot_a'
