"""The fleet map's PostgreSQL schema as numbered migrations, and the vector wire format.

A database records the version it is at (``schema_version``); opening a map applies the
missing migrations in order, each in one transaction, and refuses a database newer than this
code. Descriptors live in pgvector ``vector`` columns (float4, stored exactly); the HNSW index
covers only the fleet code (pgvector cannot index more than 2000 dimensions).
"""

from __future__ import annotations

import struct
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from dad_ros.mapping.errors import MapCorruptError

if TYPE_CHECKING:
    import psycopg
    from psycopg.abc import Buffer

__all__ = ['CODE_DIM', 'MIGRATIONS', 'SCHEMA_VERSION', 'migrate', 'register_vector']

#: Dimension of the fleet code the HNSW index covers (fixed by the schema's vector(128)).
CODE_DIM = 128
#: Advisory lock key: migrations and projection refits take it exclusively, inserts shared.
PROJECTION_LOCK = 0x0DAD_F1EE

_V1 = """
CREATE EXTENSION IF NOT EXISTS vector;
CREATE TABLE maps (
    id integer PRIMARY KEY DEFAULT 1 CHECK (id = 1),
    dim integer NOT NULL CHECK (dim > 0),
    fingerprint text NOT NULL,
    preprocessing text NOT NULL,
    code_dim integer NOT NULL,
    projection_version integer NOT NULL DEFAULT 1,
    mean vector NOT NULL,
    components bytea NOT NULL,
    created timestamptz NOT NULL DEFAULT now()
);
CREATE TABLE teams (name text PRIMARY KEY);
CREATE TABLE robots (
    name text PRIMARY KEY,
    team text NOT NULL REFERENCES teams,
    role name UNIQUE
);
CREATE TABLE sessions (
    id bigserial PRIMARY KEY,
    robot text NOT NULL REFERENCES robots,
    local_session bigint,
    started timestamptz NOT NULL DEFAULT now(),
    UNIQUE (robot, local_session)
);
CREATE TABLE keyframes (
    id bigserial PRIMARY KEY,
    robot text NOT NULL REFERENCES robots,
    local_id bigint,
    session bigint NOT NULL REFERENCES sessions,
    stamp double precision NOT NULL,
    pose double precision[],
    frame_id text NOT NULL DEFAULT '',
    descriptor vector NOT NULL,
    code vector(128) NOT NULL,
    UNIQUE (robot, local_id)
);
CREATE INDEX keyframes_robot ON keyframes (robot, id);
CREATE INDEX keyframes_session ON keyframes (session);
CREATE TABLE attachments (
    keyframe bigint NOT NULL REFERENCES keyframes ON DELETE CASCADE,
    robot text NOT NULL,
    name text NOT NULL,
    data bytea NOT NULL,
    PRIMARY KEY (keyframe, name)
);
"""

# Row-level security: a robot role inserts only as its own robot and reads only its team's
# rows; members of fleet_operator read everything. The helpers run as the caller (current_user
# is the robot's role; every role may read the robots table, which holds no secrets).
_V2 = """
DO $$ BEGIN
    IF NOT EXISTS (SELECT 1 FROM pg_roles WHERE rolname = 'fleet_operator') THEN
        CREATE ROLE fleet_operator NOLOGIN;
    END IF;
END $$;
CREATE FUNCTION fleet_robot() RETURNS text LANGUAGE sql STABLE
    SET search_path = public AS $$ SELECT name FROM robots WHERE role = current_user $$;
CREATE FUNCTION fleet_readable(owner text) RETURNS boolean LANGUAGE sql STABLE
    SET search_path = public AS $$
    SELECT pg_has_role(current_user, 'fleet_operator', 'MEMBER')
        OR EXISTS (SELECT 1 FROM robots mine JOIN robots theirs ON theirs.team = mine.team
                   WHERE mine.role = current_user AND theirs.name = owner) $$;
ALTER TABLE keyframes ENABLE ROW LEVEL SECURITY;
ALTER TABLE attachments ENABLE ROW LEVEL SECURITY;
ALTER TABLE sessions ENABLE ROW LEVEL SECURITY;
CREATE POLICY team_reads ON keyframes FOR SELECT USING (fleet_readable(robot));
CREATE POLICY own_inserts ON keyframes FOR INSERT WITH CHECK (robot = fleet_robot());
CREATE POLICY own_deletes ON keyframes FOR DELETE USING (robot = fleet_robot());
CREATE POLICY team_reads ON attachments FOR SELECT USING (fleet_readable(robot));
CREATE POLICY own_inserts ON attachments FOR INSERT WITH CHECK (robot = fleet_robot());
CREATE POLICY team_reads ON sessions FOR SELECT USING (fleet_readable(robot));
CREATE POLICY own_inserts ON sessions FOR INSERT WITH CHECK (robot = fleet_robot());
GRANT SELECT ON maps, teams, robots TO fleet_operator;
GRANT SELECT ON keyframes, attachments, sessions TO fleet_operator;
"""

# The HNSW index on the fleet code, built after the tables so a bulk import can drop and
# rebuild it (CREATE INDEX is faster than incremental inserts).
_V3 = ('CREATE INDEX IF NOT EXISTS keyframes_code ON keyframes USING hnsw '
       '(code vector_ip_ops) WITH (m = 16, ef_construction = 64)')
