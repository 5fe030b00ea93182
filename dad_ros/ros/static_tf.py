"""camera_to_base from /tf_static where tf2_ros imports; the parameter stays the override.

A hand-copied offset is off by |(R - I) t| at a revisit (0.4 m at 90 degrees for a camera
0.3 m ahead of base_link), and verification cannot notice. On a ROS install the URDF's
robot_state_publisher already says where the camera is: look it up once, at the first image
(its header names the optical frame). pip-only installs have no tf2_ros: the parameter or
its default is used, and the log says which source won.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from geometry_msgs.msg import TransformStamped
    from rclpy.duration import Duration
    from rclpy.node import Node
    from rclpy.time import Time

#: How long the first lookup waits for /tf_static (s); it is latched, so it is there or not.
LOOKUP_TIMEOUT_S = 2.0


class TransformSource(Protocol):
    """The one call of a tf2_ros `Buffer` this module makes (tf2_ros ships no types)."""

    def lookup_transform(self, target_frame: str, source_frame: str, time: Time,
                         timeout: Duration) -> TransformStamped:
        """The transform taking `source_frame` coordinates into `target_frame`."""
        ...


def transform_tuple(tf: TransformStamped) -> tuple[float, ...]:
    """geometry_msgs/TransformStamped -> (x, y, z, qx, qy, qz, qw)."""
    t, r = tf.transform.translation, tf.transform.rotation
    return tuple(float(v) for v in (t.x, t.y, t.z, r.x, r.y, r.z, r.w))


def lookup(buffer: TransformSource | None, base_frame: str, camera_frame: str,
           timeout_s: float = LOOKUP_TIMEOUT_S) -> tuple[tuple[float, ...] | None, str]:
    """The pose of `camera_frame` in `base_frame` from a tf2 buffer, or None and why not."""
    if buffer is None:
        return None, 'tf2_ros is not installed (pip-only install)'
    if not camera_frame:
        return None, 'the RGB header has no frame_id'
    from rclpy.duration import Duration
    from rclpy.time import Time

    try:
        tf = buffer.lookup_transform(base_frame, camera_frame, Time(),
                                     timeout=Duration(seconds=timeout_s))
    except Exception as err:  # noqa: BLE001 - tf2's Lookup/Connectivity/Extrapolation errors
        return None, f'no transform {base_frame} <- {camera_frame} ({type(err).__name__}: {err})'
    return transform_tuple(tf), f'/tf ({base_frame} <- {camera_frame})'


def make_buffer(node: Node) -> TransformSource | None:
    """A tf2 buffer listening on `node`, or None without tf2_ros (pip installs)."""
    try:
        from tf2_ros import Buffer, TransformListener  # type: ignore[import-not-found]
    except ImportError:
        return None
    buffer = Buffer()
    buffer._dad_ros_listener = TransformListener(buffer, node)  # keep it alive with the buffer
    return buffer


def choose(parameter: Sequence[float], is_default: bool, looked_up: tuple[float, ...] | None,
           why: str) -> tuple[tuple[float, ...], str]:
    """The camera_to_base to use and a log line naming its source.

    A parameter the user set always wins; a default is replaced by the TF lookup if it worked.
    """
    value = tuple(float(v) for v in parameter)
    if not is_default:
        return value, 'camera_to_base from the parameter (it overrides TF)'
    if looked_up is not None:
        return looked_up, f'camera_to_base from {why}: {[round(v, 4) for v in looked_up]}'
    return value, f'camera_to_base is the default (no offset): {why}'
