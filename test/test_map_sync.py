"""`dad_ros map sync`: idempotent, resumable upload of an embedded map; the others' codes back."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from test_map_helpers import DIM, descriptors

from dad_ros.cli import main
from dad_ros.mapping import DescriptorMap
from dad_ros.mapping.errors import MapMismatchError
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


def test_a_recreated_embedded_map_is_refused_not_skipped(tmp_path, fleet_uri, capsys) -> None:
    """A deleted map made anew counts from id 1: resuming at id 30 would lose its keyframes."""
    local = tmp_path / 'robot_a'
    _local(local, descriptors(30))
    sync_map(local, fleet_uri, 'a')
    shutil.rmtree(local)
    fresh = _local(local, descriptors(5, seed=8), start=1000.0)
    assert fresh == [1, 2, 3, 4, 5]
    assert main(['map', 'sync', str(local), fleet_uri, '--robot', 'a']) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "keyframes of robot 'a' up to local id 30 from another embedded map" in err
    assert 'keyframe 5 is stamped 1004.000000 here and 4.000000 there' in err
    assert 'as a new robot name' in err
    assert [r[0] for r in _fleet_rows(fleet_uri, 'a')] == list(range(1, 31))  # kept
    with DescriptorMap.open_readonly(local) as src:
        assert src.ids() == fresh  # and nothing local was touched
    assert sync_map(local, fleet_uri, 'a2').uploaded == 5
    assert [r[0] for r in _fleet_rows(fleet_uri, 'a2')] == fresh


def test_a_map_sharing_no_keyframe_with_the_fleet_rows_is_refused(tmp_path, fleet_uri) -> None:
    local = tmp_path / 'robot_a'
    _local(local, descriptors(20))
    sync_map(local, fleet_uri, 'a')
    with PostgresMap.open(fleet_uri, DIM, robot='a', session=False) as fleet:
        fleet.remove(fleet.ids()[:12])  # the fleet lost local ids 1..12 of the old map
    shutil.rmtree(local)
    _local(local, descriptors(6, seed=9))  # same stamps 0..5, ids 1..6: none in the fleet
    with pytest.raises(MapMismatchError, match=r'none of its keyframes 1\.\.6 is there'):
        sync_map(local, fleet_uri, 'a')


def test_the_same_map_resumes_after_local_and_fleet_removals(tmp_path, fleet_uri) -> None:
    """Its own rows still match: removing keyframes on either side is no new map."""
    local = tmp_path / 'robot_a'
    _local(local, descriptors(20))
    sync_map(local, fleet_uri, 'a')
    with DescriptorMap.open(local) as m:
        m.remove([20, 19, 3])  # the newest local keyframes, the mark's own row among them
    with PostgresMap.open(fleet_uri, DIM, robot='a', session=False) as fleet:
        fleet.remove(fleet.ids()[15:17])  # local ids 16, 17
    _local(local, descriptors(4, seed=5), start=50.0)
    report = sync_map(local, fleet_uri, 'a')
    assert (report.uploaded, report.already) == (4, 0)
    assert [r[0] for r in _fleet_rows(fleet_uri, 'a')] == [
        *range(1, 16), 18, 19, 20, 21, 22, 23, 24]
