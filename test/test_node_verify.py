"""vpr_node over real rclpy with verification: edges, verified-only loop closures, diagnostics.

A bag of rendered forest frames with texture (three places tens of metres apart, then a revisit
of the first 0.6 m ahead and 0.2 m to the left) carries CameraInfo next to the RGB topic, as
synthetic bags and RGB-D drivers do. With `min_score: -1` every older keyframe is a candidate,
so the node also sees false candidates and must reject them.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from node_support import (
    IMAGE_SIZE,
    Inbox,
    relative_pose,
    ros_context,
    spinning,
    textured_frames,
    tiny_checkpoints,
    wait_for,
    wait_until_heard,
    write_bag,
)

from dad_ros.util.stamps import stamp_to_sec

pytestmark = pytest.mark.ros

PERIOD = 3.0  # s of bag time between frames; exclude_recent_s 2.5 leaves every older one


@pytest.fixture(scope='module')
def checkpoints(tmp_path_factory):
    return tiny_checkpoints(tmp_path_factory.mktemp('ckpt'))


@pytest.fixture(scope='module')
def frames():
    return textured_frames(period=PERIOD)


def _overrides(checkpoints, tmp_path, **extra):
    from rclpy.parameter import Parameter

    base, dad = checkpoints
    values = dict(rgb_topic='/camera/color/image_raw', depth_topic='/camera/depth/image_raw',
                  base_checkpoint=str(base), dad_checkpoint=str(dad),
                  map_path=str(tmp_path / 'map'), device='cpu', image_size=IMAGE_SIZE,
                  min_score=-1.0, top_k=5, exclude_recent_s=2.5, duplicate_window_s=0.0,
                  keyframe_min_interval_s=0.0, buffer_size=50, odom_topic='/odom',
                  diagnostics_period_s=0.2, num_threads=1, loop_closure_min_period_s=0.0)
    values.update(extra)
    return [Parameter(k, value=v) for k, v in values.items()]


def _listen(context, inbox: Inbox):
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.node import Node
    from std_msgs.msg import Float64MultiArray

    node = Node('listener', context=context)
    for key, kind in (('loop_closure', Float64MultiArray), ('candidates', Float64MultiArray),
                      ('loop_closure_edges', Float64MultiArray),
                      ('loop_closure_pose', PoseWithCovarianceStamped)):
        node.create_subscription(kind, f'/vpr_node/{key}', inbox.callback(key), 50)
    from dad_ros.ros.loop_msgs import interfaces

    node.create_subscription(interfaces().LoopClosureArray, '/vpr_node/loop_closures',
                             inbox.callback('loop_closures'), 50)
    node.create_subscription(DiagnosticArray, '/diagnostics', inbox.callback('diagnostics'), 50)
    return node


def _replay(checkpoints, tmp_path, bag, n_frames, inbox, log_path=None, after=None, **params):
    """Run the node over a bag (rate 3: one frame a second); returns the node's stats.

    `after(listener)`, when given, runs once the replay is done, with the node still up.
    """
    from rclpy.node import Node

    from dad_ros.ros.candidate_log import CandidateLog
    from dad_ros.ros.play import BagPlayer
    from dad_ros.ros.vpr_node import VprNode

    with ros_context() as context:
        node = VprNode(context=context,
                       parameter_overrides=_overrides(checkpoints, tmp_path, **params))
        listener = _listen(context, inbox)
        out = open(log_path, 'w', encoding='utf-8') if log_path else None  # noqa: SIM115
        nodes = [node, listener]
        if out is not None:
            nodes.append(CandidateLog('/vpr_node', out, context=context))
        player = BagPlayer(Node('player', context=context), [bag], rate=3.0)
        try:
            with spinning(context, *nodes):
                assert player.wait_for_subscribers(10.0)
                assert wait_until_heard(node, listener)
                time.sleep(0.5)  # let the node's subscriptions match the publishers
                player.play()
                assert wait_for(lambda: node.stats.keyframes == n_frames, 30.0), \
                    node.stats.snapshot()
                # one more diagnostics period after the last keyframe
                seen = len(inbox['diagnostics'])
                assert wait_for(lambda: len(inbox['diagnostics']) > seen + 1, 5.0)
                time.sleep(0.3)
                if after is not None:
                    after(listener)
        finally:
            node.close()
            node.destroy_node()
            if out is not None:
                out.close()
    return node.stats.snapshot()


def _diagnostics(inbox) -> tuple[dict[str, str], str, int]:
    status = inbox['diagnostics'][-1].status[0]
    return {kv.key: kv.value for kv in status.values}, status.message, status.level[0]


def test_the_node_publishes_edges_and_only_verified_loop_closures(checkpoints, tmp_path,
                                                                  frames) -> None:
    from dad_ros.eval.loops.scoring import parse_candidates, read_edges, read_jsonl
    from dad_ros.mapping import DescriptorMap
    from dad_ros.ros.messages import parse_candidates as candidate_rows
    from dad_ros.ros.messages import parse_edges
    from dad_ros.util.se3 import make_transform, transform_error
    from dad_ros.verify import EDGE_FIELDS, EDGE_LABEL, Features

    bag = write_bag(tmp_path / 'bag', frames)
    inbox = Inbox()
    log = tmp_path / 'log.jsonl'
    fetched = {}

    def fetch(listener) -> None:  # a late back end catching up through the service
        from dad_ros_interfaces.srv import GetLoopClosures

        client = listener.create_client(GetLoopClosures, '/vpr_node/get_loop_closures')
        assert client.wait_for_service(timeout_sec=10.0)
        fetched['all'] = client.call(GetLoopClosures.Request(), timeout_sec=10.0)
        later = GetLoopClosures.Request(keyframe_id=10_000)
        fetched['none'] = client.call(later, timeout_sec=10.0)

    stats = _replay(checkpoints, tmp_path, bag, len(frames), inbox, log, after=fetch)
    assert stats['bad'] == 0 and stats['dropped'] == 0 and stats['errors'] == 0
    # every keyframe went into the map with its features
    with DescriptorMap.open_readonly(tmp_path / 'map') as m:
        ids = m.ids()
        assert len(ids) == 4
        assert all(len(Features.from_bytes(m.attachment(i, 'features'))) > 300 for i in ids)
        # and its exact header stamp, so a loop to it from a later run names it exactly
        from dad_ros.util.stamps import sec_to_ns
        from dad_ros.verify.loop_record import STAMP_ATTACHMENT, decode_stamp

        assert [decode_stamp(m.attachment(i, STAMP_ATTACHMENT)) for i in ids] == \
            [sec_to_ns(f.stamp) for f in frames]
    # candidates for each frame with an older one, false ones included
    rows = [candidate_rows(msg) for msg in inbox['candidates']]
    assert [r[0]['query_stamp'] for r in rows] == pytest.approx([f.stamp for f in frames[1:]])
    # ~/loop_closure only for the verified revisit: LIO-SAM's [t_query, t_match]
    assert [list(m.data) for m in inbox['loop_closure']] == [[frames[3].stamp, frames[0].stamp]]
    (msg,) = inbox['loop_closure_edges']
    assert msg.layout.dim[0].label == EDGE_LABEL and msg.layout.dim[0].size == 1
    assert msg.layout.dim[1].label.split(',') == list(EDGE_FIELDS) and len(msg.data) == 51
    (edge,) = parse_edges(msg)
    assert (edge.query_stamp, edge.match_stamp) == (frames[3].stamp, frames[0].stamp)
    assert edge.query_id == ids[3] and edge.match_id == ids[0]
    truth = relative_pose(frames[0].pose, frames[3].pose)
    err_t, err_r = transform_error(edge.T_match_query, truth)
    assert err_t < 0.1 and err_r < 1.0, (err_t, err_r)
    assert np.linalg.eigvalsh(edge.covariance)[0] > 0
    # the same edge typed, with the header stamps of the bag's two RGB images
    from dad_ros.ros.loop_msgs import records_from_array
    from dad_ros.util.stamps import split_stamp

    (typed,) = inbox['loop_closures']
    (item,) = typed.loop_closures
    assert (item.query_stamp.sec, item.query_stamp.nanosec) == split_stamp(frames[3].stamp)
    assert (item.match_stamp.sec, item.match_stamp.nanosec) == split_stamp(frames[0].stamp)
    assert typed.header.frame_id == item.header.frame_id == 'base_link'
    (record,) = records_from_array(typed)
    assert record.edge.to_row() == pytest.approx(edge.to_row())
    assert (record.query_session, record.match_session) == (1, 1)
    assert fetched['all'].success and len(fetched['all'].loop_closures.loop_closures) == 1
    assert fetched['all'].loop_closures.loop_closures[0] == item
    assert fetched['none'].loop_closures.loop_closures == []
    (pose,) = inbox['loop_closure_pose']
    # true header: the query's pose in base_link as it was at the match keyframe
    assert pose.header.frame_id == 'base_link'
    assert stamp_to_sec(pose.header.stamp) == pytest.approx(edge.match_stamp, abs=1e-6)
    p, q = pose.pose.pose.position, pose.pose.pose.orientation
    np.testing.assert_allclose(make_transform([p.x, p.y, p.z], [q.x, q.y, q.z, q.w]),
                               edge.T_match_query, atol=1e-9)
    # diagnostics count what happened
    values, message, level = _diagnostics(inbox)
    assert values['verification'] == 'on' and message == 'running' and level == 0
    assert values['verified_loops'] == '1' and values['loop_edges_published'] == '1'
    rejected = int(values['rejected_candidates'])
    assert rejected >= 3  # the second and third places' candidates (1 + 2) are false
    assert sum(int(v) for k, v in values.items() if k.startswith('rejected: ')) == rejected
    assert float(values['verify_ms_p95']) >= float(values['verify_ms_p50']) > 0
    assert values['unverifiable_matches'] == '0'
    # candidate_log recorded the edges; the pose-graph scorer reads them back unchanged
    logged = read_edges(log)
    assert len(logged) == 1 and logged[0].to_row() == pytest.approx(edge.to_row())
    assert len(parse_candidates(read_jsonl(log))) == sum(len(r) for r in rows)


def test_an_old_map_passes_unverified_loops_when_asked(checkpoints, tmp_path, frames) -> None:
    from dad_ros.pipeline.node_config import NodeConfig
    from dad_ros.pipeline.recognizer import PlaceRecognizer

    # keyframes written without features (a map from before verification)
    base, dad = checkpoints
    old = PlaceRecognizer.from_config(NodeConfig(
        base_checkpoint=str(base), dad_checkpoint=str(dad), map_path=str(tmp_path / 'map'),
        device='cpu', image_size=IMAGE_SIZE, verify='off'))
    for frame in frames[:3]:
        old.process(frame)
    old.close()
    inbox = Inbox()
    bag = write_bag(tmp_path / 'bag', frames[3:])
    _replay(checkpoints, tmp_path, bag, 1, inbox, verify_unverifiable='pass')
    # the best candidate goes to ~/loop_closure unverified; no edge (there is no transform)
    best = [r for r in inbox['candidates']][0]
    assert [list(m.data) for m in inbox['loop_closure']] == [[best.data[0], best.data[1]]]
    assert inbox['loop_closure_edges'] == []
    values, _, _ = _diagnostics(inbox)
    assert values['unverifiable: map keyframe has no features'] == '1'
    assert values['passed_unverified'] == '1' and values['verified_loops'] == '0'


def test_without_intrinsics_nothing_is_verified_and_the_node_says_why(checkpoints, tmp_path,
                                                                      frames, capfd) -> None:
    import dataclasses

    blind = [dataclasses.replace(f, intrinsics=None) for f in frames]  # no CameraInfo in the bag
    inbox = Inbox()
    stats = _replay(checkpoints, tmp_path, write_bag(tmp_path / 'bag', blind), len(blind),
                    inbox)
    assert stats['keyframes'] == 4 and stats['bad'] == 0
    assert inbox['loop_closure'] == [] and inbox['loop_closure_edges'] == []
    assert len(inbox['candidates']) == 3
    values, message, level = _diagnostics(inbox)
    assert level == 1 and 'no intrinsics on /camera/color/camera_info' in message
    assert values['keyframes_without_features'] == '4'
    assert values['unverifiable: no intrinsics'] == values['unverifiable_matches'] != '0'
    err = capfd.readouterr().err
    assert 'verification is on but no intrinsics have arrived on /camera/color/camera_info' \
        in err
    assert 'camera_to_base is the default' in err
