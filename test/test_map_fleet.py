"""The fleet map on a real PostgreSQL + pgvector: filters, writers, robots, errors, schema."""

from __future__ import annotations

import json
import threading
from collections.abc import Callable

import numpy as np
import pytest
from fleet_support import index_scans
from test_map_helpers import DIM, descriptors, noisy

from dad_ros.cli import main
from dad_ros.mapping import MapCorruptError, MapError
from dad_ros.mapping.backend import open_map
from dad_ros.mapping.loop_closure import CandidateSelector, SelectorConfig
from dad_ros.mapping.postgres import (
    GRAPH_BYTES_PER_ROW,
    GRAPH_MEMORY_MAX,
    PostgresMap,
    _filters,
    graph_build_settings,
    graph_settings,
    robot_index_name,
    shortlist_params,
    shortlist_sql,
)
from dad_ros.mapping.schema import INDEX_SQL, SCHEMA_VERSION


def _two_robots(uri: str, n_a: int, n_b: int) -> tuple[np.ndarray, list[int], list[int]]:
    """Robot a maps most of the forest, robot b a few places (bulk-loaded, one index build)."""
    x = descriptors(n_a + n_b, seed=3)
    with PostgresMap.open(uri, DIM, robot='a') as a, a.index_deferred():
        ids_a = a.add_many(x[:n_a], np.arange(n_a, dtype=float))
    with PostgresMap.open(uri, DIM, robot='b') as b, b.index_deferred():
        ids_b = b.add_many(x[n_a:], np.arange(n_b, dtype=float))
    return x, ids_a, ids_b


def test_a_selective_filter_still_returns_k_matches(fleet_uri) -> None:
    x, ids_a, ids_b = _two_robots(fleet_uri, 1960, 40)  # robot b: 2 % of the rows
    with PostgresMap.open(fleet_uri, DIM, robot='b', session=False) as m:
        m.exact_codes_below = 0  # walk the HNSW graph, as a large map does
        q = noisy(x[5:6], seed=7)[0]
        sql, params = _filters((), None, None, None, ['b'])
        code = m._projection.codes(q[None])[0]
        # pgvector filters after its HNSW scan: the raw shortlist of b's rows comes back short
        rows, full = m._shortlist(q, code, 10, 100, sql, params, 400)
        assert not full and len(rows) < 100
        found = m.search(q, 10, robots=['b'])
        exact = np.array(ids_b)[np.argsort(-(x[1960:] @ q))[:10]]
        assert [r.id for r in found] == exact.tolist()
        assert all(r.robot == 'b' for r in found)
        # a session filter that passes 40 rows: all of them, when 40 are asked for
        one = m.search(q, 40, session=m.record(ids_b[0]).session)
        assert sorted(r.id for r in one) == ids_b


def test_top1_agrees_with_exact_search(fleet_uri) -> None:
    x, ids_a, ids_b = _two_robots(fleet_uri, 900, 100)
    keys = np.array(ids_a + ids_b)
    with PostgresMap.open(fleet_uri, DIM, robot='a', session=False) as m:
        assert m.refit_projection() == 1000  # the fleet PCA, fitted on the stored rows
        queries = noisy(x[::10], seed=9)
        exact = keys[np.argmax(queries @ x.T, axis=1)]
        scanned = [m.search(q, 1)[0].id for q in queries]  # small map: exact code scan
        m.exact_codes_below = 0
        graph = [m.search(q, 1)[0].id for q in queries]  # the HNSW graph, as at scale
    assert np.mean(scanned == exact) == 1.0
    assert np.mean(graph == exact) >= 0.99


def _graph_notices(m: PostgresMap, build: Callable[[], object]) -> list[str]:
    """pgvector's NOTICEs while ``build`` runs, with maintenance_work_mem at 1 MB before it."""
    notes: list[str] = []
    m._conn.add_notice_handler(lambda d: notes.append(str(d.message_primary)))
    m._conn.execute("SET maintenance_work_mem = '1MB'")
    m._conn.execute('DROP INDEX IF EXISTS keyframes_code')
    build()
    return [n for n in notes if 'maintenance_work_mem' in n]


