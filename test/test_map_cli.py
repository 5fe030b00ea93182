"""`dad_ros map` tools: output and exit codes."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_map_helpers import DIM, approx_options, descriptors

from dad_ros.cli import main
from dad_ros.mapping import DescriptorMap
from dad_ros.mapping.index import INDEX_NAME
from dad_ros.mapping.store import DB_NAME


@pytest.fixture
def built(tmp_path):
    path = tmp_path / 'map'
    x = descriptors(60)
    with DescriptorMap.open(path, dim=DIM, fingerprint={'base': 'abc'},
                            options=approx_options(threshold=20)) as m:
        m.add_many(x[:30], np.arange(30.0))
    with DescriptorMap.open(path, dim=DIM) as m:
        m.add_many(x[30:], np.arange(30.0))
    return path


def test_info_prints_json(built, capsys) -> None:
    assert main(['map', 'info', str(built)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info['count'] == 60 and info['sessions'] == 2 and info['dim'] == DIM
    assert info['fingerprint'] == {'base': 'abc'}
    assert info['index']['kind'] == 'hnsw' and info['index']['in_sync'] is True
    assert info['disk_bytes'] >= 60 * DIM * 4


def test_verify_ok_then_problem_then_compact_repairs(built, capsys) -> None:
    assert main(['map', 'verify', str(built)]) == 0
    assert json.loads(capsys.readouterr().out)['ok'] is True
    # A stale index (from before the second session) is a problem verify reports.
    with DescriptorMap.open(built, dim=DIM) as m:
        m.remove([1])
    index = built / INDEX_NAME
    saved = index.read_bytes()
    with DescriptorMap.open(built, dim=DIM) as m:
        m.add(descriptors(1, seed=5)[0], 99.0)
    index.write_bytes(saved)
    with DescriptorMap.open(built, dim=DIM, options=approx_options(threshold=20)) as m:
        m.remove([2])
    index.write_bytes(saved)
    assert main(['map', 'verify', str(built)]) == 1
    captured = capsys.readouterr()
    assert 'stale' in captured.err and json.loads(captured.out)['ok'] is False
    assert main(['map', 'compact', str(built)]) == 0
    assert 'rebuilt the hnsw index of 59 keyframes' in capsys.readouterr().out
    assert main(['map', 'verify', str(built)]) == 0


def test_verify_corrupt_database_exits_2_with_one_line(built, capsys) -> None:
    (built / DB_NAME).write_bytes(b'junk' * 50)
    for suffix in ('-wal', '-shm'):
        (built / (DB_NAME + suffix)).unlink(missing_ok=True)
    assert main(['map', 'verify', str(built)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(built / DB_NAME) in err


def test_export_writes_npz(built, tmp_path, capsys) -> None:
    out = tmp_path / 'export.npz'
    assert main(['map', 'export', str(built), str(out)]) == 0
    assert 'wrote 60 keyframes' in capsys.readouterr().out
    data = np.load(out)
    assert data['descriptors'].shape == (60, DIM) and data['sessions'].tolist()[-1] == 2


def test_compact_can_switch_to_exact(built, capsys) -> None:
    assert main(['map', 'compact', str(built), '--approximate-above', '0']) == 0
    assert 'exact' in capsys.readouterr().out
    assert not (built / INDEX_NAME).exists()
    assert main(['map', 'info', str(built)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info['index']['kind'] == 'exact' and info['sessions'] == 2  # compact adds none


def test_missing_map_is_an_error(tmp_path, capsys) -> None:
    assert main(['map', 'info', str(tmp_path / 'nope')]) == 2
    assert 'no map at' in capsys.readouterr().err


def test_help_lists_actions(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(['map', '--help'])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for action in ('info', 'verify', 'export', 'compact'):
        assert action in out
