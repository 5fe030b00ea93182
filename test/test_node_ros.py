"""vpr_node with the real rclpy: replay a revisiting bag, bad messages, services, parameters.

Each test runs on its own ROS domain over loopback. The node runs in-process (fast, and its
counters can be read); the crash and start-up tests in test_node_process.py run it as a child.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from node_support import (
    IMAGE_SIZE,
    Inbox,
    revisit_frames,
    ros_context,
    spinning,
    tiny_model,
    wait_for,
    wait_until_heard,
    write_bag,
)

from dad_ros.util.stamps import stamp_to_sec

pytestmark = pytest.mark.ros



@pytest.fixture(scope='module')
def checkpoints(tmp_path_factory):
    return tiny_model(tmp_path_factory.mktemp('ckpt'))


def _overrides(checkpoints, tmp_path, **extra):
    from rclpy.parameter import Parameter

    base, dad, min_score = checkpoints
    values = dict(rgb_topic='/camera/color/image_raw', depth_topic='/camera/depth/image_raw',
                  base_checkpoint=str(base), dad_checkpoint=str(dad),
                  map_path=str(tmp_path / 'map'), device='cpu', image_size=IMAGE_SIZE,
                  min_score=min_score, top_k=3, exclude_recent_s=2.5, duplicate_window_s=0.5,
                  keyframe_min_interval_s=0.0, buffer_size=50, odom_topic='/odom',
                  diagnostics_period_s=0.2, num_threads=1)
    values.update(extra)
    return [Parameter(k, value=v) for k, v in values.items()]


def _listen(context, inbox: Inbox):
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseArray
    from rclpy.node import Node
    from std_msgs.msg import Float64MultiArray
    from visualization_msgs.msg import MarkerArray

    node = Node('listener', context=context)
    for key, kind in (('loop_closure', Float64MultiArray), ('candidates', Float64MultiArray),
                      ('candidate_poses', PoseArray), ('markers', MarkerArray)):
        node.create_subscription(kind, f'/vpr_node/{key}', inbox.callback(key), 50)
    node.create_subscription(DiagnosticArray, '/diagnostics', inbox.callback('diagnostics'), 50)
    return node


def test_replayed_revisit_bag_gives_lio_sam_loop_closures(checkpoints, tmp_path) -> None:
    from dad_ros.ros.messages import parse_candidates
    from dad_ros.ros.play import BagPlayer
    from dad_ros.ros.vpr_node import VprNode

    # Unverified loops (verify: off), the behaviour before verification; the verified path
    # is test_node_verify.py's.
    frames = revisit_frames(n_new=6, n_revisit=3, period=1.0)
    bag = write_bag(tmp_path / 'bag', frames)
    inbox = Inbox()
    with ros_context() as context:
        node = VprNode(context=context,
                       parameter_overrides=_overrides(checkpoints, tmp_path, verify='off'))
        listener = _listen(context, inbox)
        from rclpy.node import Node

        player = BagPlayer(Node('player', context=context), [bag], rate=5.0)
        try:
            with spinning(context, node, listener):
                assert player.wait_for_subscribers(10.0)
                assert wait_until_heard(node, listener)
                time.sleep(0.5)  # let the node's subscriptions match the publishers
                player.play()
                assert wait_for(lambda: node.stats.keyframes == len(frames), 20.0), \
                    node.stats.snapshot()
                assert wait_for(lambda: len(inbox['loop_closure']) == 3, 5.0)
                # each topic is its own DDS stream: wait for every one, not just the first
                assert wait_for(lambda: len(inbox['candidates']) == 3
                                and len(inbox['candidate_poses']) == 3, 5.0), \
                    {key: len(inbox[key]) for key in ('loop_closure', 'candidates',
                                                      'candidate_poses')}
                assert wait_for(lambda: any(
                    kv.key == 'map_size' and kv.value == str(len(frames))
                    for d in inbox['diagnostics'] for kv in d.status[0].values), 5.0)
        finally:
            node.close()
            node.destroy_node()
    stats = node.stats.snapshot()
    assert stats['dropped'] == 0 and stats['bad'] == 0 and stats['map_size'] == 9
    # LIO-SAM layout: exactly [t_query, t_match], the two RGB header stamps, per revisit.
    pairs = [list(m.data) for m in inbox['loop_closure']]
    expected = [[frames[6 + i].stamp, frames[i].stamp] for i in range(3)]
    assert all(len(p) == 2 for p in pairs)
    np.testing.assert_allclose(pairs, expected, atol=1e-6)
    # Candidates only at the revisits, with the labelled layout.
    rows = [parse_candidates(m) for m in inbox['candidates']]
    assert [r[0]['query_stamp'] for r in rows] == pytest.approx([f.stamp for f in frames[6:]])
    assert all(r[0]['rank'] == 1 and r[0]['score'] >= checkpoints.min_score for r in rows)
    poses = inbox['candidate_poses']
    assert [p.poses[0].position.x for p in poses] == pytest.approx([0.0, 5.0, 10.0])
    # true headers: the odometry's frame, the query's stamp, on every pose and marker
    for msg, frame in zip(poses, frames[6:], strict=True):
        assert msg.header.frame_id == 'world'
        assert stamp_to_sec(msg.header.stamp) == pytest.approx(frame.stamp, abs=1e-6)
    markers = inbox['markers']
    assert len(markers) == 3 and len(markers[0].markers[0].points) >= 2
    for msg, frame in zip(markers, frames[6:], strict=True):
        for marker in msg.markers:
            assert marker.header.frame_id == 'world'
            assert stamp_to_sec(marker.header.stamp) == pytest.approx(frame.stamp, abs=1e-6)


def test_older_sessions_stay_out_of_poses_and_markers() -> None:
    """An older session's pose is in an odometry frame that restarted at zero."""
    from dad_ros.data.frame import Pose
    from dad_ros.mapping.loop_closure import Candidate
    from dad_ros.ros.vpr_node import same_session

    pose = Pose(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))
    old, new = (Candidate(1, 10.0, m, 1.0, s, 0.9, r) for m, s, r in ((5, 1, 1), (6, 2, 2)))
    assert same_session([(old, pose), (new, pose)], 2) == [(new, pose)]