def test_graph_builds_get_the_memory_their_graph_needs(fleet_uri) -> None:
    x, ids_a, ids_b = _two_robots(fleet_uri, 600, 300)
    with PostgresMap.open(fleet_uri, DIM, robot='a', session=False) as m:
        # 900 codes outgrow 1 MB: pgvector says so when the build keeps the session's setting
        assert _graph_notices(m, lambda: m._conn.execute(INDEX_SQL))
        # the map's own builds size the setting to the graph, and put the session's back after
        assert _graph_notices(m, m._build_code_indexes) == []
        assert m._conn.execute("SELECT current_setting('maintenance_work_mem')").fetchone() \
            == ('1MB',)
        m.robot_index_min_rows = 200
        m._conn.execute("SELECT set_config('max_parallel_maintenance_workers', '0', false)")
        assert m.build_robot_indexes(concurrently=True) == ['b']
        assert m._conn.execute("SELECT current_setting('max_parallel_maintenance_workers')"
                               ).fetchone() == ('0',)
        assert m._graphs(['b']) == (True, ('b',)) and m.verify() == []


def test_graph_build_memory_is_capped_and_never_lowered() -> None:
    mb = 1 << 20
    def size(settings: list[str]) -> int:  # bytes of the maintenance_work_mem statement
        return 1024 * int(settings[0].split("'")[1].removesuffix('kB'))
    want = size(graph_build_settings(1_000_000, 0, ram=64 << 30))
    assert want >= 1_000_000 * GRAPH_BYTES_PER_ROW  # 1M rows in memory on a 64 GB machine
    assert size(graph_build_settings(1_000_000, 0, ram=4 << 30)) == 1 << 30  # a quarter of 4 GB
    assert size(graph_build_settings(10**9, 0, ram=1 << 40)) == GRAPH_MEMORY_MAX
    assert size(graph_build_settings(100, 512 * mb, ram=64 << 30)) == 512 * mb  # not lowered
    assert size(graph_build_settings(0, 0, ram=0)) == mb  # the server's smallest
    assert graph_build_settings(10, workers=0)[1] == 'SET max_parallel_maintenance_workers = 0'


def _exact_ids(x: np.ndarray, ids: list[int], q: np.ndarray, k: int) -> list[int]:
    return np.array(ids)[np.argsort(-(x @ q))[:k]].tolist()


def test_a_robot_filter_walks_the_robots_own_graph(fleet_uri) -> None:
    x, ids_a, ids_b = _two_robots(fleet_uri, 1000, 400)  # robot b: 29 % of the rows
    xb = x[1000:]
    with PostgresMap.open(fleet_uri, DIM, robot='b', session=False) as m:
        assert m.build_robot_indexes() == []  # 400 rows: the exact scan is fast enough
        m.robot_index_min_rows = 300
        assert m.build_robot_indexes() == ['b']  # a, 71 % of the map, keeps the fleet graph
        assert m.stats()['index']['robot_indexes'] == ['b']
        name = robot_index_name('b')
        queries = noisy(x[1000::40], seed=11)
        # the planner proves the partial index's predicate from the query's robot filter
        sql, params = _filters((), None, None, None, ['b'])
        code = m._projection.codes(queries[0][None])[0]
        with m._conn.transaction():
            m._conn.execute(graph_settings(300, robot_graph=True))
            plan = m._conn.execute('EXPLAIN (FORMAT JSON) ' + shortlist_sql(sql),
                                   shortlist_params(queries[0], code, params, 300, 150, 4),
                                   prepare=False).fetchone()
        assert plan is not None and f'"Index Name": "{name}"' in json.dumps(plan[0])
        # and every search uses it, also past psycopg's and the server's plan-cache thresholds
        before = index_scans(m, name)
        for q in [*queries, *queries]:
            assert [r.id for r in m.search(q, 5, robots=['b'])] == _exact_ids(xb, ids_b, q, 5)
        assert index_scans(m, name) - before >= 2 * len(queries)
        # another filter on top (the robot graph's window is cut only by it) and a large k
        q = queries[3]
        old = [r.id for r in m.search(q, 5, robots=['b'], max_stamp=199.0)]
        assert old == _exact_ids(xb[:200], ids_b[:200], q, 5)
        assert len(m.search(q, 10, robots=['b'])) == 10
        assert sorted(r.id for r in m.search(q, 400, robots=['b'])) == ids_b
        # what a failed concurrent build leaves: an invalid graph, not walked, then rebuilt
        m._conn.execute('UPDATE pg_index SET indisvalid = false WHERE indexrelid = %s::regclass',
                        (name,))
        assert m._graphs(['b']) == (False, ())
        assert any('invalid keyframe indexes' in p for p in m.verify())
        assert m.build_robot_indexes(concurrently=True) == ['b']
        assert m._graphs(['b']) == (True, ('b',)) and m.verify() == []


