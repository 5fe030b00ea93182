"""Keep vpr_node's latest /diagnostics status in a JSON file (demos, bag replays, field checks).

The node publishes its counters (frames, keyframes, drops, latency, verification) on
/diagnostics once per `diagnostics_period_s`; a script that replays a bag needs the last of
them, to know when the node has finished and to report what it did. This listener rewrites one
JSON file on every status of the node, atomically (a reader never sees half a file):

    {"name": "vpr_node: place recognition", "level": 0, "message": "running",
     "received": <unix time>, "messages": <statuses seen>, "values": {"keyframes": 357, ...}}

Values are parsed back into numbers and booleans where they are one (the node formats them as
text; 'nan' becomes null), anything else stays a string.

Run: `python -m dad_ros.ros.diagnostics_log --out FILE [--node vpr_node] [--duration S]`.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node

from dad_ros.ros import listener
from dad_ros.ros.listener import NodeOptions
from dad_ros.util import atomic_write
from dad_ros.util.jsontypes import JsonDict, JsonObject

if TYPE_CHECKING:
    from typing_extensions import Unpack

_BOOLEANS = {'true': True, 'false': False}


def parse_value(text: str) -> bool | int | float | str | None:
    """A diagnostics value as the number or boolean it spells; other text unchanged.

    `KeyValue.value` is a string; the node writes floats with `%.4g`, booleans as True/False
    and NaN as 'nan' (null here, since JSON has no NaN).
    """
    stripped = text.strip()
    if stripped.lower() in _BOOLEANS:
        return _BOOLEANS[stripped.lower()]
    try:
        return int(stripped)
    except ValueError:
        pass
    try:
        number = float(stripped)
    except ValueError:
        return text
    return None if math.isnan(number) else number


def status_record(status: DiagnosticStatus, messages: int) -> JsonObject:
    """The JSON record of one status (see the module docstring)."""
    level = status.level[0] if isinstance(status.level, bytes | bytearray) else int(status.level)
    return {'name': status.name, 'level': int(level), 'message': status.message,
            'received': time.time(), 'messages': messages,
            'values': {kv.key: parse_value(kv.value) for kv in status.values}}


class DiagnosticsLog(Node):
    """Subscribe to /diagnostics and keep the latest status of one node in a JSON file."""

    def __init__(self, node_name: str, out: Path, **node_kwargs: Unpack[NodeOptions]) -> None:
        super().__init__('diagnostics_log', **node_kwargs)
        # The node names its status '<node name>: place recognition' (no namespace).
        self._prefix = node_name.rstrip('/').rsplit('/', 1)[-1] + ':'
        self._out = out
        self.messages = 0
        self.create_subscription(DiagnosticArray, '/diagnostics', self._on_message, 10)

    def _on_message(self, msg: DiagnosticArray) -> None:
        for status in self._ours(msg.status):
            self.messages += 1
            atomic_write(self._out, json.dumps(status_record(status, self.messages)) + '\n')

    def _ours(self, statuses: Iterable[DiagnosticStatus]) -> list[DiagnosticStatus]:
        return [s for s in statuses if s.name.startswith(self._prefix)]


def read_status(path: str | Path) -> JsonDict | None:
    """The record a DiagnosticsLog wrote, or None while there is none (or it cannot be read)."""
    try:
        record = json.loads(Path(path).read_text(encoding='utf-8'))
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """Parse the listener's own flags (ROS arguments are stripped before)."""
    parser = argparse.ArgumentParser(
        prog='diagnostics_log', description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('--out', type=Path, required=True,
                        help='JSON file holding the latest status (rewritten atomically)')
    parser.add_argument('--node', default='vpr_node',
                        help="the node whose status is kept (its name, as in '/vpr_node')")
    parser.add_argument('--duration', type=float, default=0.0,
                        help='stop after this many seconds (0: until SIGINT/SIGTERM)')
    return parser.parse_args(argv)


def main(args: Sequence[str] | None = None) -> int:
    """Listen until interrupted or `--duration` passes; print how many statuses were kept."""
    options = parse_args(listener.init('diagnostics_log', args))
    options.out.parent.mkdir(parents=True, exist_ok=True)
    node = DiagnosticsLog(options.node, options.out)
    try:
        listener.spin_for(node, options.duration)
    finally:
        print(json.dumps({'statuses': node.messages}), flush=True)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
