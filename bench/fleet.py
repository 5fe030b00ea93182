"""Fleet map speed on the bundled PostgreSQL + pgvector: load, index build, query, writers.

Descriptors are bench/map.py's structured ones (keyframes along smooth routes, noisy revisits
as queries), not random vectors. Two robots share the map: one keyframe in eight belongs to
robot b, so a query restricted to robot b is a 12.5 % filter, the case where pgvector 0.6.2's
post-HNSW filtering loses matches unless the map falls back (it does: widened ef_search, then
an exact scan of the filtered rows). Agreement is the fraction of queries whose top-1 equals
exact search's over the same rows. The queries run twice: before robot b has its own partial
HNSW graph (the map as it was before robot graphs), then after it is built (timed apart).
The writer section times durable adds (one transaction and WAL fsync each) with ~300 KB of
features from 2 processes at once.

Usage: python bench/fleet.py [--size 10000] [--dim 8448] [--queries 200] [--adds 100]
       [--robot-index-min-rows N] [--uri postgresql://...]
       (default: a server started in a temp dir, removed after)
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from map import CHUNK, Generator  # noqa: E402

from dad_ros.mapping.postgres import (  # noqa: E402
    EF_FACTOR,
    FILTERED_RERANK,
    RERANK,
    ROBOT_INDEX_MIN_ROWS,
    PostgresMap,
    robot_index_name,
)
from dad_ros.mapping.server import PgServer  # noqa: E402

EVERY_B = 8


def load(uri: str, gen: Generator, n: int) -> tuple[list[int], float, float]:
    """Bulk-load n keyframes (robot b every EVERY_B-th); row ids, load s, PCA + index s.

    No robot graphs yet (robot_graphs builds them after the queries before them).
    """
    ids = [0] * n
    t0 = time.perf_counter()
    with PostgresMap.open(uri, gen.dim, robot='a') as a, \
            PostgresMap.open(uri, gen.dim, robot='b') as b:
        a._drop_code_indexes()  # bulk load unindexed: the refit below builds the graphs once
        for start in range(0, n, CHUNK):
            rows = gen.chunk(start, min(CHUNK, n - start))
            idx = np.arange(start, start + len(rows))
            mine = idx % EVERY_B == 0
            for who, sel in ((b, mine), (a, ~mine)):
                got = who.add_many(rows[sel], idx[sel].astype(float))
                for row, key in zip(idx[sel], got, strict=True):
                    ids[int(row)] = key
        t1 = time.perf_counter()
    with PostgresMap.open(uri, gen.dim, robot='a', session=False) as a:
        a.robot_index_min_rows = n + 1  # built after the queries without them
        a.refit_projection(sample=5000)  # the fleet PCA, then the fleet HNSW build
        a._conn.execute('ANALYZE keyframes')
    return ids, t1 - t0, time.perf_counter() - t1


def robot_graphs(uri: str, min_rows: int) -> tuple[list[str], float]:
    """Build the robot graphs the map calls for: the robots given one, seconds."""
    t0 = time.perf_counter()
    with PostgresMap.open(uri, robot='a', session=False) as a:
        a.robot_index_min_rows = min_rows
        robots = a.build_robot_indexes()
    return robots, time.perf_counter() - t0


def exact_top1(gen: Generator, n: int, queries: np.ndarray,
               only_b: bool) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth top-1 row and score per query (optionally among robot b's rows)."""
    best = np.full(len(queries), -np.inf)
    arg = np.zeros(len(queries), dtype=np.int64)
    for start in range(0, n, CHUNK):
        block = gen.chunk(start, min(CHUNK, n - start))
        scores = queries @ block.T
        if only_b:
            scores[:, (np.arange(start, start + len(block)) % EVERY_B) != 0] = -np.inf
        top = scores.argmax(axis=1)
        val = scores[np.arange(len(queries)), top]
        better = val > best
        best[better], arg[better] = val[better], top[better] + start
    return arg, best


def index_scans(fleet: PostgresMap, name: str) -> int:
    """How often the server scanned index ``name`` (0 when it does not exist)."""
    fleet._conn.execute('SELECT pg_stat_force_next_flush()')
    row = fleet._conn.execute('SELECT idx_scan FROM pg_stat_user_indexes WHERE indexrelname = '
                              '%s', (name,)).fetchone()
    return int(row[0]) if row else 0