#: The current HNSW index (migration 5; refits and bulk loads build it again with this).
INDEX_SQL = ('CREATE INDEX IF NOT EXISTS keyframes_code ON keyframes USING hnsw '
             '(code vector_ip_ops) WITH (m = 16, ef_construction = 200)')

#: One robot's partial HNSW index (a name and a robot literal go in). pgvector 0.6.2 filters
#: after its graph scan, so a robot filter over the fleet graph keeps too few rows and the
#: map falls back to scanning that robot's codes exactly; a graph of only that robot's rows
#: answers its filter with a full window. Built with the fleet index (bulk load, refit,
#: ``dad_ros map compact --robot-indexes``), never by a migration: building graphs of a
#: large map inside a robot's open would take minutes.
ROBOT_INDEX_SQL = ('CREATE INDEX {concurrently} IF NOT EXISTS {name} ON keyframes USING hnsw '
                   '(code vector_ip_ops) WITH (m = 16, ef_construction = 200) '
                   'WHERE robot = {robot}')
#: Name prefix of the robots' partial indexes (the rest hashes the robot's name).
ROBOT_INDEX_PREFIX = 'keyframes_code_robot_'

# Full descriptors are float noise to pglz: stored out of line uncompressed, the re-rank reads
# them without a decompression attempt each.
_V4 = """
ALTER TABLE keyframes ALTER COLUMN descriptor SET STORAGE EXTERNAL;
"""

# A better graph: at 60k x 8448-d, ef_construction 64 agreed with exact top-1 on 94.5 %.
_V5 = f"""
DROP INDEX IF EXISTS keyframes_code;
{INDEX_SQL};
"""

MIGRATIONS: tuple[str, ...] = (_V1, _V2, _V3, _V4, _V5)
SCHEMA_VERSION = len(MIGRATIONS)


def schema_version(conn: psycopg.Connection[tuple[object, ...]]) -> int:
    """The version a database is at (0: no fleet map yet)."""
    found = conn.execute("SELECT to_regclass('schema_version') IS NOT NULL").fetchone()
    if not found or not found[0]:
        return 0
    row = conn.execute('SELECT max(version) FROM schema_version').fetchone()
    version = row[0] if row else None
    if version is None:
        return 0
    if not isinstance(version, int):
        msg = f'schema_version holds a {type(version).__name__}, not an integer version'
        raise MapCorruptError(msg)
    return version


def migrate(conn: psycopg.Connection[tuple[object, ...]], where: str) -> int:
    """Apply the missing migrations (one transaction each); returns the version reached.

    A database already at this version is left untouched (robot roles may not run DDL).
    """
    if schema_version(conn) == SCHEMA_VERSION:
        return SCHEMA_VERSION
    with conn.transaction():
        conn.execute('SELECT pg_advisory_xact_lock(%s)', (PROJECTION_LOCK,))
        conn.execute('CREATE TABLE IF NOT EXISTS schema_version (version integer PRIMARY KEY, '
                     'applied timestamptz NOT NULL DEFAULT now())')
    current = schema_version(conn)
    if current > SCHEMA_VERSION:
        msg = (f'fleet map {where} has schema version {current}; this dad_ros knows '
               f'{SCHEMA_VERSION}: upgrade dad_ros')
        raise MapCorruptError(msg)
    for version in range(current + 1, SCHEMA_VERSION + 1):
        with conn.transaction():
            conn.execute('SELECT pg_advisory_xact_lock(%s)', (PROJECTION_LOCK,))
            if schema_version(conn) >= version:  # another writer migrated meanwhile
                continue
            conn.execute(MIGRATIONS[version - 1])
            conn.execute('INSERT INTO schema_version (version) VALUES (%s)', (version,))
    return SCHEMA_VERSION


class Vector(np.ndarray[tuple[int], np.dtype[np.float32]]):
    """A float32 row sent as a pgvector ``vector`` (binary: dim, unused, big-endian float4)."""


def as_vector(values: npt.ArrayLike) -> Vector:
    """Mark a float array for the binary vector dumper."""
    return np.ascontiguousarray(values, dtype=np.float32).view(Vector)


def register_vector(conn: psycopg.Connection[tuple[object, ...]]) -> None:
    """Teach one connection pgvector's binary format (both directions, exact float4)."""
    from psycopg.adapt import Dumper, Loader
    from psycopg.pq import Format
    from psycopg.types import TypeInfo

    info = TypeInfo.fetch(conn, 'vector')
    if info is None:
        msg = 'the pgvector extension is not installed in this database'
        raise MapCorruptError(msg)
    vector_oid = info.oid

    class VectorDumper(Dumper):
        format = Format.BINARY
        oid = vector_oid

        def dump(self, obj: object) -> bytes:
            vec = np.asarray(obj, dtype='>f4')
            return struct.pack('>HH', vec.shape[0], 0) + vec.tobytes()

    class VectorLoader(Loader):
        format = Format.BINARY

        def load(self, data: Buffer) -> npt.NDArray[np.float32]:
            raw = bytes(data)
            return np.frombuffer(raw, dtype='>f4', offset=4).astype(np.float32)

    class VectorTextLoader(Loader):
        def load(self, data: Buffer) -> npt.NDArray[np.float32]:
            text = bytes(data).decode('ascii').strip('[]')
            return np.array([float(v) for v in text.split(',')], dtype=np.float32)

    conn.adapters.register_dumper(Vector, VectorDumper)
    conn.adapters.register_loader(vector_oid, VectorLoader)
    conn.adapters.register_loader(vector_oid, VectorTextLoader)
