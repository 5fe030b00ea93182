"""Row-level security: a robot role reads only its team's rows and writes only as itself."""

from __future__ import annotations

import numpy as np
import pytest
from fleet_support import as_role, index_scans
from test_map_helpers import DIM, descriptors, noisy

from dad_ros.cli import main
from dad_ros.mapping import MapError
from dad_ros.mapping.postgres import PostgresMap, robot_index_name


@pytest.fixture
def fleet(fleet_uri, capsys) -> str:
    """A map with robots a1, a2 (team T1) and b1 (team T2), each with its own role."""
    with PostgresMap.open(fleet_uri, DIM, robot='operator', session=False):
        pass  # the operator creates the map
    for robot, team in (('a1', 'T1'), ('a2', 'T1'), ('b1', 'T2')):
        assert main(['map', 'grant', fleet_uri, '--robot', robot, '--team', team]) == 0
    assert main(['map', 'grant', fleet_uri, '--robot', 'base', '--team', 'T0', '--role',
                 'base_station', '--operator']) == 0
    assert 'connects as role base_station' in capsys.readouterr().out
    return fleet_uri


def test_a_robot_reads_only_its_team(fleet) -> None:
    x = descriptors(5)
    with PostgresMap.open(as_role(fleet, 'robot_a1'), DIM) as a1:
        assert a1.robot == 'a1'  # the role's robot
        a1.add_many(x[:3], [1.0, 2.0, 3.0], attachments=[{'f': b'a'}] * 3)
    with PostgresMap.open(as_role(fleet, 'robot_b1'), DIM) as b1:
        hidden = b1.add_many(x[3:], [4.0, 5.0], attachments=[{'f': b'b'}] * 2)
        assert len(b1) == 2
    with PostgresMap.open(as_role(fleet, 'robot_a2'), DIM) as a2:
        assert len(a2) == 3 and {r.robot for r in a2.records()} == {'a1'}
        assert all(m.robot == 'a1' for m in a2.search(x[4], 5))
        with pytest.raises(KeyError):
            a2.attachment(hidden[0], 'f')
        assert a2.attachment_names() == ['f'] and len(a2.sessions()) == 2  # a1's and its own
        rows = a2._conn.execute("SELECT count(*) FROM keyframes WHERE robot = 'b1'").fetchone()
        assert rows == (0,)  # team T2's rows do not exist for a T1 role, even in plain SQL
    with PostgresMap.open(as_role(fleet, 'base_station'), readonly=True) as base:
        assert len(base) == 5  # the operator role reads every team


def test_a_robot_cannot_insert_or_delete_as_another(fleet) -> None:
    with PostgresMap.open(as_role(fleet, 'robot_b1'), DIM) as b1:
        b1.add(descriptors(1)[0], 1.0)
    with pytest.raises(MapError, match="refused a session of robot 'b1'"):
        PostgresMap.open(as_role(fleet, 'robot_a1'), DIM, robot='b1')
    with PostgresMap.open(as_role(fleet, 'robot_a1'), DIM) as a1:
        a1._robot = 'b1'  # past the session check: the keyframe insert itself is refused
        with pytest.raises(MapError, match="refused keyframes of robot 'b1'"):
            a1.add(descriptors(1)[0], 2.0)
        a1._robot = 'a1'
        assert a1.reset() == 0  # deletes only its own rows
        raw = a1._conn.execute("DELETE FROM keyframes WHERE robot = 'b1'")
        assert raw.rowcount == 0
    with PostgresMap.open(fleet, readonly=True) as operator:
        assert operator.stats()['keyframes_per_robot'] == {'b1': 1}


def test_an_unregistered_robot_role_is_told_to_run_grant(fleet) -> None:
    with pytest.raises(MapError, match='dad_ros map grant'):
        PostgresMap.open(as_role(fleet, 'robot_a1'), DIM, robot='nobody')


def test_a_robot_role_walks_another_robots_graph(fleet) -> None:
    x = descriptors(700, seed=4)
    for robot, rows in (('a1', x[:400]), ('a2', x[400:])):  # a1 57 % of the map, a2 43 %
        with PostgresMap.open(fleet, DIM, robot=robot) as m, m.index_deferred():
            m.add_many(rows, np.arange(len(rows), dtype=float))
    with PostgresMap.open(fleet, DIM, robot='operator', session=False) as operator:
        operator.robot_index_min_rows = 300
        assert operator.build_robot_indexes() == ['a1', 'a2']
        ids_a1 = [r.id for r in operator.records() if r.robot == 'a1']
    name = robot_index_name('a1')
    with PostgresMap.open(as_role(fleet, 'robot_a2'), DIM, session=False) as a2:
        before = index_scans(a2, name)
        for q in noisy(x[:400:40], seed=6):  # under row-level security, as a robot's node
            exact = np.array(ids_a1)[np.argsort(-(x[:400] @ q))[:5]].tolist()
            assert [r.id for r in a2.search(q, 5, robots=['a1'])] == exact
        assert index_scans(a2, name) - before >= 10


def test_a_robot_role_merges_its_teams_graphs_and_reads_no_other_team(fleet) -> None:
    x = descriptors(1000, seed=8)
    parts = {'a1': x[:400], 'a2': x[400:700], 'b1': x[700:]}  # 40 %, 30 %, 30 %
    for robot, rows in parts.items():
        with PostgresMap.open(fleet, DIM, robot=robot) as m, m.index_deferred():
            m.add_many(rows, np.arange(len(rows), dtype=float))
    with PostgresMap.open(fleet, DIM, robot='operator', session=False) as operator:
        operator.robot_index_min_rows = 250
        assert operator.build_robot_indexes() == ['a1', 'a2', 'b1']
        ids = {r: [k.id for k in operator.records() if k.robot == r] for r in parts}
    team = np.concatenate([parts['a1'], parts['a2']])
    team_ids = np.array(ids['a1'] + ids['a2'])
    with PostgresMap.open(as_role(fleet, 'robot_a2'), DIM, session=False) as a2:
        before = {r: index_scans(a2, robot_index_name(r)) for r in ('a1', 'a2')}
        for q in noisy(x[:700:70], seed=9):  # the team's two graphs, under row-level security
            exact = team_ids[np.argsort(-(team @ q))[:5]].tolist()
            assert [r.id for r in a2.search(q, 5, robots=['a1', 'a2'])] == exact
            mixed = a2.search(q, 5, robots=['a1', 'b1'])  # b1 is team T2's: none of its rows
            own = np.array(ids['a1'])[np.argsort(-(parts['a1'] @ q))[:5]].tolist()
            assert [r.id for r in mixed] == own
        for robot in ('a1', 'a2'):
            assert index_scans(a2, robot_index_name(robot)) - before[robot] >= 10