def queries_bench(uri: str, gen: Generator, n: int, ids: list[int], count: int,
                  configs: list[tuple[int, int, int]], truths: dict) -> dict:
    """Query p50/p95 and top-1 agreement, unfiltered and restricted to robot b.

    Each config (re-rank rows, ef_search per row, filtered re-rank rows) runs over the same
    map and queries, interleaved query by query, so their ratios share the machine's load.
    ``truths``: exact top-1 per filter, filled on the first call and reused.
    """
    queries, _ = gen.queries(n, count)
    out = {}
    name = robot_index_name('b')
    variants = configs
    with PostgresMap.open(uri, gen.dim, robot='b', session=False) as fleet:
        for label, robots in (('all', None), ('robot b (12.5 %)', ['b'])):
            if label not in truths:
                truths[label] = exact_top1(gen, n, queries, robots is not None)
            truth, best = truths[label]
            times: dict[tuple[int, int, int], list[float]] = {v: [] for v in variants}
            hits = dict.fromkeys(variants, 0)
            gaps: dict[tuple[int, int, int], list[float]] = {v: [] for v in variants}
            scans = index_scans(fleet, name)
            for q, row, score in zip(queries, truth, best, strict=True):
                for variant in variants:
                    fleet.rerank, fleet.ef_factor, fleet.filtered_rerank = variant
                    t0 = time.perf_counter()
                    found = fleet.search(q, 1, robots=robots)
                    times[variant].append(time.perf_counter() - t0)
                    hit = bool(found) and found[0].id == ids[int(row)]
                    hits[variant] += hit
                    if not hit:  # how far below exact search's top-1 the answer scored
                        gaps[variant].append(float(score) - (found[0].score if found else 0.0))
            print(f'{label}: robot b\'s graph scanned {index_scans(fleet, name) - scans} times '
                  f'in {len(queries) * len(configs)} searches')
            for variant in variants:
                got = sorted(times[variant])
                out[label, variant] = {'p50_ms': 1e3 * statistics.median(got),
                                       'p95_ms': 1e3 * got[int(0.95 * (len(got) - 1))],
                                       'top1_agreement': hits[variant] / len(queries),
                                       'miss_gaps': sorted(gaps[variant])}
        explain(fleet, queries[0])
    return out


def explain(fleet: PostgresMap, q: np.ndarray) -> None:
    """Print the scan nodes of one filtered query's plan, as PostgresMap sends it."""
    from dad_ros.mapping.postgres import _filters, graph_settings, shortlist_params, shortlist_sql

    sql, params = _filters((), None, None, None, ['b'])
    code = fleet.projection.codes(q[None])[0]
    window = fleet.ef_factor * max(fleet.rerank, 8)
    with fleet._conn.transaction():  # the graph walk as search() plans it (exact: on a miss)
        fleet._conn.execute(graph_settings(window, robot_graph=fleet._graphs(['b'])[1]))
        rows = fleet._conn.execute(
            'EXPLAIN (ANALYZE, BUFFERS) ' + shortlist_sql(sql),
            shortlist_params(q, code, params, window, max(window, fleet.filtered_rerank), 4),
            prepare=False).fetchall()
    for (line,) in rows:
        if 'Scan' in line or 'Execution Time' in line or 'Planning Time' in line:
            print('plan:', line.strip()[:160])


def _writer(uri: str, robot: str, dim: int, adds: int, feature_bytes: int,
            start: multiprocessing.synchronize.Event, done: multiprocessing.Queue,
            tree: str | None = None) -> None:
    rng = np.random.default_rng(abs(hash(robot)) % 2**32)
    opener = PostgresMap
    if tree is not None:  # another checkout's dad_ros (a before/after in one run)
        for name in [m for m in sys.modules if m == 'dad_ros' or m.startswith('dad_ros.')]:
            del sys.modules[name]
        sys.path.insert(0, tree)
        import importlib
        opener = importlib.import_module('dad_ros.mapping.postgres').PostgresMap
    with opener.open(uri, dim, robot=robot) as fleet:
        vecs = rng.standard_normal((adds, dim)).astype(np.float32)
        blob = rng.bytes(feature_bytes)
        start.wait()
        t0 = time.perf_counter()
        for i in range(adds):
            fleet.add(vecs[i], float(i), attachments={'features': blob})
        done.put(time.perf_counter() - t0)


