"""The silent-input watchdog's logic, on a fake clock (ROS-free)."""

from __future__ import annotations

from dad_ros.ros.watchdog import InputWatchdog


class Clock:
    """A monotonic clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_names_each_silent_topic_and_its_type_every_period() -> None:
    clock = Clock()
    dog = InputWatchdog({'/rgb/image': 'sensor_msgs/msg/Image',
                         '/odom': 'nav_msgs/msg/Odometry'}, period=5.0, clock=clock)
    clock.now = 4.9
    assert dog.warning() is None and dog.silent() == []  # not yet silent
    clock.now = 5.0
    dog.seen('/odom')
    text = dog.warning()
    assert text is not None
    assert '/rgb/image (sensor_msgs/msg/Image): nothing in 5 s' in text
    assert '/odom' not in text
    clock.now = 7.0
    assert dog.warning() is None  # throttled: once per period
    clock.now = 10.0
    text = dog.warning()
    assert text is not None and '/rgb/image' in text and '/odom (nav_msgs/msg/Odometry)' in text
    assert 'nothing since 5 s' in text  # it delivered before, then stopped


def test_quiet_once_every_input_delivers() -> None:
    clock = Clock()
    dog = InputWatchdog({'/a': 'std_msgs/msg/String'}, period=1.0, clock=clock)
    clock.now = 2.0
    assert [s.topic for s in dog.silent()] == ['/a']
    dog.seen('/a')
    dog.seen('/not/watched')  # ignored, never listed
    assert dog.silent() == [] and dog.warning() is None
