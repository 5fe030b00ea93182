"""The map's durability settings, read back from SQLite: WAL journal, synchronous FULL/NORMAL.

A map that silently stopped syncing (or left WAL mode) would pass every functional test, so
these read the settings from the database itself rather than from the options passed in.
"""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from dad_ros.mapping import DescriptorMap, MapOptions
from dad_ros.mapping.store import DB_NAME, KeyframeStore

DIM = 8


def _add_one(m: DescriptorMap) -> None:
    m.add(np.arange(1, DIM + 1, dtype=np.float32), 0.0)


def _journal_mode_on_disk(path) -> str:
    """The journal mode a fresh, independent connection finds in the file (WAL persists)."""
    db = sqlite3.connect(f'file:{path / DB_NAME}?mode=ro', uri=True)
    try:
        return str(db.execute('PRAGMA journal_mode').fetchone()[0]).lower()
    finally:
        db.close()


def test_a_writable_map_runs_in_wal_mode_with_full_sync_by_default(tmp_path) -> None:
    with DescriptorMap.open(tmp_path / 'map', dim=DIM) as m:
        _add_one(m)
        assert m.durability() == ('wal', 'full')
        assert (tmp_path / 'map' / f'{DB_NAME}-wal').exists()  # commits go to the WAL
    assert _journal_mode_on_disk(tmp_path / 'map') == 'wal'


@pytest.mark.parametrize('mode', ['full', 'normal'])
def test_the_sync_option_is_the_level_sqlite_runs_with_on_every_open(tmp_path, mode) -> None:
    path = tmp_path / 'map'
    for _ in range(2):  # creating the map and reopening it: the pragma is per connection
        with DescriptorMap.open(path, dim=DIM, options=MapOptions(synchronous=mode)) as m:
            _add_one(m)
            assert m.durability() == ('wal', mode)
    # the option is not stored: a default open is FULL again
    with DescriptorMap.open(path, dim=DIM) as m:
        assert m.durability() == ('wal', 'full')


def test_read_only_and_rebuild_opens_keep_the_wal_journal(tmp_path) -> None:
    path = tmp_path / 'map'
    with DescriptorMap.open(path, dim=DIM, options=MapOptions(synchronous='normal')) as m:
        _add_one(m)
    with DescriptorMap.open_readonly(path) as m:
        assert m.durability()[0] == 'wal'
    with DescriptorMap.rebuild(path) as m:
        assert m.durability() == ('wal', 'full')
    assert _journal_mode_on_disk(path) == 'wal'


def test_the_store_reads_the_levels_back_from_its_own_connection(tmp_path) -> None:
    db = tmp_path / DB_NAME
    store = KeyframeStore(db, DIM, synchronous='normal', create=True)
    try:
        assert store.durability() == ('wal', 'normal')
        # what SQLite itself reports on that connection (1 = NORMAL), not a remembered value
        assert store._db.execute('PRAGMA synchronous').fetchone()[0] == 1
    finally:
        store.close()
    store = KeyframeStore(db, DIM)
    try:
        assert store.durability() == ('wal', 'full')
        assert store._db.execute('PRAGMA synchronous').fetchone()[0] == 2
    finally:
        store.close()