def writers_bench(uri: str, dim: int, adds: int, feature_bytes: int = 300_000,
                  tree: str | None = None, tag: str = '') -> dict:
    """Durable adds/s in total from 2 writer processes (features in the same transaction)."""
    ctx = multiprocessing.get_context('spawn')
    start, done = ctx.Event(), ctx.Queue()
    procs = [ctx.Process(target=_writer,
                         args=(uri, r + tag, dim, adds, feature_bytes, start, done, tree))
             for r in ('w1', 'w2')]
    for p in procs:
        p.start()
    time.sleep(3.0)  # both connected and ready
    t0 = time.perf_counter()
    start.set()
    walls = [done.get(timeout=600) for _ in procs]
    wall = time.perf_counter() - t0
    for p in procs:
        p.join()
    return {'adds_per_s_total': 2 * adds / wall, 'per_writer_s': walls}


def report(rows: dict, phase: str) -> None:
    """One line per filter and setting."""
    for (label, config), row in rows.items():
        print(f'query {label} {":".join(map(str, config))} ({phase}): p50 {row["p50_ms"]:.1f} '
              f'ms, p95 {row["p95_ms"]:.1f} ms, '
              f'top-1 agreement with exact {100 * row["top1_agreement"]:.1f} %'
              + (f'; misses score {", ".join(f"{g:.2g}" for g in row["miss_gaps"])} '
                 'below exact top-1' if row['miss_gaps'] else ''))


def cpu_name() -> str:
    text = subprocess.run(['lscpu'], capture_output=True, text=True, check=False).stdout
    for line in text.splitlines():
        if line.startswith('Model name'):
            return line.split(':', 1)[1].strip()
    return 'unknown CPU'


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('--size', type=int, default=10000, help='keyframes in the map')
    parser.add_argument('--dim', type=int, default=8448, help='descriptor dimension')
    parser.add_argument('--queries', type=int, default=200, help='queries timed per filter')
    parser.add_argument('--adds', type=int, default=100, help='durable adds per writer')
    parser.add_argument('--configs', default=f'{RERANK}:{EF_FACTOR}:{FILTERED_RERANK}',
                        help='search settings to compare, RERANK:EF_FACTOR:FILTERED_RERANK,...')
    parser.add_argument('--baseline-tree', default=None,
                        help="also time the writers with this checkout's dad_ros, alternating")
    parser.add_argument('--robot-index-min-rows', type=int, default=ROBOT_INDEX_MIN_ROWS,
                        help='robots with this many keyframes get their own graph')
    parser.add_argument('--uri', default=None, help='an existing fleet map database (empty)')
    args = parser.parse_args()
    print(f'CPU: {cpu_name()}; {args.size} keyframes x {args.dim}-d; '
          f'{os.getloadavg()[0]:.1f} load average')
    root = None
    uri = args.uri
    if uri is None:
        root = Path(tempfile.mkdtemp(prefix='dad_ros_fleet_bench_'))
        server = PgServer(root)
        server.init()
        uri = server.start()
    try:
        gen = Generator(args.dim)
        ids, load_s, index_s = load(uri, gen, args.size)
        print(f'load: {args.size / load_s:.0f} keyframes/s bulk ({load_s:.1f} s); fleet PCA + '
              f'HNSW build {index_s:.1f} s')
        configs = []
        for text in args.configs.split(','):
            rerank, ef_factor, filtered = (int(v) for v in text.split(':'))
            configs.append((rerank, ef_factor, filtered))
        truths: dict = {}
        for phase in ('before robot graphs', 'with robot graphs'):
            if phase != 'before robot graphs':
                indexed, robot_s = robot_graphs(uri, args.robot_index_min_rows)
                print(f'robot graphs ({", ".join(indexed) or "none"}) built in {robot_s:.1f} s')
            print(f'{phase}: {os.getloadavg()[0]:.1f} load average')
            report(queries_bench(uri, gen, args.size, ids, args.queries, configs, truths),
                   phase)
        trees = [(None, 'this checkout')]
        if args.baseline_tree:
            trees.insert(0, (args.baseline_tree, args.baseline_tree))
        for round_ in range(2 if args.baseline_tree else 1):
            for tree, name in trees:
                w = writers_bench(uri, args.dim, args.adds, tree=tree, tag=f'_{round_}')
                print(f'2 writers, 300 KB features each add ({name}): '
                      f'{w["adds_per_s_total"]:.0f} durable adds/s in total')
    finally:
        if root is not None:
            server.stop()
            subprocess.run(['rm', '-rf', str(root)], check=False)
    return 0


if __name__ == '__main__':
    sys.exit(main())
