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
       [--robot-index-min-rows N] [--compare-builds server,0,1] [--keep]
       [--uri postgresql://... [--no-load]]
       (default: a server started in a temp dir, removed after unless --keep)

The index build is timed by phase: the fleet PCA fit, the recode of every row, VACUUM, the
fleet graph build, and the robot graphs (built later, timed on their own).
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from map import CHUNK, Generator  # noqa: E402

from dad_ros.mapping.postgres import (  # noqa: E402
    EF_FACTOR,
    FILTERED_RERANK,
    RERANK,
    ROBOT_INDEX_MIN_ROWS,
    PostgresMap,
    graph_build_settings,
    robot_index_name,
)
from dad_ros.mapping.schema import INDEX_SQL  # noqa: E402
from dad_ros.mapping.server import PgServer  # noqa: E402

EVERY_B = 8
#: The filters timed: none, and robot b only (the 12.5 % filter; last: exact_top1 masks).
FILTERS: dict[str, list[str] | None] = {'all': None, 'robot b (12.5 %)': ['b']}


def load(uri: str, gen: Generator, n: int, fit_first: int = 0
         ) -> tuple[list[int], float, dict[str, float]]:
    """Bulk-load n keyframes (robot b every EVERY_B-th), unindexed; row ids, seconds, fit.

    ``fit_first``: after that many rows (a multiple of CHUNK), fit the fleet PCA on them and
    recode them; the rest are coded by it as they go in (the fit's phases come back).
    """
    ids = [0] * n
    fit: dict[str, float] = {}
    t0 = time.perf_counter()
    with PostgresMap.open(uri, gen.dim, robot='a') as a, \
            PostgresMap.open(uri, gen.dim, robot='b') as b:
        a._drop_code_indexes()  # bulk load unindexed: the refit below builds the graphs once
        for start in tqdm(range(0, n, CHUNK), desc='load', unit='chunk', mininterval=30):
            if fit_first and start == fit_first:
                t1 = time.perf_counter()
                index(uri, gen.dim, n, fit)
                a._drop_code_indexes()  # the rest goes in unindexed too
                fit['total'] = time.perf_counter() - t1
                t0 += fit['total']
            rows = gen.chunk(start, min(CHUNK, n - start))
            idx = np.arange(start, start + len(rows))
            mine = idx % EVERY_B == 0
            for who, sel in ((b, mine), (a, ~mine)):
                got = who.add_many(rows[sel], idx[sel].astype(float))
                for row, key in zip(idx[sel], got, strict=True):
                    ids[int(row)] = key
    return ids, time.perf_counter() - t0, fit


def index(uri: str, dim: int, n: int, phases: dict[str, float] | None = None
          ) -> dict[str, float]:
    """The fleet PCA, the recode and the fleet graph (no robot graphs yet); seconds of each.

    Robot graphs come after the queries without them (robot_graphs).
    """
    phases = {} if phases is None else phases
    with PostgresMap.open(uri, dim, robot='a', session=False) as a:
        a._conn.add_notice_handler(lambda d: print(f'NOTICE: {d.message_primary}'))
        a.robot_index_min_rows = n + 1
        a.refit_projection(sample=5000, phases=phases)
        t0 = time.perf_counter()
        a._conn.execute('ANALYZE keyframes')
        phases['analyze'] = time.perf_counter() - t0
    return phases


def graph_only(uri: str, n: int) -> dict[str, float]:
    """The fleet graph of rows already coded (--fit-first), then ANALYZE; seconds of each.

    pgvector's NOTICEs (a graph outgrowing its memory) are printed: the server logs none.
    """
    phases = {}
    with PostgresMap.open(uri, robot='a', session=False) as a:
        a.robot_index_min_rows = n + 1
        a._conn.add_notice_handler(lambda d: print(f'NOTICE: {d.message_primary}'))
        for name, step in (('graphs', a._build_code_indexes),
                           ('analyze', lambda: a._conn.execute('ANALYZE keyframes'))):
            t0 = time.perf_counter()
            step()
            phases[name] = time.perf_counter() - t0
    return phases


def ids_from_map(uri: str, n: int) -> list[int]:
    """Row ids of a kept bench map (the stamps are the generator's row numbers).

    The writer section's rows (random vectors, other robots) are deleted first: exact search
    here covers robots a and b only.
    """
    with PostgresMap.open(uri, robot='a', session=False) as a:
        a._conn.execute("DELETE FROM keyframes WHERE robot NOT IN ('a', 'b')")
        rows = a._conn.execute("SELECT id, stamp FROM keyframes WHERE robot IN ('a', 'b')"
                               ).fetchall()
    ids = [0] * n
    for key, stamp in rows:
        ids[int(stamp)] = int(key)
    if len(rows) != n:
        raise SystemExit(f'the kept map holds {len(rows)} bench keyframes, not --size {n}')
    return ids


def compare_builds(uri: str, n: int, variants: list[str]) -> None:
    """Time the fleet graph build alone under each variant, then keep the map's own build.

    A variant is ``server`` (the server's settings) or a worker count with the memory
    graph_build_settings gives. pgvector's NOTICEs (graph outgrew memory) are printed.
    """
    with PostgresMap.open(uri, robot='a', session=False) as a:
        notes: list[str] = []
        a._conn.add_notice_handler(lambda d: notes.append(str(d.message_primary)))
        for variant in [*variants, 'map']:
            a._conn.execute('DROP INDEX IF EXISTS keyframes_code')
            notes.clear()
            t0 = time.perf_counter()
            if variant == 'server':
                a._conn.execute(INDEX_SQL)
            else:
                workers = None if variant == 'map' else int(variant)
                have = a._conn.execute("SELECT setting::bigint * 1024 FROM pg_settings "
                                       "WHERE name = 'maintenance_work_mem'").fetchone()[0]
                settings = graph_build_settings(n, int(have), workers=workers)
                with a._conn.transaction():
                    for stmt in settings:
                        a._conn.execute(stmt.replace('SET ', 'SET LOCAL ', 1))
                    a._conn.execute(INDEX_SQL)
            took = time.perf_counter() - t0
            shown = 'the map\'s own settings' if variant == 'map' else (
                'the server\'s settings' if variant == 'server' else f'{variant} workers')
            print(f'fleet graph build ({shown}): {took:.1f} s; '
                  f'{"; ".join(notes) or "no NOTICE"}; {os.getloadavg()[0]:.1f} load average')
            if variant != 'server':
                print('  with ' + '; '.join(settings))


def save_truths(path: str, gen: Generator, n: int, count: int) -> None:
    """The queries and their exact top-1 (both filters) into ``path`` (.npz), for a later run.

    At 1M the two generator passes take about 20 minutes: done beside the load, not after it.
    """
    queries = gen.queries(n, count)[0]
    found = exact_top1(gen, n, queries)
    np.savez(path, n=n, queries=queries,
             **{f'{i}_{part}': found[label][j] for i, label in enumerate(FILTERS)
                for j, part in enumerate(('row', 'score'))})


def load_truths(path: str, n: int, count: int) -> dict:
    """What save_truths wrote, checked against this run's --size and --queries."""
    with np.load(path) as got:
        if int(got['n']) != n or len(got['queries']) != count:
            raise SystemExit(f'{path} holds {len(got["queries"])} queries over {int(got["n"])} '
                             f'keyframes, not --queries {count} over --size {n}')
        truths: dict = {'queries': got['queries']}
        for i, label in enumerate(FILTERS):
            truths[label] = (got[f'{i}_row'], got[f'{i}_score'])
    return truths


def robot_graphs(uri: str, min_rows: int) -> tuple[list[str], float]:
    """Build the robot graphs the map calls for: the robots given one, seconds."""
    t0 = time.perf_counter()
    with PostgresMap.open(uri, robot='a', session=False) as a:
        a.robot_index_min_rows = min_rows
        robots = a.build_robot_indexes()
    return robots, time.perf_counter() - t0


def exact_top1(gen: Generator, n: int, queries: np.ndarray) -> dict[str, tuple]:
    """Ground-truth top-1 row and score per query, over all rows and among robot b's.

    One pass over the generated rows for both filters (at 1M a pass is minutes).
    """
    found = {}
    for label in FILTERS:
        found[label] = (np.zeros(len(queries), dtype=np.int64), np.full(len(queries), -np.inf))
    for start in tqdm(range(0, n, CHUNK), desc='exact search', unit='chunk', mininterval=30):
        block = gen.chunk(start, min(CHUNK, n - start))
        scores = queries @ block.T
        for label, robots in FILTERS.items():
            if robots is not None:
                scores[:, (np.arange(start, start + len(block)) % EVERY_B) != 0] = -np.inf
            arg, best = found[label]
            top = scores.argmax(axis=1)
            val = scores[np.arange(len(queries)), top]
            better = val > best
            best[better], arg[better] = val[better], top[better] + start
    return found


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
    if 'queries' not in truths:
        truths['queries'] = gen.queries(n, count)[0]
    queries = truths['queries']
    out = {}
    name = robot_index_name('b')
    variants = configs
    if not set(FILTERS) <= set(truths):
        truths.update(exact_top1(gen, n, queries))
    with PostgresMap.open(uri, gen.dim, robot='b', session=False) as fleet:
        for label, robots in FILTERS.items():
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
        fleet._conn.execute(graph_settings(window, robot_graph=bool(fleet._graphs(['b'])[1])))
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


@contextlib.contextmanager
def scratch_server(prefix: str) -> Iterator[str]:
    """A server in a temp dir for one bench run: its URI; stopped and removed after."""
    root = Path(tempfile.mkdtemp(prefix=prefix))
    server = PgServer(root)
    server.init()
    try:
        yield server.start()
    finally:
        server.stop()
        subprocess.run(['rm', '-rf', str(root)], check=False)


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
    parser.add_argument('--keep', action='store_true',
                        help='keep the temp server (and its map) for a second query run')
    parser.add_argument('--no-load', action='store_true',
                        help="query a map --keep kept (--uri; --size as it was loaded)")
    parser.add_argument('--compare-builds', default='',
                        help="also time the fleet graph build alone with these settings, "
                             "'server' or worker counts, e.g. server,0,1,2")
    parser.add_argument('--truth-only', default=None, metavar='NPZ',
                        help='only compute the queries and their exact top-1 into NPZ, exit')
    parser.add_argument('--truth-file', default=None, metavar='NPZ',
                        help='take the queries and exact top-1 from a --truth-only NPZ')
    parser.add_argument('--fit-first', type=int, default=0, metavar='N',
                        help='fit the fleet PCA on the first N rows loaded, then load the '
                             'rest coded by it (no recode of the whole map; a sample of the '
                             'first routes, not of all)')
    args = parser.parse_args()
    if args.truth_only:
        save_truths(args.truth_only, Generator(args.dim), args.size, args.queries)
        return 0
    print(f'CPU: {cpu_name()}; {args.size} keyframes x {args.dim}-d; '
          f'{os.getloadavg()[0]:.1f} load average')
    if args.no_load and args.uri is None:
        parser.error('--no-load queries a kept map: give its --uri')
    root = None
    uri = args.uri
    if uri is None:
        root = Path(tempfile.mkdtemp(prefix='dad_ros_fleet_bench_'))
        server = PgServer(root)
        server.init()
        uri = server.start()
        if args.keep:
            print(f'server dir {root} (kept), map {uri}')
    try:
        gen = Generator(args.dim)
        if args.no_load:
            ids = ids_from_map(uri, args.size)
        else:
            if args.fit_first % CHUNK or args.fit_first >= args.size:
                parser.error(f'--fit-first: a multiple of {CHUNK} below --size')
            ids, load_s, fit = load(uri, gen, args.size, args.fit_first)
            print(f'load: {args.size / load_s:.0f} keyframes/s bulk ({load_s:.1f} s); '
                  f'{os.getloadavg()[0]:.1f} load average')
            if fit:
                print(f'fleet PCA on the first {args.fit_first} rows, during the load: '
                      + ', '.join(f'{k} {v:.1f} s' for k, v in fit.items()))
            phases = (graph_only(uri, args.size) if fit else index(uri, gen.dim, args.size))
            print('index: ' + ', '.join(f'{k} {v:.1f} s' for k, v in phases.items())
                  + f' (fleet graph build alone: {phases["graphs"]:.1f} s; all phases '
                  f'{sum(phases.values()):.1f} s); {os.getloadavg()[0]:.1f} load average')
            if args.compare_builds:
                compare_builds(uri, args.size, args.compare_builds.split(','))
        configs = []
        for text in args.configs.split(','):
            rerank, ef_factor, filtered = (int(v) for v in text.split(':'))
            configs.append((rerank, ef_factor, filtered))
        truths: dict = {}
        if args.truth_file:
            truths = load_truths(args.truth_file, args.size, args.queries)
        kept = ('with robot graphs',)  # a kept map has its robot graphs already
        for phase in kept if args.no_load else ('before robot graphs', *kept):
            if phase != 'before robot graphs':
                indexed, robot_s = robot_graphs(uri, args.robot_index_min_rows)
                print(f'robot graphs ({", ".join(indexed) or "none"}) built in {robot_s:.1f} s')
            print(f'{phase}: {os.getloadavg()[0]:.1f} load average')
            report(queries_bench(uri, gen, args.size, ids, args.queries, configs, truths),
                   phase)
        trees = [(None, 'this checkout')]
        if args.baseline_tree:
            trees.insert(0, (args.baseline_tree, args.baseline_tree))
        for round_ in range(2 if args.baseline_tree else 1 if args.adds else 0):
            for tree, name in trees:
                w = writers_bench(uri, args.dim, args.adds, tree=tree, tag=f'_{round_}')
                print(f'2 writers, 300 KB features each add ({name}): '
                      f'{w["adds_per_s_total"]:.0f} durable adds/s in total')
    finally:
        if root is not None and not args.keep:
            server.stop()
            subprocess.run(['rm', '-rf', str(root)], check=False)
        elif root is not None:
            print(f'kept: {root} (dad_ros map server stop {root}; then rm -rf it)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
