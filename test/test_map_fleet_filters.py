"""Filters on several robots: each robot's own graph walked, the branches merged, exactly."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fleet_support import index_scans, new_database
from test_map_helpers import DIM, descriptors, noisy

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
