"""`dad_ros map sync`: idempotent, resumable upload of an embedded map; the others' codes back."""

from __future__ import annotations

import json

import numpy as np
from test_map_helpers import DIM, descriptors

from dad_ros.cli import main
from dad_ros.mapping import DescriptorMap
from dad_ros.mapping.postgres import FleetKeyframe, PostgresMap
from dad_ros.mapping.sync import cache_path, sync_map


def _local(path, x, start=0.0, fingerprint='m1'):
    with DescriptorMap.open(path, dim=DIM, fingerprint=fingerprint) as m:
        return m.add_many(x, np.arange(len(x)) + start,
                          attachments=[{'features': bytes([i % 256]) * 1000}
                                       for i in range(len(x))])


def _fleet_rows(uri, robot):
    with PostgresMap.open(uri, readonly=True) as fleet:
        return fleet._conn.execute('SELECT local_id, session FROM keyframes WHERE robot = %s '
                                   'ORDER BY local_id', (robot,)).fetchall()


def test_sync_twice_uploads_each_keyframe_once(tmp_path, fleet_uri, capsys) -> None:
    local = tmp_path / 'robot_a'
    first = _local(local, descriptors(30))
    assert main(['map', 'sync', str(local), fleet_uri, '--robot', 'a']) == 0
    assert json.loads(capsys.readouterr().out)['uploaded'] == 30
    assert main(['map', 'sync', str(local), fleet_uri, '--robot', 'a']) == 0
    assert json.loads(capsys.readouterr().out)['uploaded'] == 0
    rows = _fleet_rows(fleet_uri, 'a')
    assert [r[0] for r in rows] == first
    with PostgresMap.open(fleet_uri, readonly=True) as fleet, \
            DescriptorMap.open_readonly(local) as src:
        key = fleet.ids()[7]
        assert fleet.attachment(key, 'features') == src.attachment(first[7], 'features')
        assert np.array_equal(fleet.descriptor(key), src.descriptor(first[7]))


def test_interrupted_sync_resumes_without_duplicates(tmp_path, fleet_uri) -> None:
    local = tmp_path / 'robot_a'
    _local(local, descriptors(20))
    assert sync_map(local, fleet_uri, 'a', batch=4, limit=9).uploaded == 9  # link lost
    _local(local, descriptors(10, seed=4), start=100.0)  # the robot kept mapping (session 2)
    report = sync_map(local, fleet_uri, 'a', batch=4)
    assert (report.uploaded, report.already) == (21, 0)
    rows = _fleet_rows(fleet_uri, 'a')
    assert [r[0] for r in rows] == list(range(1, 31))
    assert len({r[1] for r in rows}) == 2  # the two local sessions stay two fleet sessions


def test_replayed_batch_is_skipped_by_the_unique_key(tmp_path, fleet_uri) -> None:
    local = tmp_path / 'robot_a'
    _local(local, descriptors(5))
    sync_map(local, fleet_uri, 'a')
    with PostgresMap.open(fleet_uri, DIM, robot='a', session=False) as fleet:
        session = fleet.new_session(local_session=1)
        again = [FleetKeyframe(descriptors(5)[i], float(i), session, local_id=i + 1)
                 for i in range(5)]
        assert fleet.insert(again) == [None] * 5  # ON CONFLICT (robot, local_id) DO NOTHING
        assert len(fleet) == 5


def test_sync_downloads_the_other_robots_codes(tmp_path, fleet_uri) -> None:
    _local(tmp_path / 'robot_a', descriptors(12))
    _local(tmp_path / 'robot_b', descriptors(7, seed=2))
    sync_map(tmp_path / 'robot_a', fleet_uri, 'a')
    report = sync_map(tmp_path / 'robot_b', fleet_uri, 'b')
    assert report.downloaded == 12 and report.cache == cache_path(tmp_path / 'robot_b')
    cached = np.load(report.cache)
    assert set(cached['robots'].tolist()) == {'a'} and cached['codes'].shape == (12, 128)
    assert cached['stamps'].tolist() == list(np.arange(12.0))
