"""Record what vpr_node publishes (`~/candidates`, `~/loop_closure`, `~/loop_closure_edges`).

A small listener for demos, bag replays and field debugging: it turns the node's output into a
JSON-lines file that `dad_ros posegraph` (`dad_ros.eval.loops.scoring`) scores against ground truth
later. One record per message:

- `{"topic": "candidates", "rows": [{query_stamp, match_stamp, score, ...}, ...]}`
- `{"topic": "loop_closure", "query_stamp": t, "match_stamp": t}`
- `{"topic": "loop_closure_edges", "rows": [LoopEdge.to_dict(), ...]}`

Run: `python -m dad_ros.ros.candidate_log --out LOG.jsonl [--node /vpr_node] [--duration S]`.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import IO, TYPE_CHECKING

import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray

from dad_ros.ros import listener
from dad_ros.ros.listener import NodeOptions
from dad_ros.ros.messages import parse_candidates, parse_edges
from dad_ros.util.jsontypes import JsonObject

if TYPE_CHECKING:
    from typing_extensions import Unpack


class CandidateLog(Node):
    """Subscribe to one vpr_node's outputs and append every message to a JSONL file."""

    def __init__(self, node_name: str, out: IO[str], **node_kwargs: Unpack[NodeOptions]) -> None:
        super().__init__('candidate_log', **node_kwargs)
        self._out = out
        self.counts = {'candidates': 0, 'loop_closure': 0, 'loop_closure_edges': 0}
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        base = node_name.rstrip('/')
        self.create_subscription(Float64MultiArray, f'{base}/candidates', self._on_candidates,
                                 qos)
        self.create_subscription(Float64MultiArray, f'{base}/loop_closure', self._on_loop, qos)
        self.create_subscription(Float64MultiArray, f'{base}/loop_closure_edges',
                                 self._on_edges, qos)

    def _write(self, record: JsonObject) -> None:
        self._out.write(json.dumps(record) + '\n')
        self._out.flush()

    def _on_candidates(self, msg: Float64MultiArray) -> None:
        self.counts['candidates'] += 1
        self._write({'topic': 'candidates', 'rows': parse_candidates(msg)})

    def _on_loop(self, msg: Float64MultiArray) -> None:
        self.counts['loop_closure'] += 1
        query, match = (float(v) for v in msg.data)
        self._write({'topic': 'loop_closure', 'query_stamp': query, 'match_stamp': match})

    def _on_edges(self, msg: Float64MultiArray) -> None:
        try:
            edges = parse_edges(msg)
        except ValueError as err:  # another format version: say so, keep listening
            self.get_logger().warning(f'loop_closure_edges message skipped: {err}')
            return
        self.counts['loop_closure_edges'] += 1
        self._write({'topic': 'loop_closure_edges', 'rows': [e.to_dict() for e in edges]})


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """Parse the listener's own flags (ROS arguments are stripped before)."""
    parser = argparse.ArgumentParser(
        prog='candidate_log', description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('--out', type=Path, required=True, help='JSONL file to write')
    parser.add_argument('--node', default='/vpr_node', help='fully qualified vpr_node name')
    parser.add_argument('--duration', type=float, default=0.0,
                        help='stop after this many seconds (0: until SIGINT/SIGTERM)')
    return parser.parse_args(argv)


def main(args: Sequence[str] | None = None) -> int:
    """Listen until interrupted or `--duration` passes; print the message counts."""
    options = parse_args(listener.init('candidate_log', args))
    options.out.parent.mkdir(parents=True, exist_ok=True)
    with options.out.open('w', encoding='utf-8') as out:
        node = CandidateLog(options.node, out)
        try:
            listener.spin_for(node, options.duration)
        finally:
            print(json.dumps(node.counts), flush=True)
            node.destroy_node()
            rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