def test_odometry_child_frame_other_than_base_frame_is_warned_once(checkpoints, tmp_path,
                                                                   capfd) -> None:
    from nav_msgs.msg import Odometry

    from dad_ros.ros.vpr_node import VprNode

    with ros_context() as context:
        node = VprNode(context=context, parameter_overrides=_overrides(checkpoints, tmp_path))
        try:
            msg = Odometry()
            msg.header.frame_id, msg.child_frame_id = 'odom', 'camera_link'
            msg.pose.pose.orientation.w = 1.0
            for sec in (1, 2):
                msg.header.stamp.sec = sec
                node._on_odometry(msg)
        finally:
            node.close()
            node.destroy_node()
    err = capfd.readouterr().err
    assert err.count("child_frame_id 'camera_link' is not base_frame 'base_link'") == 1, err


def _image(encoding='rgb8', width=128, height=96, data=None, stamp=(100, 0), frame='camera'):
    from sensor_msgs.msg import Image

    msg = Image()
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
    msg.header.frame_id = frame
    msg.height, msg.width, msg.encoding = height, width, encoding
    channels = {'rgb8': 3, '32FC1': 4, 'yuv422': 2}[encoding]
    msg.step = width * channels
    if data is None:
        data = np.random.default_rng(0).integers(0, 255, size=msg.step * height,
                                                 dtype=np.uint8).tobytes()
    msg.data = data
    return msg


def _depth(value=5.0, width=128, height=96, stamp=(100, 0)):
    depth = np.full((height, width), value, dtype=np.float32)
    return _image('32FC1', width, height, depth.tobytes(), stamp)


def test_bad_messages_are_skipped_with_a_warning_naming_the_topic(checkpoints, tmp_path,
                                                                  capfd) -> None:
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image

    from dad_ros.ros.vpr_node import VprNode

    with ros_context() as context:
        node = VprNode(context=context, parameter_overrides=_overrides(
            checkpoints, tmp_path, odom_topic='', sync_slop_s=0.01))
        from rclpy.node import Node

        pub_node = Node('camera', context=context)
        rgb_pub = pub_node.create_publisher(Image, '/camera/color/image_raw',
                                            qos_profile_sensor_data)
        depth_pub = pub_node.create_publisher(Image, '/camera/depth/image_raw',
                                              qos_profile_sensor_data)
        cases = [
            (_image('yuv422'), _depth()),                              # unknown encoding
            (_image(), _depth(width=64, height=48)),                   # sizes differ
            (_image(), _depth(float('nan'))),                          # all-invalid depth
            (_image(data=b'\x00' * 100), _depth()),                    # truncated data
            (_image(), _depth(0.0)),                                   # all zero = invalid
            (_image(), _depth()),                                      # a good one
        ]
        try:
            with spinning(context, node, pub_node):
                assert wait_for(lambda: rgb_pub.get_subscription_count() > 0
                                and depth_pub.get_subscription_count() > 0, 10.0)
                time.sleep(0.3)
                for i, (rgb, depth) in enumerate(cases):
                    stamp = (100 + i, 0)
                    rgb.header.stamp.sec, depth.header.stamp.sec = stamp[0], stamp[0]
                    rgb_pub.publish(rgb)
                    depth_pub.publish(depth)
                    time.sleep(0.15)
                assert wait_for(lambda: node.stats.keyframes == 1 and node.stats.bad == 5,
                                15.0), node.stats.snapshot()
        finally:
            node.close()
            node.destroy_node()
    assert node.stats.map_size == 1
    err = capfd.readouterr().err
    warnings = [line for line in err.splitlines() if 'bad message on' in line]
    # Throttled per topic: the first bad RGB and the first bad depth are reported.
    assert any('/camera/color/image_raw' in w and 'yuv422' in w for w in warnings), err
    assert any('/camera/depth/image_raw' in w and '64x48' in w for w in warnings), err
    assert len(warnings) == 2


