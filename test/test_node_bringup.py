"""First contact with a robot over real rclpy: a miswired node says so, namespaces work.

Silent inputs are named in a WARN and in /diagnostics; a publisher of the wrong type fires the
incompatible-type event; the shipped `/**` params file with relative topics serves two
namespaced nodes (robot1, robot2) that subscribe, publish and store under their own names.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import yaml
from node_support import (
    IMAGE_SIZE,
    Inbox,
    new_domain_id,
    rgbd_messages,
    spinning,
    tiny_checkpoints,
    wait_for,
)

pytestmark = pytest.mark.ros


@pytest.fixture(scope='module')
def checkpoints(tmp_path_factory):
    return tiny_checkpoints(tmp_path_factory.mktemp('ckpt'))


def _values(checkpoints, **extra) -> dict:
    base, dad = checkpoints
    values = dict(base_checkpoint=str(base), dad_checkpoint=str(dad), device='cpu',
                  image_size=IMAGE_SIZE, keyframe_min_interval_s=0.0, buffer_size=50,
                  verify='off', diagnostics_period_s=0.2, num_threads=1, silent_input_s=0.5)
    values.update(extra)
    return values


def _node(context, checkpoints, tmp_path: Path, **extra):
    from rclpy.parameter import Parameter

    from dad_ros.ros.vpr_node import VprNode

    values = _values(checkpoints, map_path=str(tmp_path / 'map'), **extra)
    return VprNode(context=context,
                   parameter_overrides=[Parameter(k, value=v) for k, v in values.items()])


def _status(inbox: Inbox):
    for msg in reversed(inbox['diagnostics']):
        for status in msg.status:
            if 'place recognition' in status.name:
                return status
    return None


def _context(args: list[str] | None = None, domain_id: int | None = None):
    import rclpy

    context = rclpy.Context()
    rclpy.init(args=args, context=context,
               domain_id=new_domain_id() if domain_id is None else domain_id)
    return context


def test_silent_inputs_warn_by_name_and_type_and_turn_diagnostics_warn(
        checkpoints, tmp_path, capfd) -> None:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from rclpy.node import Node

    inbox = Inbox()
    context = _context()
    try:
        node = _node(context, checkpoints, tmp_path)  # relative defaults, nobody publishes
        listener = Node('listener', context=context)
        listener.create_subscription(DiagnosticArray, '/diagnostics',
                                     inbox.callback('diagnostics'), 50)
        try:
            with spinning(context, node, listener):
                err = ''

                def warned() -> bool:
                    nonlocal err
                    err += capfd.readouterr().err
                    return 'no input on' in err

                assert wait_for(warned, 10.0), err
                line = next(x for x in err.splitlines() if 'no input on' in x)
                assert '/rgb/image (sensor_msgs/msg/Image)' in line
                assert '/depth/image (sensor_msgs/msg/Image)' in line
                assert '/odom (nav_msgs/msg/Odometry)' in line
                assert wait_for(lambda: (s := _status(inbox)) is not None
                                and s.level == DiagnosticStatus.WARN
                                and 'no input on' in s.message, 10.0)
                status = _status(inbox)
                values = {v.key: v.value for v in status.values}
                assert '/rgb/image' in status.message and '/rgb/image' in values['silent_inputs']
                time.sleep(1.2)  # throttled: about one warning per silent_input_s, not a flood
                err += capfd.readouterr().err
                assert 1 < err.count('no input on') <= 5, err
        finally:
            node.close()
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_a_publisher_of_the_wrong_type_is_named(
        checkpoints, tmp_path, capfd) -> None:
    """The incompatible-type event where the RMW fires it, else the graph, name the type.

    Fast DDS (Jazzy) never fires the event (checked: a subscriber with the callback and a
    publisher of another type in two processes), so the graph check is what runs here.
    """
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import CompressedImage

    context = _context()
    # another participant (Fast DDS refuses two types on one topic within one participant)
    other = _context(domain_id=context.get_domain_id())
    try:
        node = _node(context, checkpoints, tmp_path, odom_topic='')
        camera = Node('camera', context=other)
        # a compressed stream on the raw topic name: DDS never matches Image with it
        camera.create_publisher(CompressedImage, '/rgb/image', 10)
        try:
            with spinning(context, node), spinning(other, camera):
                err = ''

                def reported() -> bool:
                    nonlocal err
                    err += capfd.readouterr().err
                    return 'offers sensor_msgs/msg/CompressedImage' in err

                assert wait_for(reported, 15.0), err
                line = next(x for x in err.splitlines() if 'CompressedImage' in x)
                assert '/rgb/image' in line and 'subscribes sensor_msgs/msg/Image' in line
        finally:
            node.close()
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=other)
        rclpy.try_shutdown(context=context)


def test_compressed_transports_subscribe_the_image_transport_names(checkpoints,
                                                                  tmp_path) -> None:
    import rclpy

    context = _context()
    try:
        node = _node(context, checkpoints, tmp_path, rgb_transport='compressed',
                     depth_transport='compressedDepth', verify='on')
        try:
            assert node.input_types == {
                '/rgb/image/compressed': 'sensor_msgs/msg/CompressedImage',
                '/depth/image/compressedDepth': 'sensor_msgs/msg/CompressedImage',
                '/rgb/camera_info': 'sensor_msgs/msg/CameraInfo',  # beside the base topic
                '/odom': 'nav_msgs/msg/Odometry'}
        finally:
            node.close()
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)



def test_two_namespaced_nodes_from_one_params_file(checkpoints, tmp_path, monkeypatch) -> None:
    """robot1 and robot2 share one `/**` file: own topics, own outputs, own maps."""
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    from dad_ros.ros.vpr_node import VprNode

    monkeypatch.setenv('ROS_HOME', str(tmp_path / 'ros_home'))
    params = tmp_path / 'params.yaml'
    params.write_text(yaml.safe_dump({'/**': {'ros__parameters': _values(checkpoints)}}))
    context = _context(['--ros-args', '--params-file', str(params)])
    try:
        nodes = [VprNode(context=context, namespace=ns) for ns in ('robot1', 'robot2')]
        camera = Node('camera', context=context)
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        rgb_pub = camera.create_publisher(Image, '/robot1/rgb/image', qos)
        depth_pub = camera.create_publisher(Image, '/robot1/depth/image', qos)
        try:
            for node, ns in zip(nodes, ('robot1', 'robot2'), strict=True):
                assert node.config.map_dir == tmp_path / 'ros_home' / 'dad_ros' / ns / 'map'
                assert node.config.map_dir.is_dir()
                assert node.get_fully_qualified_name() == f'/{ns}/vpr_node'
                assert set(node.input_types) == {f'/{ns}/rgb/image', f'/{ns}/depth/image',
                                                 f'/{ns}/odom'}
            with spinning(context, camera, *nodes):
                for ns in ('robot1', 'robot2'):
                    assert wait_for(lambda ns=ns: camera.count_subscribers(
                        f'/{ns}/rgb/image') == 1 and camera.count_subscribers(
                        f'/{ns}/depth/image') == 1 and camera.count_subscribers(
                        f'/{ns}/odom') == 1, 10.0)
                    published = {name for name, _ in camera.get_publisher_names_and_types_by_node(
                        'vpr_node', f'/{ns}')}
                    assert {f'/{ns}/vpr_node/loop_closure', f'/{ns}/vpr_node/candidates',
                            f'/{ns}/vpr_node/candidate_poses'} <= published, published
                for stamp in (100, 101, 102):
                    rgb, depth = rgbd_messages(stamp, 'camera_color_optical_frame')
                    rgb_pub.publish(rgb)
                    depth_pub.publish(depth)
                    time.sleep(0.15)
                assert wait_for(lambda: nodes[0].stats.keyframes == 3, 30.0), \
                    nodes[0].stats.snapshot()
                assert nodes[1].stats.keyframes == 0  # robot2 heard nothing of robot1's camera
        finally:
            for node in nodes:
                node.close()
                node.destroy_node()
        from dad_ros.mapping import DescriptorMap

        with DescriptorMap.open_readonly(tmp_path / 'ros_home' / 'dad_ros' / 'robot1' / 'map') \
                as one, DescriptorMap.open_readonly(
                    tmp_path / 'ros_home' / 'dad_ros' / 'robot2' / 'map') as two:
            assert (len(one), len(two)) == (3, 0)
    finally:
        rclpy.try_shutdown(context=context)


def test_camera_to_base_is_taken_from_tf_at_the_first_image(checkpoints, tmp_path, capfd,
                                                            monkeypatch) -> None:
    """The node's wiring of dad_ros.ros.static_tf, with a fake tf2 buffer (no tf2_ros here)."""
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image
    from test_node_static_tf import MOUNT, FakeBuffer

    from dad_ros.ros import static_tf

    buffer = FakeBuffer({('base_link', 'camera_color_optical_frame'): MOUNT})
    monkeypatch.setattr(static_tf, 'make_buffer', lambda node: buffer)
    context = _context()
    try:
        node = _node(context, checkpoints, tmp_path, verify='on', odom_topic='')
        camera = Node('camera', context=context)
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        pubs = (camera.create_publisher(Image, '/rgb/image', qos),
                camera.create_publisher(Image, '/depth/image', qos))
        try:
            with spinning(context, node, camera):
                assert wait_for(lambda: all(p.get_subscription_count() for p in pubs), 10.0)
                for stamp in (100, 101):
                    msgs = rgbd_messages(stamp, 'camera_color_optical_frame')
                    for pub, msg in zip(pubs, msgs, strict=True):
                        pub.publish(msg)
                    time.sleep(0.15)
                assert wait_for(lambda: node.stats.keyframes >= 1, 30.0), \
                    node.stats.snapshot()
                assert node.config.camera_to_base == MOUNT
                assert buffer.asked == [('base_link', 'camera_color_optical_frame')]  # once
        finally:
            node.close()
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    err = capfd.readouterr().err
    assert 'camera_to_base from /tf (base_link <- camera_color_optical_frame)' in err
    assert 'looking it up from /tf_static at the first image' in err
