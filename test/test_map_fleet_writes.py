"""The fleet map's one-statement add: one round trip, durable, recoded after a refit."""

from __future__ import annotations

import numpy as np
from test_map_helpers import DIM, descriptors

from dad_ros.mapping.postgres import PostgresMap


def test_an_add_is_one_statement_and_recodes_after_a_refit(fleet_uri) -> None:
    x = descriptors(60, seed=31)
    with PostgresMap.open(fleet_uri, DIM, robot='a') as writer:
        writer.add_many(x[:50], np.arange(50.0))
        with PostgresMap.open(fleet_uri, DIM, robot='op', session=False) as operator:
            assert operator.refit_projection() == 50  # the writer still holds version 1
        old = writer.projection.version
        sent: list[str] = []
        execute = writer._conn.execute

        def spy(query, *args, **kwargs):  # noqa: ANN001, ANN202 - records what is sent
            sent.append(str(query))
            return execute(query, *args, **kwargs)

        writer._conn.execute = spy  # type: ignore[method-assign]
        key = writer.add(x[50], 50.0, pose=(1, 2, 3, 0, 0, 0, 1), attachments={'f': b'xyz'})
        writer._conn.execute = execute  # type: ignore[method-assign]
        # the stale version inserted nothing: the projection was reloaded and the add resent
        assert writer.projection.version == old + 1
        # one statement per try (no lock or version query before it), the projection between
        assert [q.split()[:2] for q in sent] == [['WITH', 'v'], ['SELECT', 'projection_version,'],
                                                 ['WITH', 'v']]
        row = writer._conn.execute('SELECT code, local_id, frame_id FROM keyframes WHERE '
                                   'id = %s', (key,), binary=True).fetchone()
        assert row is not None
        np.testing.assert_allclose(row[0], writer.projection.codes(x[50:51])[0], atol=1e-6)
        assert row[1] is None and row[2] == ''
        assert writer.attachment(key, 'f') == b'xyz'
        record = writer.record(key)
        assert record.pose is not None and record.stamp == 50.0
        assert len(writer) == 51 and writer.add(x[51], 51.0) == key + 1
