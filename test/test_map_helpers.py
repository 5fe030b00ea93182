"""Small structured descriptor sets for the map tests (clustered unit vectors, not random)."""

from __future__ import annotations

import numpy as np

from dad_ros.mapping import IndexConfig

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
