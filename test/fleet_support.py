"""The real PostgreSQL + pgvector server the fleet map tests share (no mock database).

One server per test session, in a private directory under /tmp (the unprivileged server user
must reach it), Unix socket only, stopped by pid at the end; each test gets a fresh database.
"""

from __future__ import annotations

import itertools
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from dad_ros.mapping.server import PgServer

if TYPE_CHECKING:
    from dad_ros.mapping.postgres import PostgresMap

_NAMES = itertools.count()


@pytest.fixture(scope='session')
def fleet_server() -> Iterator[PgServer]:
    """Start the bundled PostgreSQL once for the session (skipped where pgserver is absent)."""
    pytest.importorskip('pgserver', reason='the fleet map tests need pgserver (make install)')
    pytest.importorskip('psycopg', reason='the fleet map tests need psycopg (make install)')
    root = Path(tempfile.mkdtemp(prefix='dad_ros_pg_'))
    server = PgServer(root)  # init gives the directory to the server user
    try:
        server.init()
        server.start()
        _make_template(server)
        yield server
    finally:
        server.stop(immediate=True)  # a throw-away server: no shutdown checkpoint
        # Deleting a cluster's thousands of files takes seconds on a busy disk: in the
        # background, so the suite does not wait for it.
        subprocess.Popen(['rm', '-rf', str(root)], start_new_session=True)


TEMPLATE = 'fleet_template'


def _make_template(server: PgServer) -> None:
    """A database with every migration applied and no map yet, copied for each test.

    Migrating once instead of per test saves seconds of fsync'd DDL each time; the migrations
    themselves are exercised by building this template (and test_map_fleet's schema test).
    """
    import psycopg

    from dad_ros.mapping.schema import migrate

    with psycopg.connect(server.uri('postgres'), autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE {TEMPLATE}')
    with psycopg.connect(server.uri(TEMPLATE), autocommit=True) as conn:
        migrate(conn, server.uri(TEMPLATE))


def new_database(server: PgServer) -> str:
    """A fresh fleet database on ``server`` (migrated, no map yet); its superuser URI."""
    import psycopg

    name = f'fleet_test_{next(_NAMES)}'
    with psycopg.connect(server.uri('postgres'), autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE {name} TEMPLATE {TEMPLATE}')
    return server.uri(name)


@pytest.fixture
def fleet_uri(fleet_server: PgServer) -> str:
    """The URI of a fresh fleet map database for one test."""
    return new_database(fleet_server)


def as_role(uri: str, role: str) -> str:
    """The same database URI, connecting as ``role``."""
    return uri.replace('postgresql://postgres@', f'postgresql://{role}@', 1)


def index_scans(fleet: PostgresMap, name: str) -> int:
    """How often the server has scanned index ``name`` (this backend's counts flushed first)."""
    fleet._conn.execute('SELECT pg_stat_force_next_flush()')
    row = fleet._conn.execute('SELECT idx_scan FROM pg_stat_user_indexes WHERE indexrelname = '
                              '%s', (name,)).fetchone()
    assert row is not None
    return int(row[0])
