"""Durable adds/s from 2 fleet map writers with ~300 KB features: code and group commit.

The map is preloaded with bench/map.py's structured descriptors (one robot, the fleet graph
built), then bench/fleet.py's writers_bench runs round after round, every variant once per
round so the variants share the machine's load: each checkout given (``--baseline-tree``,
then this one) under each ``commit_delay`` (microseconds, with ``commit_siblings``; set with
ALTER SYSTEM and a reload between runs). Every add is its own durable commit throughout:
``commit_delay`` only makes a committing backend wait for others to join its WAL flush.

Usage: python bench/fleet_writers.py [--size 5000] [--dim 8448] [--adds 100] [--rounds 3]
       [--commit-delays 0,1000] [--commit-siblings 1] [--baseline-tree DIR]
"""

from __future__ import annotations

import argparse
import itertools
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fleet import cpu_name, writers_bench  # noqa: E402
from map import CHUNK, Generator  # noqa: E402

from dad_ros.mapping.postgres import PostgresMap  # noqa: E402
from dad_ros.mapping.server import PgServer  # noqa: E402


def preload(uri: str, gen: Generator, n: int) -> float:
    """n keyframes of robot a, unindexed, then the fleet graph built once; seconds."""
    t0 = time.perf_counter()
    with PostgresMap.open(uri, gen.dim, robot='a') as a:
        a._drop_code_indexes()
        for start in range(0, n, CHUNK):
            count = min(CHUNK, n - start)
            a.add_many(gen.chunk(start, count), np.arange(start, start + count, dtype=float))
        a._build_code_indexes()
    return time.perf_counter() - t0


def group_commit(uri: str, delay: int, siblings: int) -> None:
    """Set commit_delay and commit_siblings server-wide (ALTER SYSTEM, reload)."""
    with PostgresMap.open(uri, robot='a', session=False) as op:
        op._conn.execute(f'ALTER SYSTEM SET commit_delay = {int(delay)}')
        op._conn.execute(f'ALTER SYSTEM SET commit_siblings = {int(siblings)}')
        op._conn.execute('SELECT pg_reload_conf()')
    time.sleep(0.5)  # the backends pick the reload up


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('--size', type=int, default=5000, help='keyframes preloaded')
    parser.add_argument('--dim', type=int, default=8448, help='descriptor dimension')
    parser.add_argument('--adds', type=int, default=100, help='durable adds per writer and run')
    parser.add_argument('--rounds', type=int, default=3, help='runs of every variant')
    parser.add_argument('--commit-delays', default='0,1000', help='commit_delay values (us)')
    parser.add_argument('--commit-siblings', type=int, default=1,
                        help='commit_siblings while commit_delay > 0')
    parser.add_argument('--baseline-tree', default=None,
                        help="also time the writers with this checkout's dad_ros")
    args = parser.parse_args()
    print(f'CPU: {cpu_name()}; {args.size} keyframes x {args.dim}-d preloaded; '
          f'{os.getloadavg()[0]:.1f} load average')
    root = Path(tempfile.mkdtemp(prefix='dad_ros_fleet_writers_'))
    server = PgServer(root)
    server.init()
    try:
        uri = server.start()
        print(f'preload: {preload(uri, Generator(args.dim), args.size):.1f} s')
        trees = [*([args.baseline_tree] if args.baseline_tree else []), None]
        delays = [int(v) for v in args.commit_delays.split(',')]
        rates: dict[tuple[str | None, int], list[float]] = {}
        for round_ in range(args.rounds):
            for tree, delay in itertools.product(trees, delays):
                group_commit(uri, delay, args.commit_siblings if delay else 5)
                got = writers_bench(uri, args.dim, args.adds, tree=tree,
                                    tag=f'_{round_}_{delay}_{trees.index(tree)}')
                rates.setdefault((tree, delay), []).append(got['adds_per_s_total'])
                print(f'round {round_}, {tree or "this checkout"}, commit_delay {delay} us: '
                      f'{got["adds_per_s_total"]:.0f} durable adds/s in total, '
                      f'{os.getloadavg()[0]:.1f} load average', flush=True)
        for (tree, delay), got in rates.items():
            print(f'{tree or "this checkout"}, commit_delay {delay} us: median '
                  f'{statistics.median(got):.0f} adds/s (' + ', '.join(f'{v:.0f}' for v in got)
                  + ')')
    finally:
        server.stop()
        subprocess.run(['rm', '-rf', str(root)], check=False)
    return 0


if __name__ == '__main__':
    sys.exit(main())
