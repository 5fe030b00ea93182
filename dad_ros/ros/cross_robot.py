"""`~/cross_robot_loops`: loops whose match another robot mapped, naming both robots/sessions.

LIO-SAM's ``~/loop_closure`` (``[t_query, t_match]``) cannot say which robot a stamp belongs
to, so inter-robot loops go out here as `dad_ros_interfaces/LoopClosureArray`, one message
per keyframe that has some. Verified ones carry the relative pose; retrieval-only ones (from
the fleet sync's codes) have 0 inliers and covariance[0] = -1 (`dad_ros.pipeline.fleet`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from rclpy.node import Node
from rclpy.qos import QoSProfile

from dad_ros.errors import ConfigError
from dad_ros.pipeline.fleet import cross_robot_records
from dad_ros.ros import loop_msgs

if TYPE_CHECKING:
    from rclpy.publisher import Publisher

    from dad_ros.pipeline.recognizer import Query

__all__ = ['TOPIC', 'CrossRobotLoops']

TOPIC = '~/cross_robot_loops'


class CrossRobotLoops:
    """The publisher of inter-robot loops (off, with a warning, without the interfaces)."""

    def __init__(self, node: Node, qos: QoSProfile) -> None:
        self.published = 0
        self._pub: Publisher | None = None
        try:
            types = loop_msgs.interfaces()
        except ConfigError as err:
            node.get_logger().warning(f'{err}; {TOPIC} is off')
            return
        self._pub = node.create_publisher(types.LoopClosureArray, TOPIC, qos)

    def publish(self, query: Query, query_stamp_ns: int, frame_id: str) -> int:
        """Publish the query's cross-robot candidates (direct fleet map + synced codes)."""
        candidates = [c for c in query.candidates if c.cross_robot] + query.fleet_candidates
        if self._pub is None or not candidates:
            return 0
        records = cross_robot_records(candidates, query.edges, -1, query_stamp_ns)
        if not records:
            return 0
        self._pub.publish(loop_msgs.loop_closure_array(records, frame_id, query_stamp_ns))
        self.published += len(records)
        return len(records)
