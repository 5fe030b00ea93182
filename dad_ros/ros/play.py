"""Publish a bag's messages at their recorded timing, with /clock (`dad_ros play`).

`ros2 bag play` is not installable from PyPI; this covers what the node needs: every topic (or
a chosen few) at the recorded pace scaled by `rate`, an optional /clock carrying bag time so
nodes with `use_sim_time` follow it, and looping. Bags are read with rosbags and messages are
converted field by field to rclpy messages (`dad_ros.ros.convert`).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import rclpy
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from dad_ros.errors import BagDataError
from dad_ros.ros.convert import message_class, to_rclpy_as
from dad_ros.ros.messages import sec_to_stamp

if TYPE_CHECKING:
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import Connection


@dataclass
class PlayStats:
    """What one `play` call published."""

    messages: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    loops: int = 0
    skipped_topics: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    bag_s: float = 0.0


class BagPlayer:
    """Replays bags through publishers of one node.

    Args:
        node: the node that owns the publishers.
        bags: rosbag2 directories, .mcap or ROS 1 .bag files (merged by time).
        rate: playback speed factor (2.0 = twice as fast).
        clock: publish rosgraph_msgs/Clock on /clock with the bag time.
        clock_hz: /clock rate between messages.
        topics: only these topics (None: every topic).
        qos_depth: history depth of the (reliable) publishers.

    """

    def __init__(self, node: Node, bags: Sequence[str | Path], rate: float = 1.0,
                 clock: bool = False, clock_hz: float = 100.0,
                 topics: Sequence[str] | None = None, qos_depth: int = 100) -> None:
        from dad_ros.data.bag import bag_paths

        if not rate > 0:
            raise BagDataError(f'rate must be > 0, got {rate}')
        self.node = node
        self.paths = bag_paths([str(b) for b in bags])
        self.rate = float(rate)
        self.clock_period = 1.0 / clock_hz if clock and clock_hz > 0 else None
        self.topics = set(topics) if topics else None
        self.qos = QoSProfile(depth=qos_depth, reliability=ReliabilityPolicy.RELIABLE)
        self.clock_pub = node.create_publisher(Clock, '/clock', 10) if clock else None
        self._publishers: dict[str, tuple[Publisher, type[object]]] = {}
        self.stats = PlayStats()

    @contextlib.contextmanager
    def _open(self) -> Iterator[AnyReader]:
        from dad_ros.data.bag import open_reader

        reader = open_reader(self.paths)  # opened already: BagDataError names a bad bag
        try:
            yield reader
        finally:
            reader.close()

    def _prepare(self, reader: AnyReader) -> list[Connection]:
        """Make publishers for the selected connections; unknown types are skipped."""
        chosen = []
        present = {c.topic for c in reader.connections}
        if self.topics is not None:
            missing = sorted(self.topics - present)
            if missing:
                msg = (f'bag {", ".join(map(str, self.paths))} has no topic {", ".join(missing)} '
                       f'(topics: {", ".join(sorted(present))})')
                raise BagDataError(msg)
        for conn in reader.connections:
            if self.topics is not None and conn.topic not in self.topics:
                continue
            if conn.topic not in self._publishers:
                try:
                    cls = message_class(conn.msgtype)
                except BagDataError as err:
                    self.node.get_logger().warning(f'skipping {conn.topic}: {err}')
                    self.stats.skipped_topics.append(conn.topic)
                    continue
                pub = self.node.create_publisher(cls, conn.topic, self.qos)
                self._publishers[conn.topic] = (pub, cls)
            chosen.append(conn)
        if not chosen:
            raise BagDataError(f'nothing to play in {", ".join(map(str, self.paths))}')
        return chosen

    def wait_for_subscribers(self, timeout: float) -> bool:
        """Wait until every played topic has a subscriber (or `timeout` s); True if all do."""
        with self._open() as reader:
            self._prepare(reader)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and rclpy.ok(context=self.node.context):
            if all(pub.get_subscription_count() > 0 for pub, _ in self._publishers.values()):
                return True
            time.sleep(0.02)
        return False

    def _publish_clock(self, bag_time: float) -> None:
        if self.clock_pub is not None:
            self.clock_pub.publish(Clock(clock=sec_to_stamp(bag_time)))

    def _sleep_until(self, wall_target: float, bag_at: Callable[[float], float]) -> None:
        while True:
            now = time.monotonic()
            left = wall_target - now
            if left <= 0:
                return
            if self.clock_period is None:
                time.sleep(min(left, 0.05))
            else:
                time.sleep(min(left, self.clock_period))
                # Never run ahead of the message about to go out: /clock stays monotonic.
                self._publish_clock(bag_at(min(time.monotonic(), wall_target)))

    def play_once(self, progress: bool = False) -> int:
        """Play the bags one time through; returns the messages published."""
        from tqdm import tqdm

        published = 0
        with self._open() as reader:
            connections = self._prepare(reader)
            total = sum(c.msgcount for c in connections)
            start_ns = reader.start_time
            wall0 = time.monotonic()

            def bag_at(wall: float) -> float:
                return start_ns * 1e-9 + (wall - wall0) * self.rate

            bar = tqdm(total=total, unit='msg', desc='play', disable=not progress, leave=False)
            try:
                for conn, bag_ns, raw in reader.messages(connections=connections):
                    if not rclpy.ok(context=self.node.context):
                        break
                    offset = (bag_ns - start_ns) * 1e-9
                    self._sleep_until(wall0 + offset / self.rate, bag_at)
                    if not rclpy.ok(context=self.node.context):
                        break
                    pub, cls = self._publishers[conn.topic]
                    try:
                        msg = to_rclpy_as(reader.deserialize(raw, conn.msgtype), cls)
                    except Exception as err:  # noqa: BLE001 - one bad record must not stop play
                        self.node.get_logger().warning(
                            f'{conn.topic}: unreadable message at {bag_ns * 1e-9:.3f}: {err}')
                        continue
                    self._publish_clock(bag_ns * 1e-9)
                    pub.publish(msg)
                    published += 1
                    self.stats.per_topic[conn.topic] = self.stats.per_topic.get(conn.topic, 0) + 1
                    bar.update(1)
            finally:
                bar.close()
            self.stats.bag_s += (reader.end_time - start_ns) * 1e-9
        self.stats.messages += published
        return published

    def play(self, loop: bool = False, progress: bool = False) -> PlayStats:
        """Play once, or until shutdown with `loop`."""
        started = time.monotonic()
        try:
            while rclpy.ok(context=self.node.context):
                self.play_once(progress=progress)
                self.stats.loops += 1
                if not loop:
                    break
        finally:
            self.stats.wall_s = time.monotonic() - started
        return self.stats


def main(bags: Sequence[str], rate: float = 1.0, loop: bool = False, clock: bool = False,
         clock_hz: float = 100.0, topics: Sequence[str] | None = None,
         wait_subscribers_s: float = 0.0, delay_s: float = 0.0, progress: bool = True,
         ros_args: Sequence[str] | None = None) -> PlayStats:
    """Initialise rclpy, play, shut down; raises BagDataError for unusable bags."""
    rclpy.init(args=['dad_ros_play', *(ros_args or [])])
    node = Node('dad_ros_play')
    try:
        player = BagPlayer(node, bags, rate=rate, clock=clock, clock_hz=clock_hz,
                           topics=topics)
        if wait_subscribers_s > 0 and not player.wait_for_subscribers(wait_subscribers_s):
            node.get_logger().warning('not every topic has a subscriber yet; playing anyway')
        if delay_s > 0:
            time.sleep(delay_s)
        return player.play(loop=loop, progress=progress)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
