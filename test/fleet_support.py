"""The real PostgreSQL + pgvector server the fleet map tests share (no mock database).

One server per test session, in a private directory under /tmp (the unprivileged server user
must reach it), Unix socket only, stopped by pid at the end; each test gets a fresh database.
"""

from __future__ import annotations

import itertools
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from dad_ros.mapping.server import PgServer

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
        yield server
    finally:
        server.stop(immediate=True)  # a throw-away server: no shutdown checkpoint
        shutil.rmtree(root, ignore_errors=True)


def new_database(server: PgServer) -> str:
    """A fresh, empty database on ``server``; its superuser URI."""
    import psycopg

    name = f'fleet_test_{next(_NAMES)}'
    with psycopg.connect(server.uri('postgres'), autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE {name}')
    return server.uri(name)


@pytest.fixture
def fleet_uri(fleet_server: PgServer) -> str:
    """The URI of a fresh fleet map database for one test."""
    return new_database(fleet_server)


def as_role(uri: str, role: str) -> str:
    """The same database URI, connecting as ``role``."""
    return uri.replace('postgresql://postgres@', f'postgresql://{role}@', 1)
