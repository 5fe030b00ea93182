"""An add that waited for a refit's lock codes its rows with the refitted projection."""

from __future__ import annotations

import threading
import time

import numpy as np
import psycopg
from test_map_helpers import DIM, descriptors

from dad_ros.mapping.postgres import PostgresMap, _projection
from dad_ros.mapping.schema import PROJECTION_LOCK


def test_an_add_blocked_by_a_refit_uses_the_new_projection(fleet_uri) -> None:
    x = descriptors(20, seed=31)
    with PostgresMap.open(fleet_uri, DIM, robot='a') as writer:
        writer.add_many(x[:10], np.arange(10.0))
        old = writer.projection.version
        with psycopg.connect(fleet_uri, autocommit=True) as refit:
            refit.execute('BEGIN')
            refit.execute('SELECT pg_advisory_xact_lock(%s)', (PROJECTION_LOCK,))
            flipped = np.ascontiguousarray(writer.projection.components[::-1]).astype('<f4')
            refit.execute('UPDATE maps SET projection_version = %s, components = %s',
                          (old + 1, flipped.tobytes()))
            got: list[int] = []
            add = threading.Thread(target=lambda: got.append(writer.add(x[10], 10.0)))
            add.start()
            time.sleep(0.5)  # the add waits for the lock, its version read already taken
            refit.execute('COMMIT')
            add.join(timeout=30)
        assert got and writer.projection.version == old + 1
        row = writer._conn.execute('SELECT code FROM keyframes WHERE id = %s', (got[0],),
                                   binary=True).fetchone()
        assert row is not None
        fresh = _projection(writer._conn).codes(x[10:11])[0]
        np.testing.assert_allclose(row[0], fresh, atol=1e-6)
        assert len(writer) == 11  # the stale try was rolled back, not kept beside