def test_a_robot_added_after_the_robot_graphs_falls_back_to_exact(fleet_uri) -> None:
    x, ids_a, ids_b = _two_robots(fleet_uri, 1000, 400)
    with PostgresMap.open(fleet_uri, DIM, robot='b', session=False) as m:
        m.robot_index_min_rows = 300
        m.build_robot_indexes()
    extra = descriptors(180, seed=5)
    with PostgresMap.open(fleet_uri, DIM, robot='c') as c:
        ids_c = c.add_many(extra[:150], np.arange(150.0))  # after the build: no graph of its own
    with PostgresMap.open(fleet_uri, DIM, robot='b') as b:
        new_b = b.add_many(extra[150:], np.arange(1000.0, 1030.0))  # into b's graph on insert
    with PostgresMap.open(fleet_uri, DIM, robot='b', session=False) as m:
        m.exact_codes_below = 0  # walk the fleet graph, as a large map does
        assert m._graphs(['c']) == (True, ()) and m._graphs(['b']) == (True, ('b',))
        assert m.stats()['index']['robot_indexes'] == ['b']
        for q in noisy(extra[:150:20], seed=12):
            assert [r.id for r in m.search(q, 5, robots=['c'])] == \
                _exact_ids(extra[:150], ids_c, q, 5)
        xb, every_b = np.concatenate([x[1000:], extra[150:]]), ids_b + new_b
        for q in noisy(extra[150::5], seed=13):
            assert [r.id for r in m.search(q, 5, robots=['b'])] == _exact_ids(xb, every_b, q, 5)


