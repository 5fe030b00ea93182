"""Filters on several robots: each robot's own graph walked, the branches merged, exactly."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fleet_support import index_scans, new_database
from test_map_helpers import DIM, descriptors, noisy

from dad_ros.mapping import postgres
from dad_ros.mapping.postgres import (
    PostgresMap,
    _Branch,
    _filters,
    graph_settings,
    merged_params,
    merged_sql,
    robot_index_name,
)

#: Rows per robot: a holds most of the map, b and c get graphs, d is too small for one.
SIZES = {'a': 1100, 'b': 300, 'c': 300, 'd': 60}


@pytest.fixture(scope='module')
def fleet(fleet_server) -> tuple[str, dict[str, np.ndarray], dict[str, list[int]]]:
    """Four robots loaded unindexed, then the graphs built once; b and c (17 % each) have
    their own (the tests only search, so they share it)."""
    uri = new_database(fleet_server)
    x = descriptors(sum(SIZES.values()), seed=21)
    rows, ids, start = {}, {}, 0
    for robot, size in SIZES.items():
        rows[robot] = x[start:start + size]
        with PostgresMap.open(uri, DIM, robot=robot) as m:
            m._drop_code_indexes()
            ids[robot] = m.add_many(rows[robot], np.arange(size, dtype=float))
        start += size
    with PostgresMap.open(uri, DIM, robot='a', session=False) as m:
        m.robot_index_min_rows = 250
        m._build_code_indexes()  # the fleet graph, then b's and c's
        assert m.stats()['index']['robot_indexes'] == ['b', 'c']  # a: 62.5 %, d: 60 rows
    return uri, rows, ids


def _exact(rows: dict[str, np.ndarray], ids: dict[str, list[int]], robots: list[str],
           q: np.ndarray, k: int, upto: int | None = None) -> list[int]:
    """Exact top-k over the robots' rows (stamps below ``upto`` when given)."""
    x = np.concatenate([rows[r][:upto] for r in robots])
    keys = np.concatenate([ids[r][:upto] for r in robots])
    return keys[np.argsort(-(x @ q))[:k]].tolist()


def test_a_filter_to_two_robots_walks_both_graphs(fleet) -> None:
    uri, rows, ids = fleet
    queries = noisy(np.concatenate([rows['b'][::60], rows['c'][::60]]), seed=22)
    with PostgresMap.open(uri, DIM, robot='b', session=False) as m:
        assert m._graphs(['b', 'c', 'b']) == (True, ('b', 'c'))
        assert abs(m._graphed_share - 600 / 1760) < 0.01  # their graphs' rows: merged
        sql, params = _filters((), None, None, None, None)
        branches = [_Branch('own', ('b',)), _Branch('own', ('c',))]
        code = m.projection.codes(queries[0][None])[0]
        with m._conn.transaction():
            m._conn.execute(graph_settings(300, robot_graph=True))
            plan = m._conn.execute('EXPLAIN (FORMAT JSON) ' + merged_sql(sql, branches),
                                   merged_params(queries[0], code, params, branches, 300, 150,
                                                 4), prepare=False).fetchone()
        assert plan is not None
        text = json.dumps(plan[0])
        assert all(f'"Index Name": "{robot_index_name(r)}"' in text for r in 'bc')
        before = {r: index_scans(m, robot_index_name(r)) for r in 'bc'}
        for q in [*queries, *queries]:  # past psycopg's and the server's plan-cache thresholds
            found = m.search(q, 5, robots=['b', 'c'])
            assert [r.id for r in found] == _exact(rows, ids, ['b', 'c'], q, 5)
        for robot in 'bc':
            assert index_scans(m, robot_index_name(robot)) - before[robot] >= 2 * len(queries)
        # k come back whenever k exist: a stamp filter on top leaves 2 x 8 rows
        q = queries[0]
        few = m.search(q, 20, robots=['b', 'c'], max_stamp=7.0)
        assert [r.id for r in few] == _exact(rows, ids, ['b', 'c'], q, 20, upto=8)
        assert len(m.search(q, 600, robots=['c', 'b'])) == 600


