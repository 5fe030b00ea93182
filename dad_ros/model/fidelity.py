"""How far reduced-precision or converted descriptors are from the fp32 reference.

Two figures matter for place recognition: the cosine of each descriptor to its fp32 twin
(how much the vector moved) and whether each query still retrieves the same database entry
(top-1 agreement: what a map lookup would see). The benches print both.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeAlias

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Fidelity:
    """Agreement of one variant with the reference over the same images."""

    min_cosine: float
    median_cosine: float
    top1_agreement: float  # fraction of queries whose nearest database entry is unchanged
    queries: int
    #: Largest fp32 similarity gap between the fp32 top-1 and the variant's top-1 over the
    #: changed queries (0 if none): tiny values mean the changes were near-ties.
    max_flip_margin: float = 0.0


#: Descriptor rows of one model, in the precision it computed them.
Descriptors: TypeAlias = NDArray[np.float32] | NDArray[np.float64]


def row_cosines(reference: Descriptors, other: Descriptors) -> NDArray[np.float64]:
    """Cosine of each row of `other` to the same row of `reference`, in float64."""
    ref = np.asarray(reference, dtype=np.float64)
    oth = np.asarray(other, dtype=np.float64)
    norms = np.linalg.norm(ref, axis=1) * np.linalg.norm(oth, axis=1)
    return (ref * oth).sum(axis=1) / np.maximum(norms, 1e-300)


def nearest(queries: Descriptors, database: Descriptors) -> NDArray[np.int64]:
    """Index of each query's most similar database row (inner product, unit vectors)."""
    sims = np.asarray(queries, np.float64) @ np.asarray(database, np.float64).T
    return np.argmax(sims, axis=1)


def compare(reference_queries: Descriptors, reference_database: Descriptors,
            queries: Descriptors, database: Descriptors) -> Fidelity:
    """Cosines over every descriptor (queries and database) and top-1 agreement per query."""
    cos = np.concatenate([row_cosines(reference_queries, queries),
                          row_cosines(reference_database, database)])
    ref_top, got_top = nearest(reference_queries, reference_database), nearest(queries, database)
    same = ref_top == got_top
    margin = 0.0
    if not same.all():
        sims = np.asarray(reference_queries, np.float64) @ np.asarray(reference_database,
                                                                      np.float64).T
        rows = np.flatnonzero(~same)
        margin = float((sims[rows, ref_top[rows]] - sims[rows, got_top[rows]]).max())
    return Fidelity(float(cos.min()), float(np.median(cos)), float(same.mean()), len(same),
                    margin)