def test_parameters_out_of_range_and_read_only_are_rejected(checkpoints, tmp_path) -> None:
    from rclpy.parameter import Parameter

    from dad_ros.errors import ConfigError
    from dad_ros.ros.vpr_node import VprNode

    with ros_context() as context:
        with pytest.raises(ConfigError, match='top_k'):
            VprNode(context=context,
                    parameter_overrides=_overrides(checkpoints, tmp_path, top_k=0))
        with pytest.raises(ConfigError, match='device .*not one of'):
            VprNode(context=context,
                    parameter_overrides=_overrides(checkpoints, tmp_path, device='tpu'))
        node = VprNode(context=context, parameter_overrides=_overrides(checkpoints, tmp_path))
        try:
            results = node.set_parameters([Parameter('min_score', value=1.5)])
            assert not results[0].successful
            results = node.set_parameters([Parameter('map_path', value=str(tmp_path / 'x'))])
            assert not results[0].successful and 'read-only' in results[0].reason
            results = node.set_parameters([Parameter('top_k', value=7),
                                           Parameter('keyframe_min_interval_s', value=2.0)])
            assert all(r.successful for r in results)
            assert node.config.top_k == 7 and node.gate.policy.min_interval_s == 2.0
            assert node.get_parameter('min_score').value == checkpoints.min_score
            described = node.describe_parameter('min_score')
            assert described.floating_point_range[0].to_value == 1.0
            # double-array parameters are set like any other; their length is checked
            results = node.set_parameters([Parameter('camera_intrinsics',
                                                     value=[300.0, 300.0, 63.5, 47.5])])
            assert results[0].successful
            assert node.config.camera_intrinsics == (300.0, 300.0, 63.5, 47.5)
            results = node.set_parameters([Parameter('camera_intrinsics', value=[1.0, 2.0])])
            assert not results[0].successful and 'needs 4 numbers' in results[0].reason
            assert list(node.get_parameter('camera_to_base').value) == [
                0.0, 0.0, 0.0, -0.5, 0.5, -0.5, 0.5]
        finally:
            node.close()
            node.destroy_node()


def test_deprecated_parameter_names_in_a_params_file_still_work(checkpoints, tmp_path) -> None:
    from dad_ros.ros.vpr_node import VprNode

    with ros_context() as context:
        with pytest.warns(FutureWarning) as caught:
            node = VprNode(context=context, parameter_overrides=_overrides(
                checkpoints, tmp_path, autostart=False, consistency_frames=3,
                max_depth_m=30.0, depth_clip_m=40.0))
        try:
            # the old name's value is the new parameter's, which wins when both are given
            assert (node.config.match_consistency_frames, node.config.depth_clip_m) == (3, 40.0)
            assert node.get_parameter('match_consistency_frames').value == 3
            assert node.get_parameter('depth_clip_m').value == 40.0
            assert not node.has_parameter('consistency_frames')
            assert sorted(str(w.message) for w in caught) == [
                'parameter consistency_frames is deprecated: use match_consistency_frames',
                'parameter max_depth_m is deprecated: use depth_clip_m']
        finally:
            node.close()
            node.destroy_node()


