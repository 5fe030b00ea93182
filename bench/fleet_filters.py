"""Fleet map filters beyond one robot: several robots, a session, the recency rule.

bench/map.py's structured descriptors, four robots sharing the map by row: b and c one row in
eight each (12.5 %, each with its own partial HNSW graph), d one in 64 (1.6 %, too few rows
for a graph at 100k), a the rest (73 %, too large for one: it keeps the fleet graph). Robot
a's last 2 % of rows are a new session, its current one. Every query runs each filter, and
for the several-robot filters both paths, interleaved query by query so they share the load
(and which runs first alternates: the first reads the re-ranked rows cold):
``merged`` (each robot's own graph walked, the branches merged, robots without a graph through
the fleet graph or an exact scan) and ``before`` (``merge_robot_graphs`` off: the fleet graph,
then the exact scan of the filtered rows' codes). Agreement is top-1 equal to exact search's
over the same rows. The plans of the session filters show which index serves them.

Usage: python bench/fleet_filters.py [--size 10000] [--dim 8448] [--queries 100]
       [--robot-index-min-rows 1000]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fleet import cpu_name, scratch_server  # noqa: E402
from map import CHUNK, Generator  # noqa: E402

from dad_ros.mapping.postgres import (  # noqa: E402
    PostgresMap,
    _filters,
    shortlist_params,
    shortlist_sql,
)

#: A filter's name, its search keywords, its rows (owner array, session array -> mask), and
#: whether both several-robot paths are timed.
Filter = tuple[str, dict[str, object], Callable[[np.ndarray, np.ndarray], np.ndarray], bool]


def owners(n: int) -> np.ndarray:
    """The robot of each row: b and c one in eight, d one in 64, a the rest."""
    idx = np.arange(n)
    who = np.full(n, 'a')
    who[idx % 8 == 0] = 'b'
    who[idx % 8 == 4] = 'c'
    who[idx % 64 == 2] = 'd'
    return who


def load(uri: str, gen: Generator, n: int,
         min_rows: int) -> tuple[np.ndarray, np.ndarray, int, float]:
    """Bulk-load unindexed, fit the fleet PCA and build every graph once.

    Returns the server id per row, the session per row, a's last session and the seconds.
    """
    who = owners(n)
    ids = np.zeros(n, dtype=np.int64)
    sessions = np.zeros(n, dtype=np.int64)
    current = n - n // 50  # a's rows from here on are its current session
    t0 = time.perf_counter()
    maps = {r: PostgresMap.open(uri, gen.dim, robot=r) for r in 'abcd'}
    try:
        maps['a']._drop_code_indexes()
        switched = False
        for start in range(0, n, CHUNK):
            rows = gen.chunk(start, min(CHUNK, n - start))
            idx = np.arange(start, start + len(rows))
            for robot, fleet in maps.items():
                for part in (idx < current, idx >= current):
                    sel = (who[idx] == robot) & part
                    if not sel.any():
                        continue
                    if robot == 'a' and idx[sel][0] >= current and not switched:
                        switched = bool(fleet.new_session())
                    ids[idx[sel]] = fleet.add_many(rows[sel], idx[sel].astype(float))
                    sessions[idx[sel]] = fleet.session
        last = maps['a'].session
    finally:
        for fleet in maps.values():
            fleet.close()
    with PostgresMap.open(uri, gen.dim, robot='a', session=False) as a:
        a.robot_index_min_rows = min_rows
        a.refit_projection(sample=5000)  # the fleet PCA, the fleet graph, b's and c's graphs
        a._conn.execute('ANALYZE keyframes')
        print(f'robot graphs: {a.stats()["index"]["robot_indexes"]}')
    return ids, sessions, last, time.perf_counter() - t0


def truths(gen: Generator, n: int, queries: np.ndarray, masks: list[np.ndarray]) -> np.ndarray:
    """Exact top-1 row per filter and query, in one pass over the rows: [filters, queries]."""
    best = np.full((len(masks), len(queries)), -np.inf)
    arg = np.zeros((len(masks), len(queries)), dtype=np.int64)
    for start in range(0, n, CHUNK):
        block = gen.chunk(start, min(CHUNK, n - start))
        scores = queries @ block.T
        for f, mask in enumerate(masks):
            masked = np.where(mask[start:start + len(block)], scores, -np.inf)
            top = masked.argmax(axis=1)
            val = masked[np.arange(len(queries)), top]
            better = val > best[f]
            best[f, better], arg[f, better] = val[better], top[better] + start
    return arg


def plan(fleet: PostgresMap, q: np.ndarray, session: int | None, exclude: int | None) -> None:
    """The scan nodes of a session filter's exact fallback, as PostgresMap sends it."""
    sql, params = _filters((), None, session, exclude, None)
    code = fleet.projection.codes(q[None])[0]
    with fleet._conn.transaction():
        fleet._conn.execute('SET LOCAL enable_indexscan = off')
        rows = fleet._conn.execute('EXPLAIN (ANALYZE, BUFFERS) ' + shortlist_sql(sql),
                                   shortlist_params(q, code, params, 150, 150, 4),
                                   prepare=False).fetchall()
    for (line,) in rows:
        if 'Scan' in line or 'Execution Time' in line:
            print('  plan:', line.strip()[:150])


