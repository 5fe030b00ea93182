"""What the command-line listeners (candidate_log, diagnostics_log) share: start-up and spinning.

Both run until SIGINT, SIGTERM (scripts stop them that way) or `--duration` seconds, and print
their counts on the way out.
"""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Sequence

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node


def init(program: str, args: Sequence[str] | None) -> list[str]:
    """Start rclpy (SIGTERM shuts it down cleanly) and return the arguments that are not ROS's."""
    argv = list(sys.argv) if args is None else [program, *args]
    rclpy.init(args=argv)
    signal.signal(signal.SIGTERM, lambda *_: rclpy.try_shutdown())
    return rclpy.utilities.remove_ros_args(argv)[1:]


def spin_for(node: Node, duration: float) -> None:
    """Spin `node` until shutdown, Ctrl-C or `duration` seconds (0: no limit)."""
    end = time.monotonic() + duration if duration > 0 else None
    try:
        while rclpy.ok() and (end is None or time.monotonic() < end):
            rclpy.spin_once(node, timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
