#!/usr/bin/env python3
"""Verified loop closures end to end: replay a self-revisiting forest bag through vpr_node.

Issue 10's node targets, measured on what the node publishes: a synthetic traversal with
texture (`Forest(detail=1.0)`, 320x240, so SIFT has something to match) that drives its loop
and then revisits its start is written as a bag (RGB, depth, CameraInfo, /odom); `vpr_node`
(a subprocess, as in the field) replays it through `dad_ros play` while `candidate_log` records
`~/candidates`, `~/loop_closure` and `~/loop_closure_edges`; then `dad_ros posegraph` scores
the loops against the bag's ground truth (precision, recall, max recall at 100 % precision;
a verified edge is correct within 0.5 m and 5 deg) and optimises odometry with simulated drift
with GTSAM: odometry only, plus the node's verified edges, plus its unverified candidates.

The node runs once per `--consistency` value (temporal agreement off = 1, or N consecutive
keyframes), on the same bag, each with a fresh map. The descriptor is the bundled demo base
model's (a tiny SALAD stand-in, teacher descriptors, `verify: on`); retrieval is deliberately
loose (`--min-score -1`, `--top-k 10`): verification decides.

    .venv/bin/python scripts/loop_replay.py --out /tmp/replay [--consistency 1 2]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
BASE = ROOT / 'models' / 'dad_ros_demo_salad.ckpt'


def write_bag(out: Path, args: argparse.Namespace) -> Path:
    """The traversal as a bag (reused when it exists with the same settings)."""
    from tqdm import tqdm

    from dad_ros.sim.forest import Forest, write_traversal
    from dad_ros.util import atomic_write

    bag = out / 'data' / 'bag'
    settings = {'seed': args.seed, 'frames': args.frames, 'path_length': args.path_length,
                'size': list(args.size), 'detail': args.detail, 'fps': 1.0, 'speed': 2.0}
    stamp = out / 'data' / 'settings.json'
    if bag.exists() and stamp.is_file() and json.loads(stamp.read_text()) == settings:
        return bag
    if bag.exists():
        import shutil

        shutil.rmtree(bag)
    bag.parent.mkdir(parents=True, exist_ok=True)
    forest = Forest(args.seed, path_length=args.path_length, detail=args.detail)
    write_traversal(forest, 0, bag, frames=args.frames, size=tuple(args.size), fps=1.0,
                    speed=2.0, progress=lambda it: tqdm(it, total=args.frames, desc='render',
                                                        unit='frame'))
    atomic_write(stamp, json.dumps(settings) + '\n')
    return bag


def node_params(args: argparse.Namespace, map_dir: Path, consistency: int) -> dict[str, Any]:
    """vpr_node parameters of one run (the rest keep their defaults)."""
    return {'base_checkpoint': str(args.base), 'dad_checkpoint': '', 'map_path': str(map_dir),
            'device': 'cpu', 'image_size': 126, 'num_threads': 1, 'verify': 'on',
            'precision': 'fp32',  # min_score is an fp32 similarity (the node's auto is bf16)
            'min_score': args.min_score, 'top_k': args.top_k,
            'exclude_recent_s': args.exclude_recent,
            'keyframe_min_interval_s': 0.0, 'buffer_size': 1000,
            'verify_consistency_frames': consistency, 'diagnostics_period_s': 1.0,
            **({} if args.min_inliers is None else {'verify_min_inliers': args.min_inliers})}


def run_node(bag: Path, run_dir: Path, args: argparse.Namespace, consistency: int,
             env: Mapping[str, str]) -> dict[str, Any]:
    """vpr_node + candidate_log + diagnostics listener, play the bag, SIGINT, collect."""
    import shutil

    from demo import stop_children, wait_for_line  # scripts/ is this script's sys.path[0]

    shutil.rmtree(run_dir, ignore_errors=True)
    run_dir.mkdir(parents=True)
    from dad_ros.params import params_yaml
    from dad_ros.util import atomic_write

    params = run_dir / 'params.yaml'
    atomic_write(params, params_yaml(node_params(args, run_dir / 'map', consistency)))
    children: list[tuple[str, subprocess.Popen, Any]] = []

    def spawn(name: str, argv: list[str]) -> subprocess.Popen:
        log = (run_dir / f'{name}.log').open('w')
        proc = subprocess.Popen(argv, env=dict(env), cwd=ROOT, stdout=log,
                                stderr=subprocess.STDOUT)
        children.append((name, proc, log))
        return proc

    t0 = time.monotonic()
    try:
        node = spawn('vpr_node', [sys.executable, '-m', 'dad_ros.ros.vpr_node', '--ros-args',
                                  '--params-file', str(params)])
        wait_for_line(node, run_dir / 'vpr_node.log', 'ready:', 120.0, 'loop_replay')
        spawn('candidate_log', [sys.executable, '-m', 'dad_ros.ros.candidate_log', '--out',
                                str(run_dir / 'log.jsonl')])
        spawn('diagnostics', [sys.executable, '-m', 'dad_ros.ros.diagnostics_log', '--out',
                              str(run_dir / 'diagnostics.json')])
        time.sleep(2.0)  # discovery of the listeners before the first candidate
        play = subprocess.run(
            [sys.executable, '-m', 'dad_ros', 'play', '--bag', str(bag), '--rate',
             str(args.rate), '--wait-subscribers', '20', '--delay', '1', '--no-progress'],
            env=dict(env), cwd=ROOT, capture_output=True, text=True, check=False)
        if play.returncode != 0:
            raise SystemExit(f'loop_replay: dad_ros play failed: {play.stderr.strip()}')
        _settle(run_dir / 'diagnostics.json', 600.0)
    finally:
        stop_children(children, 'loop_replay')
    diagnostics = json.loads((run_dir / 'diagnostics.json').read_text())['values']
    return {'wall_s': time.monotonic() - t0, 'diagnostics': diagnostics}


def _settle(diag: Path, timeout: float) -> None:
    """Wait until the node's worker is idle and its keyframe count stopped changing.

    Best-effort DDS may drop a few frames of a replay, so the count is not compared with the
    bag's frames.
    """
    deadline = time.monotonic() + timeout
    last, stable = None, 0
    while time.monotonic() < deadline:
        time.sleep(1.0)
        try:
            values = json.loads(diag.read_text())['values']
        except (OSError, ValueError, KeyError):
            continue
        now = (values.get('keyframes'), values.get('dropped_keyframes'))
        idle = str(values.get('worker_busy')).lower() in ('false', '0')
        stable = stable + 1 if now == last and idle else 0
        last = now
        if stable >= 3:
            return
    raise SystemExit(f'loop_replay: the node did not settle in {timeout:.0f} s; see {diag}')


def score(bag: Path, run_dir: Path, exclude_recent: float) -> dict[str, Any]:
    """`dad_ros posegraph` on what the node published (its map gives the graph nodes)."""
    from dad_ros.cli import main as cli

    out = run_dir / 'posegraph'
    log = run_dir / 'log.jsonl'
    code = cli(['posegraph', '--poses', str(bag), '--map', str(run_dir / 'map'),
                '--edges', str(log), '--candidates', str(log), '--exclude-recent',
                str(exclude_recent), '--out', str(out)])
    if code != 0:
        raise SystemExit(f'loop_replay: dad_ros posegraph failed ({code})')
    return json.loads((out / 'results.json').read_text())


def summary(runs: Mapping[int, Mapping[str, Any]]) -> str:
    """One Markdown table over the runs: loops by kind, ATE, verification latency."""
    lines = ['| temporal agreement | loops | published | correct | precision | recall '
             '(revisits) | max recall @100% P |', '|' + ' --- |' * 7]
    graph = ['| temporal agreement | run | ATE aligned (m) | ATE anchored (m) |',
             '|' + ' --- |' * 4]
    timing = ['| temporal agreement | keyframes | verified | held | rejected | verify ms '
              'p50 / p95 | features ms p50 / p95 | node ms/keyframe |', '|' + ' --- |' * 8]
    for n, run in runs.items():
        label = 'off' if n == 1 else f'{n} keyframes'
        for s in run['results']['loops']:
            lines.append(f'| {label} | {s["name"]}, {s["criterion"]} | {s["published"]} | '
                         f'{s["correct"]} | {_pct(s["precision"])} | {_pct(s["recall"])} '
                         f'({s["revisits_detected"]}/{s["revisits"]}) | '
                         f'{_pct(s["max_recall_at_100p"])} |')
        for g in run['results'].get('posegraph', {}).get('runs', []):
            graph.append(f'| {label} | {g["name"]} | {g["ate_aligned_rmse_m"]:.2f} | '
                         f'{g["ate_rmse_m"]:.2f} |')
        d = run['node']['diagnostics']
        timing.append(f'| {label} | {d["keyframes"]} | {d.get("verified_loops")} | '
                      f'{d.get("held_for_agreement")} | {d.get("rejected_candidates")} | '
                      f'{d.get("verify_ms_p50")} / {d.get("verify_ms_p95")} | '
                      f'{d.get("features_ms_p50")} / {d.get("features_ms_p95")} | '
                      f'{d.get("latency_ms")} |')
    return '\n'.join(['## Loop closures', '', *lines, '', '## Pose graph', '', *graph, '',
                      '## Node', '', *timing]) + '\n'


def _pct(value: float | None) -> str:
    return 'n/a' if value is None else f'{100 * value:.1f}%'


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    """The script's flags."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('--out', type=Path, default=None, help='output folder')
    parser.add_argument('--seed', type=int, default=2, help='forest seed')
    parser.add_argument('--frames', type=int, default=390, help='frames (1 Hz, 2 m apart)')
    parser.add_argument('--path-length', type=float, default=600.0, help='loop length (m)')
    parser.add_argument('--size', type=int, nargs=2, default=(320, 240), metavar=('W', 'H'))
    parser.add_argument('--detail', type=float, default=1.0, help='Forest texture detail')
    parser.add_argument('--base', type=Path, default=BASE, help='base SALAD checkpoint')
    parser.add_argument('--min-score', type=float, default=-1.0, help='node min_score')
    parser.add_argument('--top-k', type=int, default=10, help='node top_k')
    parser.add_argument('--exclude-recent', type=float, default=60.0,
                        help='node exclude_recent_s (and the revisit definition)')
    parser.add_argument('--consistency', type=int, nargs='+', default=[1, 2],
                        help='verify_consistency_frames of each run')
    parser.add_argument('--rate', type=float, default=2.0, help='playback rate')
    parser.add_argument('--min-inliers', type=int, default=None,
                        help='node verify_min_inliers (default: the node\'s, VerifyConfig\'s)')
    parser.add_argument('--domain-id', type=int, default=150 + os.getpid() % 50)
    args = parser.parse_args(argv)
    if args.out is None:
        parser.error('--out is required')
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Render (or reuse) the bag, run the node per consistency setting, score, summarise."""
    args = parse_args(argv)
    from demo import replay_env  # scripts/ is this script's first sys.path entry

    from dad_ros.util import atomic_write

    env = replay_env(dict(os.environ, ROS_DOMAIN_ID=str(args.domain_id), OMP_NUM_THREADS='1',
                          ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1'))
    env.pop('ROS_LOCALHOST_ONLY', None)
    out: Path = args.out
    bag = write_bag(out, args)
    runs: dict[int, dict[str, Any]] = {}
    for n in args.consistency:
        run_dir = out / f'consistency-{n}'
        print(f'== vpr_node, verify_consistency_frames {n}', flush=True)
        node = run_node(bag, run_dir, args, n, env)
        runs[n] = {'node': node, 'results': score(bag, run_dir, args.exclude_recent)}
    text = summary(runs)
    atomic_write(out / 'summary.md', text)
    atomic_write(out / 'summary.json', json.dumps(
        {str(n): {'node': r['node'], 'loops': r['results']['loops'],
                  'posegraph': r['results'].get('posegraph')} for n, r in runs.items()},
        indent=2, default=str) + '\n')
    print(text)
    print(f'wrote {out}/summary.md')
    return 0


if __name__ == '__main__':
    sys.exit(main())
