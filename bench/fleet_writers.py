"""Durable adds/s from 2 fleet map writers with ~300 KB features: code and group commit.

The map is preloaded with bench/map.py's structured descriptors (one robot, the fleet graph
built), then bench/fleet.py's writers_bench runs round after round, every variant once per
round (the order reversed every other round) so the variants share the machine's load: each
checkout given (``--baseline-tree``,
then this one) under each ``commit_delay`` (microseconds, with ``commit_siblings``; set with
ALTER SYSTEM and a reload between runs). Every add is its own durable commit throughout:
``commit_delay`` only makes a committing backend wait for others to join its WAL flush.

Usage: python bench/fleet_writers.py [--size 5000] [--dim 8448] [--adds 100] [--rounds 3]
       [--commit-delays 0,1000] [--commit-siblings 1] [--profile N] [--baseline-tree DIR]
"""

from __future__ import annotations

import argparse
import itertools
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fleet import cpu_name, scratch_server, writers_bench  # noqa: E402
from map import CHUNK, Generator  # noqa: E402

from dad_ros.mapping.postgres import PostgresMap  # noqa: E402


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


def profile(uri: str, dim: int, adds: int, feature_bytes: int = 300_000) -> None:
    """Where one add's time goes: the four statements of a transactional add, timed apart.

    One writer, PostgresMap's sequence (BEGIN; lock + projection version; the row and its
    attachments; COMMIT), then the same with no attachment and with the flush not waited for
    (synchronous_commit off, for this measurement only). Medians in ms.
    """
    from dad_ros.mapping.postgres import PROJECTION_LOCK
    from dad_ros.mapping.schema import as_vector

    rng = np.random.default_rng(0)
    blob = rng.bytes(feature_bytes)
    vec = rng.standard_normal(dim).astype(np.float32)
    vec /= np.linalg.norm(vec)
    with PostgresMap.open(uri, dim, robot='profile') as m:
        conn = m._conn
        for label, names, sync in (('with 300 KB features', ['f'], 'on'),
                                   ('no attachment', [], 'on'),
                                   ('synchronous_commit off', ['f'], 'off')):
            conn.execute(f'SET synchronous_commit = {sync}')
            parts: dict[str, list[float]] = {'BEGIN': [], 'lock': [], 'insert': [],
                                             'COMMIT': [], 'all': []}
            for i in range(adds):
                code = m.projection.codes(vec[None])[0]
                marks = [time.perf_counter()]
                conn.execute('BEGIN')
                marks.append(time.perf_counter())
                conn.execute('SELECT projection_version FROM maps, '
                             'pg_advisory_xact_lock_shared(%s)', (PROJECTION_LOCK,)).fetchone()
                marks.append(time.perf_counter())
                conn.execute(
                    'WITH ins AS (INSERT INTO keyframes (robot, session, stamp, descriptor, '
                    'code) VALUES (%s, %s, %s, %b, %b) RETURNING id), att AS (INSERT INTO '
                    'attachments (keyframe, robot, name, data) SELECT ins.id, %s, a.name, '
                    'a.data FROM ins, unnest(%s::text[], %b::bytea[]) AS a (name, data)) '
                    'SELECT id FROM ins', ('profile', m.session, float(i), as_vector(vec),
                                           as_vector(code), 'profile', names,
                                           [blob] * len(names))).fetchone()
                marks.append(time.perf_counter())
                conn.execute('COMMIT')
                marks.append(time.perf_counter())
                for key, t0, t1 in zip(parts, marks, marks[1:], strict=False):
                    parts[key].append(1e3 * (t1 - t0))
                parts['all'].append(1e3 * (marks[-1] - marks[0]))
            print(f'profile, {label}: ' + ', '.join(
                f'{k} {statistics.median(v):.2f}' for k, v in parts.items()) + ' ms (p50)')
        conn.execute('SET synchronous_commit = on')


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
    parser.add_argument('--profile', type=int, default=0,
                        help='first time this many single-writer adds statement by statement')
    parser.add_argument('--baseline-tree', default=None,
                        help="also time the writers with this checkout's dad_ros")
    args = parser.parse_args()
    print(f'CPU: {cpu_name()}; {args.size} keyframes x {args.dim}-d preloaded; '
          f'{os.getloadavg()[0]:.1f} load average')
    with scratch_server('dad_ros_fleet_writers_') as uri:
        print(f'preload: {preload(uri, Generator(args.dim), args.size):.1f} s')
        if args.profile:
            profile(uri, args.dim, args.profile)
        trees = [*([args.baseline_tree] if args.baseline_tree else []), None]
        delays = [int(v) for v in args.commit_delays.split(',')]
        rates: dict[tuple[str | None, int], list[float]] = {}
        for round_ in range(args.rounds):
            variants = list(itertools.product(trees, delays))
            for tree, delay in variants[::-1 if round_ % 2 else 1]:  # alternate who goes first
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
    return 0


if __name__ == '__main__':
    sys.exit(main())
