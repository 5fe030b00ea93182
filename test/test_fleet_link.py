"""The node's fleet sync thread against the real server: upload, offline codes, a lost link.

No mock database: `fleet_server` is the bundled PostgreSQL; the disconnection test kills its
postmaster and backends by pid and starts it again (crash recovery), as the durability tests do.
"""

from __future__ import annotations

import shutil
import time

import numpy as np
import pytest
from node_support import wait_for
from test_map_helpers import DIM, descriptors, noisy

from dad_ros.mapping import DescriptorMap
from dad_ros.mapping.fleet_link import FleetLink, load_codes
from dad_ros.mapping.postgres import PostgresMap
from dad_ros.mapping.sync import cache_path, sync_map

#: Generous: the shared 2-core machine may stall a thread for seconds; no test waits this long
#: unless something is broken.
TIMEOUT = 60.0


def _rows_per_local_id(uri: str, robot: str) -> dict[int, int]:
    with PostgresMap.open(uri, readonly=True) as fleet:
        rows = fleet._conn.execute('SELECT local_id, count(*) FROM keyframes WHERE robot = %s '
                                   'GROUP BY local_id', (robot,)).fetchall()
    return {int(r[0]): int(r[1]) for r in rows}


def _robot_a(tmp_path, uri, x) -> list[int]:
    """Another robot's embedded map, synced up: its keyframes are in the fleet."""
    with DescriptorMap.open(tmp_path / 'a', dim=DIM, fingerprint='m1') as a:
        ids = a.add_many(x, np.arange(len(x)) + 100.0, poses=[[i, 0, 0, 0, 0, 0, 1]
                                                                for i in range(len(x))])
    sync_map(tmp_path / 'a', uri, 'a', download=False)
    return ids


def test_link_uploads_and_finds_other_robots_offline(tmp_path, fleet_uri) -> None:
    x = descriptors(40)
    a_ids = _robot_a(tmp_path, fleet_uri, x[:20])
    with DescriptorMap.open(tmp_path / 'b', dim=DIM, fingerprint='m1') as b:
        b.add_many(x[20:30], np.arange(10.0))
        link = FleetLink(b, fleet_uri, 'b', period=0.1)
        assert link.state().link == 'not tried yet' and link.state().backlog == -1
        link.start()
        try:
            assert wait_for(lambda: link.state().backlog == 0 and link.codes is not None
                            and len(link.codes) == 20, TIMEOUT)
            state = link.state()
            assert state.connected and state.link == 'connected' and state.uploaded == 10
            assert state.session >= 0
            last = b.add(x[30], 11.0)
            link.notify()
            assert wait_for(lambda: link.state().uploaded == 11, TIMEOUT)
            codes = link.codes
        finally:
            link.stop()
        # a revisit of robot a's 7th place: found from the codes alone, both ends named
        found = codes.search(noisy(x[7:8])[0], k=3, min_score=0.5, query_id=99,
                             query_stamp=12.0, query_robot='b', query_session=state.session)
        assert found and found[0].match_id == a_ids[7] and found[0].cross_robot
        assert (found[0].match_robot, found[0].query_robot, found[0].query_id) == ('a', 'b', 99)
        assert found[0].match_stamp == 107.0 and found[0].match_pose is not None
        assert found[0].match_pose.position[0] == pytest.approx(7.0)
        assert [c.rank for c in found] == list(range(1, len(found) + 1))
    assert set(_rows_per_local_id(fleet_uri, 'b').values()) == {1}
    # the codes survive a restart without a link (offline first), with the upload mark
    saved, mark = load_codes(cache_path(tmp_path / 'b'))
    assert saved is not None and len(saved) == 20 and mark == last


def test_lost_link_queues_keyframes_and_uploads_each_once(tmp_path, fleet_server,
                                                          fleet_uri) -> None:
    x = descriptors(60, seed=3)
    with DescriptorMap.open(tmp_path / 'b', dim=DIM, fingerprint='m1') as b:
        link = FleetLink(b, fleet_uri, 'b', period=0.1)
        link.start()
        try:
            b.add_many(x[:10], np.arange(10.0))
            link.notify()
            assert wait_for(lambda: link.state().uploaded == 10, TIMEOUT)
            killed = fleet_server.kill()  # postmaster and backends, by pid
            assert killed
            before = time.time()
            for i in range(10, 40):  # the robot keeps mapping; every add returns locally
                b.add(x[i], float(i))
                link.notify()
            assert wait_for(lambda: not link.state().connected, TIMEOUT)
            down = link.state()
            assert down.link.startswith('unreachable since ') and down.error
            assert down.since is not None and down.since >= before - 1
            assert down.backlog == 30 and down.uploaded == 10
            time.sleep(0.5)  # a few failed retries: none may upload anything twice later
            b.add_many(x[40:50], np.arange(40.0, 50.0))
            assert link.state().backlog == 40
        finally:
            fleet_server.start()  # crash recovery; the link reconnects by itself
        try:
            assert wait_for(lambda: link.state().backlog == 0, TIMEOUT)
            up = link.state()
            assert up.connected and up.uploaded == 50 and up.error == ''
        finally:
            link.stop()
        local_ids = b.ids()
    counts = _rows_per_local_id(fleet_uri, 'b')
    assert sorted(counts) == local_ids and set(counts.values()) == {1}


