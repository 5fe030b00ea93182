"""What the command-line listeners (candidate_log, diagnostics_log) share: start-up and spinning.

Both run until SIGINT, SIGTERM (scripts stop them that way) or `--duration` seconds, and print
their counts on the way out.
"""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Sequence
from typing import TypedDict

import rclpy
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter


class NodeOptions(TypedDict, total=False):
    """rclpy `Node`'s keyword options, which the package's nodes pass on (tests give a context)."""

    context: Context | None
    cli_args: list[str] | None
    namespace: str | None
    use_global_arguments: bool
    enable_rosout: bool
    start_parameter_services: bool
    parameter_overrides: list[Parameter] | None
    allow_undeclared_parameters: bool
    automatically_declare_parameters_from_overrides: bool
    enable_logger_service: bool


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
