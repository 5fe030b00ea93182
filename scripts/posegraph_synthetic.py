#!/usr/bin/env python3
"""End-to-end check of `dad_ros posegraph` on a synthetic traversal with simulated loops.

Lays out the demo's replayed traversal (forest seed 2, a 600 m loop driven for 778 m at 2 m/s,
one frame per second, so the last 178 m revisit the start) as a WildCross sequence folder with
its ground-truth poses (4x4-pixel images: only the poses matter here), simulates verified edges
(correct ones with noise, a few confident wrong ones) and unverified rank-1 candidates, writes
them as JSON lines and runs the real CLI on them. Nothing here renders the forest, so it takes
seconds.

    python scripts/posegraph_synthetic.py --out /tmp/pg [--wrong-edges 5] [-- EXTRA CLI FLAGS]
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np


def write_inputs(out: Path, wrong_edges: int, seed: int, frames: int = 390,
                 forest_seed: int = 2, path_length: float = 600.0,
                 exclude_recent_s: float = 60.0) -> dict[str, Path]:
    """Sequence folder, edges.jsonl and candidates.jsonl under `out`; returns their paths."""
    from dad_ros.data.frame import Frame
    from dad_ros.data.sequence import write_sequence
    from dad_ros.eval.loops.simulate import LoopSimulation, simulate_candidates, simulate_edges
    from dad_ros.eval.loops.trajectory import Trajectory
    from dad_ros.sim.forest import Forest, plan_traversal, pose_at
    from dad_ros.util import atomic_write

    fps, speed = 1.0, 2.0
    forest = Forest(seed=forest_seed, path_length=path_length)
    trav = plan_traversal(forest, 0, (frames - 1) * speed / fps, speed)
    pixels = np.zeros((4, 4, 3), dtype=np.uint8)
    stream = [Frame(stamp=trav.t0 + k / fps, rgb=pixels, pose=pose_at(forest, trav,
                                                                       trav.t0 + k / fps))
              for k in range(frames)]
    seq = out / 'sequence'
    write_sequence(stream, seq, overwrite=True)
    truth = Trajectory.from_frames(stream)
    sim = LoopSimulation(exclude_recent_s=exclude_recent_s, wrong_edges=wrong_edges)
    edges, _ = simulate_edges(truth, sim, seed=seed)
    candidates, _ = simulate_candidates(truth, sim, seed=seed + 1)
    atomic_write(out / 'edges.jsonl', ''.join(json.dumps(e.to_dict()) + '\n' for e in edges))
    rows = [{'query_stamp': c.query_stamp, 'match_stamp': c.match_stamp, 'score': c.score,
             'query_id': c.query_id, 'match_id': c.match_id, 'match_session': c.match_session,
             'rank': c.rank} for c in candidates]
    atomic_write(out / 'candidates.jsonl',
                 ''.join(json.dumps({'topic': 'candidates', 'rows': [r]}) + '\n' for r in rows))
    return {'sequence': seq, 'edges': out / 'edges.jsonl',
            'candidates': out / 'candidates.jsonl'}


def main(argv: Sequence[str] | None = None) -> int:
    """Write the inputs, then run `dad_ros posegraph` on them; its exit code."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('--out', type=Path, required=True, help='output folder')
    parser.add_argument('--wrong-edges', type=int, default=5,
                        help='confident wrong edges mixed into the verified ones')
    parser.add_argument('--seed', type=int, default=1, help='loop simulation seed')
    parser.add_argument('extra', nargs='*', help='more `dad_ros posegraph` flags (after --)')
    args = parser.parse_args(argv)
    from dad_ros.cli import main as cli

    paths = write_inputs(args.out, args.wrong_edges, args.seed)
    return cli(['posegraph', '--poses', str(paths['sequence']), '--edges', str(paths['edges']),
                '--candidates', str(paths['candidates']), '--exclude-recent', '60',
                '--out', str(args.out / 'report'), *args.extra])


if __name__ == '__main__':
    sys.exit(main())