def test_save_and_reset_services(checkpoints, tmp_path) -> None:
    from rclpy.node import Node
    from std_srvs.srv import Trigger

    from dad_ros.pipeline.recognizer import PlaceRecognizer
    from dad_ros.ros.vpr_node import VprNode

    config_holder = {}

    def factory(config):
        config_holder['config'] = config
        rec = PlaceRecognizer.from_config(config)
        for frame in revisit_frames(n_new=2, n_revisit=0):
            rec.process(frame)
        return rec

    with ros_context() as context:
        node = VprNode(factory, context=context,
                       parameter_overrides=_overrides(checkpoints, tmp_path))
        client_node = Node('client', context=context)
        save = client_node.create_client(Trigger, '/vpr_node/save_map')
        reset = client_node.create_client(Trigger, '/vpr_node/reset_map')
        try:
            with spinning(context, node, client_node):
                assert save.wait_for_service(timeout_sec=10.0)
                response = save.call(Trigger.Request(), timeout_sec=10.0)
                assert response.success and response.message.startswith('2 keyframes')
                response = reset.call(Trigger.Request(), timeout_sec=10.0)
                assert response.success and response.message == 'removed 2 keyframes'
                assert node.stats.map_size == 0
        finally:
            node.close()
            node.destroy_node()
    assert config_holder['config'].top_k == 3


def test_compressed_rgb_and_compressed_depth_inputs(checkpoints, tmp_path) -> None:
    from rclpy.node import Node

    from dad_ros.ros.play import BagPlayer
    from dad_ros.ros.vpr_node import VprNode

    rgb_topic = '/camera/color/image_raw/compressed'
    depth_topic = '/camera/depth/image_raw/compressedDepth'
    frames = revisit_frames(n_new=3, n_revisit=0, period=0.5)
    bag = write_bag(tmp_path / 'bag', frames, rgb_topic=rgb_topic, depth_topic=depth_topic,
                    rgb_encoding='jpeg', depth_encoding='compressedDepth')
    with ros_context() as context:
        node = VprNode(context=context, parameter_overrides=_overrides(
            checkpoints, tmp_path, rgb_topic=rgb_topic, depth_topic=depth_topic))
        player = BagPlayer(Node('player', context=context), [bag], rate=5.0)
        try:
            with spinning(context, node):
                assert player.wait_for_subscribers(10.0)
                time.sleep(0.3)
                player.play()
                assert wait_for(lambda: node.stats.keyframes == 3, 15.0), node.stats.snapshot()
        finally:
            node.close()
            node.destroy_node()
    assert node.stats.bad == 0 and node.stats.map_size == 3


def test_compressed_inputs_reach_the_recognizer_decoded_to_the_recorded_images(
        checkpoints, tmp_path) -> None:
    """Not just a count: the frames the node hands on are the bag's pictures and depths."""
    from rclpy.node import Node

    from dad_ros.pipeline.recognizer import PlaceRecognizer
    from dad_ros.ros.play import BagPlayer
    from dad_ros.ros.vpr_node import VprNode

    rgb_topic = '/camera/color/image_raw/compressed'
    depth_topic = '/camera/depth/image_raw/compressedDepth'
    frames = revisit_frames(n_new=3, n_revisit=0, period=0.5)
    bag = write_bag(tmp_path / 'bag', frames, rgb_topic=rgb_topic, depth_topic=depth_topic,
                    rgb_encoding='jpeg', depth_encoding='compressedDepth')
    seen = []

    def factory(config):
        rec = PlaceRecognizer.from_config(config)
        query = rec.query

        def capture(frame):
            seen.append(frame)
            return query(frame)

        rec.query = capture
        return rec

    with ros_context() as context:
        node = VprNode(factory, context=context, parameter_overrides=_overrides(
            checkpoints, tmp_path, rgb_topic=rgb_topic, depth_topic=depth_topic))
        player = BagPlayer(Node('player', context=context), [bag], rate=5.0)
        try:
            with spinning(context, node):
                assert player.wait_for_subscribers(10.0)
                time.sleep(0.3)
                player.play()
                assert wait_for(lambda: len(seen) == 3, 15.0), node.stats.snapshot()
        finally:
            node.close()
            node.destroy_node()
    by_stamp = {round(f.stamp, 3): f for f in frames}
    for got in seen:
        want = by_stamp[round(got.stamp, 3)]
        assert got.rgb.shape == want.rgb.shape and got.rgb.dtype == np.uint8
        error = np.abs(got.rgb.astype(float) - want.rgb.astype(float)).mean()
        others = [np.abs(f.rgb.astype(float) - want.rgb.astype(float)).mean()
                  for f in frames if f is not want]
        # JPEG is lossy: a few grey levels off on average, far less than another place
        assert error < 6.0 and error < 0.25 * min(others), (error, others)
        # channel order kept: swapping red and blue would be much further off
        assert error < np.abs(got.rgb[..., ::-1].astype(float) - want.rgb).mean()
        valid = np.isfinite(got.depth)
        # compressedDepth drops depths beyond its 10 m default range, and only those
        assert valid.any() and (valid == (want.depth < 10.0)).mean() > 0.99
        np.testing.assert_allclose(got.depth[valid], want.depth[valid], atol=2e-3)