@pytest.mark.parametrize(('values', 'problem'), [
    ({'fleet_uri': '/srv/fleet'}, 'fleet_uri.*postgresql://'),
    ({'fleet_uri': 'postgresql:///fleet'}, 'fleet_robot is empty'),
    ({'fleet_uri': 'postgresql:///fleet', 'fleet_robot': 'b',
      'map_path': 'postgresql:///fleet'}, 'map_path is a fleet map URI'),
])
def test_fleet_sync_settings_that_cannot_work_are_refused(values, problem) -> None:
    from dad_ros.errors import ConfigError
    from dad_ros.pipeline.node_config import NodeConfig

    with pytest.raises(ConfigError, match=problem):
        NodeConfig(**values)
    assert NodeConfig(fleet_uri='postgresql:///fleet', fleet_robot='b').fleet_robot == 'b'


def test_a_link_that_never_reaches_the_server_says_so(tmp_path) -> None:
    with DescriptorMap.open(tmp_path / 'b', dim=DIM, fingerprint='m1') as b:
        b.add_many(descriptors(3), np.arange(3.0))
        cache_path(tmp_path / 'b').write_bytes(b'not an npz')  # damaged: ignored, not fatal
        link = FleetLink(b, f'postgresql://postgres@/fleet?host={tmp_path}/nosocket', 'b',
                         period=0.05)
        assert link.codes is None
        link.start()
        try:
            assert wait_for(lambda: link.state().since is not None, TIMEOUT)
            state = link.state()
            assert state.link.startswith('unreachable since ') and 'cannot reach' in state.error
            assert state.backlog == -1 and state.uploaded == 0  # the fleet never answered
        finally:
            link.stop()
    with pytest.raises(ValueError, match='robot name'):
        FleetLink(b, 'postgresql:///fleet', '')


def test_a_lower_id_committed_later_is_still_downloaded(tmp_path, fleet_uri) -> None:
    """Ids are taken at insert, visible at commit: a slow writer's row appears below the top."""
    x = descriptors(4, seed=5)
    with DescriptorMap.open(tmp_path / 'b', dim=DIM, fingerprint='m1') as b, \
            PostgresMap.open(fleet_uri, DIM, 'm1', robot='a') as a, \
            PostgresMap.open(fleet_uri, DIM, 'm1', robot='c') as c:
        link = FleetLink(b, fleet_uri, 'b', period=0.05)
        link.start()
        try:
            # connected first: a writable open takes the projection lock an insert holds
            assert wait_for(lambda: link.codes is not None, TIMEOUT)
            with a._conn.transaction():  # robot a's add stays uncommitted for a while
                low = a.add(x[0], 1.0)
                high = c.add(x[1], 2.0)
                assert high > low
                assert wait_for(lambda: link.codes is not None
                                and list(link.codes.rows['ids']) == [high], TIMEOUT)
            assert wait_for(lambda: list(link.codes.rows['ids']) == [low, high], TIMEOUT)
        finally:
            link.stop()


def test_a_recreated_map_is_refused_on_diagnostics_and_keeps_mapping(tmp_path, fleet_uri) -> None:
    """The link says why it does not upload; the new map's keyframes stay local, none lost."""
    x = descriptors(12)
    with DescriptorMap.open(tmp_path / 'b', dim=DIM, fingerprint='m1') as old:
        old.add_many(x[:8], np.arange(8.0))
    sync_map(tmp_path / 'b', fleet_uri, 'b', download=False)
    shutil.rmtree(tmp_path / 'b')
    with DescriptorMap.open(tmp_path / 'b', dim=DIM, fingerprint='m1') as b:
        b.add_many(x[8:], np.arange(4.0) + 50.0)
        link = FleetLink(b, fleet_uri, 'b', period=0.05)
        link.start()
        try:
            assert wait_for(lambda: 'another embedded map' in link.state().error, TIMEOUT)
            state = link.state()
            assert not state.connected and state.error.startswith('refused: fleet map ')
            assert state.uploaded == 0
            b.add(x[0], 60.0)  # mapping goes on locally
        finally:
            link.stop()
        assert len(b) == 5
    assert _rows_per_local_id(fleet_uri, 'b') == dict.fromkeys(range(1, 9), 1)