def test_two_writers_get_distinct_server_ids(fleet_uri) -> None:
    x = descriptors(80)
    got: dict[str, list[int]] = {}
    with PostgresMap.open(fleet_uri, DIM, robot='a'):
        pass  # create the map once

    def write(robot: str, rows: np.ndarray) -> None:
        with PostgresMap.open(fleet_uri, DIM, robot=robot) as m:
            got[robot] = [m.add(v, float(i)) for i, v in enumerate(rows)]

    threads = [threading.Thread(target=write, args=('a', x[:40])),
               threading.Thread(target=write, args=('b', x[40:]))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    every = got['a'] + got['b']
    assert len(set(every)) == 80
    with PostgresMap.open(fleet_uri, readonly=True) as m:
        assert m.ids() == sorted(every)
        assert m.stats()['keyframes_per_robot'] == {'a': 40, 'b': 40}


def test_robot_b_finds_robot_a_keyframes_and_recency_stays_within_b(fleet_uri) -> None:
    x = descriptors(30)
    with PostgresMap.open(fleet_uri, DIM, robot='a') as a:
        ids_a = a.add_many(x[:20], np.arange(20.0))
    with PostgresMap.open(fleet_uri, DIM, robot='b') as b:
        own = b.add(x[25], 100.0)
        # b's clock is at 100 s: a's keyframes have stamps near it, b's own one is too recent
        selector = CandidateSelector(SelectorConfig(min_score=0.0, top_k=3, exclude_recent_s=1e6),
                                     session=b.session, robot=b.robot)
        found = selector.query(b, noisy(x[5:6])[0], 100.5)
        assert found and found[0].match_id == ids_a[5]
        assert all(c.match_id != own for c in found)
        best = found[0]
        assert (best.match_robot, best.query_robot, best.query_session) == ('a', 'b', b.session)
        assert best.cross_robot and best.match_session != b.session
        assert b.attachment(ids_a[5], 'features') is None  # readable: a's rows, from b


def test_unreachable_server_and_wrong_uri_are_one_line_errors(tmp_path) -> None:
    with pytest.raises(MapError, match='is the server running') as err:
        open_map(f'postgresql://postgres@/fleet?host={tmp_path}')
    assert '\n' not in str(err.value)
    with pytest.raises(MapError, match='invalid fleet map URI'):
        open_map('postgresql://postgres@/fleet?nosuchoption=1')
    with pytest.raises(MapError, match='neither a directory nor'):
        open_map('http://example.org/map')


def test_schema_is_versioned_and_a_newer_one_refused(fleet_uri) -> None:
    with PostgresMap.open(fleet_uri, DIM, robot='a') as m:
        rows = m._conn.execute('SELECT version FROM schema_version ORDER BY version').fetchall()
        assert [r[0] for r in rows] == list(range(1, SCHEMA_VERSION + 1))
    with PostgresMap.open(fleet_uri, DIM, robot='a') as m:  # reopening applies nothing twice
        assert len(m._conn.execute('SELECT * FROM schema_version').fetchall()) == SCHEMA_VERSION
        m._conn.execute('INSERT INTO schema_version (version) VALUES (%s)',
                        (SCHEMA_VERSION + 1,))
    with pytest.raises(MapCorruptError, match='upgrade dad_ros'):
        PostgresMap.open(fleet_uri, DIM, robot='a')


def test_server_refuses_a_second_start_and_reports_its_pid(fleet_server) -> None:
    pid = fleet_server.pid()
    assert pid is not None
    assert int((fleet_server.data / 'postmaster.pid').read_text().split()[0]) == pid
    with pytest.raises(MapError, match=f'already running \\(pid {pid}\\)'):
        fleet_server.start()


def test_map_tools_take_a_uri(fleet_uri, tmp_path, capsys) -> None:
    x = descriptors(20)
    with open_map(tmp_path / 'local', DIM) as local:
        local.add_many(x, np.arange(20.0))
        local.export(tmp_path / 'all.npz')
    with PostgresMap.open(fleet_uri, DIM, robot='a', session=False):
        pass
    assert main(['map', 'import', fleet_uri, str(tmp_path / 'all.npz'), '--robot', 'a']) == 0
    assert main(['map', 'compact', fleet_uri]) == 0
    assert 'recoded 20 keyframes' in capsys.readouterr().out
    assert main(['map', 'compact', fleet_uri, '--robot-indexes']) == 0
    assert 'robots with their own index' in capsys.readouterr().out  # 20 rows: none needs one
    assert main(['map', 'compact', str(tmp_path / 'local'), '--robot-indexes']) == 2
    assert 'give a postgresql:// URI' in capsys.readouterr().err
    assert main(['map', 'info', fleet_uri]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info['count'] == 20 and info['keyframes_per_robot'] == {'a': 20}
    assert info['index']['projection_version'] == 2


def test_server_commands_name_the_cure(tmp_path, capsys) -> None:
    assert main(['map', 'server', 'stop', str(tmp_path)]) == 0
    assert 'no server running' in capsys.readouterr().out
    assert main(['map', 'server', 'start', str(tmp_path)]) == 2
    assert 'dad_ros map server init' in capsys.readouterr().err