@pytest.mark.parametrize('large', [False, True])
def test_robots_with_and_without_graphs_merge_exactly(fleet, large: bool) -> None:
    uri, rows, ids = fleet
    with PostgresMap.open(uri, DIM, robot='b', session=False) as m:
        if large:
            m.exact_codes_below = 0  # the fleet graph first, as at scale (d fails its window)
        assert m._graphs(['d', 'b']) == (True, ('b',))
        for q in noisy(np.concatenate([rows['d'][::10], rows['b'][::100]]), seed=23):
            for robots in (['b', 'd'], ['b', 'c', 'd'], ['a', 'b']):
                assert [r.id for r in m.search(q, 5, robots=robots)] == \
                    _exact(rows, ids, robots, q, 5)
        m.merge_robot_graphs = False  # the path before merging: the same answers
        q = noisy(rows['d'][:1], seed=24)[0]
        assert [r.id for r in m.search(q, 5, robots=['b', 'd'])] == \
            _exact(rows, ids, ['b', 'd'], q, 5)


def test_excluding_the_current_session_walks_the_graph(fleet_uri, monkeypatch) -> None:
    x = descriptors(1000, seed=25)
    with PostgresMap.open(fleet_uri, DIM, robot='a') as a:
        ids_a = a.add_many(x, np.arange(1000.0))
    with PostgresMap.open(fleet_uri, DIM, robot='r') as r:  # revisits x[470:530] just now
        r.add_many(noisy(np.repeat(x[470:530], 5, axis=0), scale=0.01, seed=26),
                   np.arange(300.0))
        current = r.session
    q = noisy(x[500:501], seed=27)[0]
    with PostgresMap.open(fleet_uri, DIM, robot='r', session=False) as m:
        m._conn.execute('ANALYZE keyframes')  # the planner's row count, which _graphs reads
        m.exact_codes_below = 0  # the fleet graph, as at scale (a sort would not window)
        m._conn.execute('SET enable_sort = off')
        exact_scans = []
        shortlist = m._shortlist

        def spy(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202 - counts exact scans
            exact_scans.append(args[-1] is None)
            return shortlist(*args, **kwargs)

        monkeypatch.setattr(m, '_shortlist', spy)
        found = m.search(q, 5, exclude_session=current)  # r's 300 rows fill its window first
        assert [f.id for f in found] == np.array(ids_a)[np.argsort(-(x @ q))[:5]].tolist()
        assert exact_scans == [False]  # the graph's window served it, no exact scan
        # that window (ef_search 400) fails the half-window check a selecting filter gets
        sql, params = _filters((), None, None, current, None)
        code = m.projection.codes(q[None])[0]
        rows, full = shortlist(q, code, 20, 40, sql, params, 400)
        assert not full and len(rows) == 20 and rows[0].id == found[0].id
        assert shortlist(q, code, 20, 40, sql, params, 400, excluding=True)[1]


def test_robots_holding_half_a_large_map_keep_the_fleet_graph(fleet, monkeypatch) -> None:
    uri, rows, ids = fleet
    monkeypatch.setattr(postgres, 'MERGE_BELOW_SHARE', 0.3)  # b and c hold 34 % of the map
    with PostgresMap.open(uri, DIM, robot='b', session=False) as m:
        m.exact_codes_below = 0  # a large map: the fleet graph's window keeps half
        before = index_scans(m, robot_index_name('b'))
        for q in noisy(rows['b'][::100], seed=28):
            assert [r.id for r in m.search(q, 5, robots=['b', 'c'])] == \
                _exact(rows, ids, ['b', 'c'], q, 5)
        assert index_scans(m, robot_index_name('b')) == before  # not merged
        assert [r.id for r in m.search(q, 5, robots=['b'])] == _exact(rows, ids, ['b'], q, 5)
        assert index_scans(m, robot_index_name('b')) > before  # one robot: its own graph
