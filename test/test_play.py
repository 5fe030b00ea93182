"""`dad_ros play` and the generic rosbags -> rclpy conversion, with the real rclpy."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from node_support import revisit_frames, ros_context, ros_env, spinning, wait_for, write_bag
from rosbags.typesys import Stores, get_typestore

from dad_ros.errors import BagDataError

pytestmark = pytest.mark.ros
STORE = get_typestore(Stores.ROS2_JAZZY)


def _header(sec: int = 12, nanosec: int = 345, frame_id: str = 'cam') -> object:
    t = STORE.types
    return t['std_msgs/msg/Header'](stamp=t['builtin_interfaces/msg/Time'](sec=sec,
                                                                          nanosec=nanosec),
                                    frame_id=frame_id)


def test_convert_image_keeps_every_field() -> None:
    from dad_ros.ros.convert import to_rclpy

    data = np.arange(2 * 3 * 3, dtype=np.uint8)
    src = STORE.types['sensor_msgs/msg/Image'](header=_header(), height=2, width=3,
                                               encoding='rgb8', is_bigendian=0, step=9,
                                               data=data)
    out = to_rclpy(src)
    assert type(out).__module__.startswith('sensor_msgs.msg')
    assert (out.header.stamp.sec, out.header.stamp.nanosec) == (12, 345)
    assert out.header.frame_id == 'cam'
    assert (out.height, out.width, out.encoding, out.step) == (2, 3, 'rgb8', 9)
    assert bytes(out.data) == data.tobytes()


def test_convert_nested_sequences_and_fixed_arrays() -> None:
    from dad_ros.ros.convert import to_rclpy

    t = STORE.types
    odom = t['nav_msgs/msg/Odometry'](
        header=_header(), child_frame_id='base',
        pose=t['geometry_msgs/msg/PoseWithCovariance'](
            pose=t['geometry_msgs/msg/Pose'](
                position=t['geometry_msgs/msg/Point'](x=1.0, y=2.0, z=3.0),
                orientation=t['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0)),
            covariance=np.arange(36, dtype=np.float64)),
        twist=t['geometry_msgs/msg/TwistWithCovariance'](
            twist=t['geometry_msgs/msg/Twist'](
                linear=t['geometry_msgs/msg/Vector3'](x=0.5, y=0.0, z=0.0),
                angular=t['geometry_msgs/msg/Vector3'](x=0.0, y=0.0, z=0.1)),
            covariance=np.zeros(36)))
    out = to_rclpy(odom)
    assert out.pose.pose.position.y == 2.0 and out.twist.twist.angular.z == 0.1
    np.testing.assert_array_equal(out.pose.covariance, np.arange(36))
    status = t['diagnostic_msgs/msg/DiagnosticStatus'](
        level=1, name='n', message='m', hardware_id='h',
        values=[t['diagnostic_msgs/msg/KeyValue'](key='a', value='1'),
                t['diagnostic_msgs/msg/KeyValue'](key='b', value='2')])
    array = t['diagnostic_msgs/msg/DiagnosticArray'](header=_header(), status=[status])
    out = to_rclpy(array)
    assert [kv.key for kv in out.status[0].values] == ['a', 'b']
    assert out.status[0].level == b'\x01'
    floats = t['std_msgs/msg/Float64MultiArray'](
        layout=t['std_msgs/msg/MultiArrayLayout'](dim=[], data_offset=0),
        data=np.array([1.5, -2.25]))
    assert list(to_rclpy(floats).data) == [1.5, -2.25]


def test_a_field_of_the_wrong_kind_is_a_one_line_error_naming_the_message() -> None:
    from dad_ros.ros.convert import to_rclpy

    t = STORE.types
    status = t['diagnostic_msgs/msg/DiagnosticStatus']
    not_a_list = status(level=1, name='n', message='m', hardware_id='h', values=5)
    wrong = 'DiagnosticStatus.*sequence field: expected a list or array, got int'
    with pytest.raises(BagDataError, match=wrong):
        to_rclpy(not_a_list)
    not_a_byte = status(level=None, name='n', message='m', hardware_id='h', values=[])
    with pytest.raises(BagDataError, match='byte field: expected an integer, got NoneType'):
        to_rclpy(not_a_byte)


def test_unknown_message_type_is_a_clear_error() -> None:
    from dad_ros.ros.convert import message_class

    with pytest.raises(BagDataError, match='rtabmap_msgs/msg/Link is not installed'):
        message_class('rtabmap_msgs/msg/Link')
    assert message_class('sensor_msgs/Image').__name__ == 'Image'


class _VirtualClock:
    """`time` for the player: its clock moves only by the sleeps the player asks for.

    Each sleep also really sleeps (so ROS delivers in between), but time spent publishing
    does not count, so the schedule is checked exactly, whatever the CPU's speed or load.
    """

    def __init__(self) -> None:
        self.now = 0.0

    def monotonic(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        time.sleep(seconds)
        self.now += seconds


def test_player_publishes_every_message_with_recorded_stamps_and_clock(tmp_path,
                                                                      monkeypatch) -> None:
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import Image

    from dad_ros.ros import play as play_module
    from dad_ros.ros.play import BagPlayer

    frames = revisit_frames(n_new=4, n_revisit=0, period=0.5)
    bag = write_bag(tmp_path / 'bag', frames)
    got: dict[str, list] = {'rgb': [], 'depth': [], 'odom': [], 'clock': []}
    with ros_context() as context:
        listener = Node('listener', context=context)
        lock = threading.Lock()

        def keep(key):
            def cb(msg):
                with lock:
                    got[key].append((time.monotonic(), msg))
            return cb

        listener.create_subscription(Image, '/camera/color/image_raw', keep('rgb'), 50)
        listener.create_subscription(Image, '/camera/depth/image_raw', keep('depth'), 50)
        listener.create_subscription(Odometry, '/odom', keep('odom'), 50)
        listener.create_subscription(Clock, '/clock', keep('clock'), 1000)
        player_node = Node('player', context=context)
        player = BagPlayer(player_node, [bag], rate=3.0, clock=True, clock_hz=50)
        with spinning(context, listener):
            assert player.wait_for_subscribers(10.0)
            time.sleep(0.3)
            clock = _VirtualClock()
            monkeypatch.setattr(play_module, 'time', clock)
            stats = player.play()
            monkeypatch.undo()
            assert wait_for(lambda: len(got['odom']) == 4, 5.0)
    assert stats.messages == 12 and stats.loops == 1
    assert stats.per_topic == {'/camera/color/image_raw': 4, '/camera/depth/image_raw': 4,
                               '/odom': 4}
    rgb_stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for _, m in got['rgb']]
    np.testing.assert_allclose(rgb_stamps, [f.stamp for f in frames], atol=1e-9)
    received = np.array(got['rgb'][0][1].data, dtype=np.uint8).reshape(frames[0].rgb.shape)
    np.testing.assert_array_equal(received, frames[0].rgb)
    # 1.5 s of recording at rate 3 is 0.5 s of the player's clock (ignoring the rate: 1.5 s,
    # applying it twice: 0.17 s). On the virtual clock publishing takes no time, so this is
    # exact on any CPU; a wall-clock bound would measure the machine's load instead.
    assert stats.bag_s == pytest.approx(frames[-1].stamp - frames[0].stamp, abs=0.01)
    assert stats.wall_s == pytest.approx(stats.bag_s / 3.0, abs=1e-9)
    assert clock.now == pytest.approx(stats.wall_s, abs=1e-9)
    stamps = [m.clock.sec + m.clock.nanosec * 1e-9 for _, m in got['clock']]
    # /clock at 50 Hz of the player's clock: 25 ticks in 0.5 s, plus one per message
    assert len(stamps) >= 25
    # the bag's last message is the depth image, written 2 ms after its RGB (write_bag)
    bag_end = frames[-1].stamp + 0.002
    assert min(stamps) >= frames[0].stamp - 1e-6 and max(stamps) <= bag_end + 1e-6
    assert all(b >= a - 1e-9 for a, b in zip(stamps, stamps[1:], strict=False))


def test_player_topic_selection_and_missing_topic(tmp_path) -> None:
    from rclpy.node import Node

    from dad_ros.ros.play import BagPlayer

    bag = write_bag(tmp_path / 'bag', revisit_frames(n_new=2, n_revisit=0, period=0.05))
    with ros_context() as context:
        node = Node('player', context=context)
        stats = BagPlayer(node, [bag], rate=10.0, topics=['/odom']).play()
        assert stats.per_topic == {'/odom': 2}
        with pytest.raises(BagDataError, match='no topic /nope'):
            BagPlayer(node, [bag], topics=['/nope']).play()


def test_play_cli_errors_are_one_line(tmp_path) -> None:
    result = subprocess.run([sys.executable, '-m', 'dad_ros', 'play', '--bag',
                             str(tmp_path / 'absent')], capture_output=True, text=True,
                            env=ros_env(150), timeout=60, check=False)
    assert result.returncode == 2
    assert result.stderr.strip().count('\n') == 0
    assert 'absent does not exist' in result.stderr


def test_play_cli_replays_a_bag(tmp_path) -> None:
    bag = write_bag(tmp_path / 'bag', revisit_frames(n_new=3, n_revisit=0, period=0.05))
    result = subprocess.run([sys.executable, '-m', 'dad_ros', 'play', '--bag', str(bag),
                             '--rate', '5', '--clock', '--no-progress'],
                            capture_output=True, text=True, env=ros_env(151), timeout=60,
                            check=False)
    assert result.returncode == 0, result.stderr
    assert 'played 9 messages' in result.stdout
    assert '/odom 3' in result.stdout
