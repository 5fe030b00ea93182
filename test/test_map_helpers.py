"""Small structured descriptor sets for the map tests (clustered unit vectors, not random)."""

from __future__ import annotations

import numpy as np

from dad_ros.mapping import IndexConfig, MapOptions

DIM = 48


def descriptors(n: int, dim: int = DIM, seed: int = 0, latent: int = 8) -> np.ndarray:
    """Unit vectors along smooth routes in a low-dimensional subspace plus noise."""
    rng = np.random.default_rng(seed)
    basis = rng.standard_normal((latent, dim))
    walk = np.cumsum(rng.standard_normal((n, latent)) * 0.3, axis=0)
    x = walk @ basis + 0.3 * rng.standard_normal((n, dim))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def noisy(x: np.ndarray, scale: float = 0.05, seed: int = 1) -> np.ndarray:
    """Noisy unit copies of ``x`` (a revisit seeing the same place slightly differently)."""
    rng = np.random.default_rng(seed)
    y = x + scale * rng.standard_normal(x.shape)
    return (y / np.linalg.norm(y, axis=-1, keepdims=True)).astype(np.float32)


def approx_config(method: str = 'hnsw', threshold: int = 50, **kw) -> IndexConfig:
    """An approximate index that kicks in early, sized for tiny maps."""
    values = dict(approximate_above=threshold, method=method, pca_dim=16, rerank=20,
                  train_size=64, hnsw_m=8)
    values.update(kw)
    return IndexConfig(**values)


# The database schema every map had before attachments (schema 1, dad_ros up to fcb4157), kept
# verbatim so the upgrade is tested against what old maps really contain.
V1_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS sessions (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    opened REAL NOT NULL,
    pid INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS keyframes (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    stamp REAL NOT NULL,
    session INTEGER NOT NULL,
    frame_id TEXT NOT NULL DEFAULT '',
    px REAL, py REAL, pz REAL, qx REAL, qy REAL, qz REAL, qw REAL
);
CREATE TABLE IF NOT EXISTS descriptors (id INTEGER PRIMARY KEY, vec BLOB NOT NULL);
"""


def write_v1_map(path, x: np.ndarray) -> None:
    """Write a map the way dad_ros wrote them before schema 2: manifest + v1 database."""
    import sqlite3

    from dad_ros.mapping.manifest import MANIFEST_NAME, Manifest, write_manifest
    from dad_ros.mapping.store import DB_NAME

    path.mkdir(parents=True)
    write_manifest(path / MANIFEST_NAME, Manifest(dim=x.shape[1], index=IndexConfig().to_dict()))
    db = sqlite3.connect(path / DB_NAME, isolation_level=None)
    db.execute('PRAGMA journal_mode = WAL')
    db.execute('BEGIN IMMEDIATE')
    for statement in V1_SCHEMA.strip().split(';'):
        if statement.strip():
            db.execute(statement)
    for key, value in (('schema', '1'), ('dim', str(x.shape[1])), ('created', '0.0')):
        db.execute('INSERT INTO meta VALUES (?, ?)', (key, value))
    session = db.execute('INSERT INTO sessions (opened, pid) VALUES (0.0, 1)').lastrowid
    for i, vec in enumerate(x):
        key = db.execute('INSERT INTO keyframes (stamp, session, frame_id, px, py, pz, qx, qy, '
                         'qz, qw) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)',
                         (float(i), session, 'odom', float(i), 0, 0, 0, 0, 0, 1)).lastrowid
        db.execute('INSERT INTO descriptors (id, vec) VALUES (?, ?)',
                   (key, vec.astype('<f4').tobytes()))
    db.execute('COMMIT')
    db.close()


def table_dump(path, *tables: str) -> dict[str, list]:
    """Every row of the given tables of a map's database, read with plain sqlite3."""
    import sqlite3

    from dad_ros.mapping.store import DB_NAME

    db = sqlite3.connect(f'file:{path / DB_NAME}?mode=ro', uri=True)
    try:
        return {t: db.execute(f'SELECT * FROM {t} ORDER BY rowid').fetchall() for t in tables}
    finally:
        db.close()


def approx_options(method: str = 'hnsw', threshold: int = 50, **kw) -> MapOptions:
    """Open options with ``approx_config``'s early approximate index."""
    return MapOptions(index=approx_config(method, threshold, **kw))