def recency(fleet: PostgresMap, gen: Generator, n: int, who: np.ndarray, ids: np.ndarray,
            sessions: np.ndarray, last: int, count: int) -> None:
    """The recency rule where it bites: queries revisiting a's current session, that session
    excluded, in SQL (``exclude_session``) and as the node's selector does (``where``)."""
    start = n - n // 50
    rows = gen.chunk(start, n - start)
    mine = np.flatnonzero(who[start:] == 'a')[:: max(1, (n - start) // 8 // count)][:count]
    rng = np.random.default_rng(5)
    q = rows[mine] + rng.standard_normal((len(mine), gen.dim)).astype(np.float32) * (
        0.6 / np.sqrt(gen.dim))
    q = (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)
    truth = truths(gen, n, q, [sessions != last])[0]
    kinds: dict[str, dict[str, object]] = {
        'exclude_session': {'exclude_session': last},
        'where (the selector)': {'where': lambda m: m.session != last},
    }
    for label, kwargs in kinds.items():
        got, hits = [], 0
        for query, row in zip(q, truth, strict=True):
            t0 = time.perf_counter()
            found = fleet.search(query, 1, **kwargs)
            got.append(time.perf_counter() - t0)
            hits += bool(found) and found[0].id == ids[int(row)]
        got.sort()
        print(f'recency, {len(q)} queries from the current session, {label}: p50 '
              f'{1e3 * statistics.median(got):.1f} ms, p95 '
              f'{1e3 * got[int(0.95 * (len(got) - 1))]:.1f} ms, top-1 agreement '
              f'{100 * hits / len(q):.1f} %')


def bench(uri: str, gen: Generator, n: int, count: int, min_rows: int) -> None:
    """Time every filter (both several-robot paths interleaved) against exact search."""
    ids, sessions, last, load_s = load(uri, gen, n, min_rows)
    print(f'load + PCA + graphs: {load_s:.1f} s')
    who = owners(n)
    filters: list[Filter] = [
        ('robots b+c (25 %, both graphed)', {'robots': ['b', 'c']},
         lambda w, s: np.isin(w, ['b', 'c']), True),
        ('robots b+d (14 %, d no graph)', {'robots': ['b', 'd']},
         lambda w, s: np.isin(w, ['b', 'd']), True),
        ('robots a+b (86 %, a no graph)', {'robots': ['a', 'b']},
         lambda w, s: np.isin(w, ['a', 'b']), True),
        ('exclude_session current (98 %)', {'exclude_session': last},
         lambda w, s: s != last, False),
        ('session current (2 %)', {'session': last}, lambda w, s: s == last, False),
    ]
    queries, _ = gen.queries(n, count)
    truth = truths(gen, n, queries, [f[2](who, sessions) for f in filters])
    with PostgresMap.open(uri, gen.dim, robot='b', session=False) as fleet:
        print(f'queries: {os.getloadavg()[0]:.1f} load average')
        for f, (label, kwargs, _, both) in enumerate(filters):
            times: dict[bool, list[float]] = {True: [], False: []} if both else {True: []}
            hits = dict.fromkeys(times, 0)
            for i, (q, row) in enumerate(zip(queries, truth[f], strict=True)):
                # the first path a query runs reads its rows cold: alternate which goes first
                for merged in list(times)[::1 if i % 2 else -1]:
                    fleet.merge_robot_graphs = merged
                    t0 = time.perf_counter()
                    found = fleet.search(q, 1, **kwargs)
                    times[merged].append(time.perf_counter() - t0)
                    hits[merged] += bool(found) and found[0].id == ids[int(row)]
            for merged, got in times.items():
                got.sort()
                print(f'{label} {"merged" if merged else "before"}: p50 '
                      f'{1e3 * statistics.median(got):.1f} ms, p95 '
                      f'{1e3 * got[int(0.95 * (len(got) - 1))]:.1f} ms, top-1 agreement '
                      f'{100 * hits[merged] / len(queries):.1f} %')
        recency(fleet, gen, n, who, ids, sessions, last, max(10, count // 5))
        print('session current (2 %), exact fallback:')
        plan(fleet, queries[0], last, None)
        print('exclude_session current (98 %), exact fallback:')
        plan(fleet, queries[0], None, last)
        print(f'done: {os.getloadavg()[0]:.1f} load average')


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('--size', type=int, default=10000, help='keyframes in the map')
    parser.add_argument('--dim', type=int, default=8448, help='descriptor dimension')
    parser.add_argument('--queries', type=int, default=100, help='queries timed per filter')
    parser.add_argument('--robot-index-min-rows', type=int, default=1000,
                        help='robots with this many keyframes get their own graph (b and c)')
    args = parser.parse_args()
    print(f'CPU: {cpu_name()}; {args.size} keyframes x {args.dim}-d; '
          f'{os.getloadavg()[0]:.1f} load average')
    with scratch_server('dad_ros_fleet_filters_') as uri:
        bench(uri, Generator(args.dim), args.size, args.queries, args.robot_index_min_rows)
    return 0


if __name__ == '__main__':
    sys.exit(main())
