"""Retrieval and loop-closure metrics as pure functions (no printing, no files).

Recalls and precisions are fractions in [0, 1]; NaN means "undefined" (nothing to measure),
which keeps an empty case from looking like a perfect or a failed one.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


def positives_within(queries: npt.ArrayLike, database: npt.ArrayLike, radius: float,
                     chunk: int = 1024) -> list[npt.NDArray[np.intp]]:
    """Find the database positions within ``radius`` metres of each query position.

    Args:
        queries: [Q, 3] (or [Q, 2]) query positions.
        database: [M, same] database positions.
        radius: distance threshold in metres (inclusive).
        chunk: queries handled per vectorised block (bounds memory).

    Returns:
        Q arrays of database row indices, ascending.

    """
    q = np.asarray(queries, dtype=np.float64)
    db = np.asarray(database, dtype=np.float64)
    if q.ndim != 2 or db.ndim != 2 or q.shape[1] != db.shape[1]:
        msg = f'positions must be [Q, d] and [M, d], got {q.shape} and {db.shape}'
        raise ValueError(msg)
    out: list[npt.NDArray[np.intp]] = []
    for start in range(0, len(q), chunk):
        block = q[start:start + chunk]
        dist = np.linalg.norm(block[:, None, :] - db[None, :, :], axis=2)
        out.extend(np.flatnonzero(row <= radius) for row in dist)
    return out


def recall_at_k(ranked: Sequence[Sequence[int]], positives: Sequence[Collection[int]],
                ks: Sequence[int] = (1, 5)) -> dict[int, float]:
    """Fraction of queries with a true match among their first K retrieved items.

    Queries without any positive are left out (the WildCross protocol), so the recall is over
    queries that can be answered. ``ranked[i]`` lists database items best first.

    Returns:
        {K: recall}; NaN for every K when no query has a positive.

    """
    if len(ranked) != len(positives):
        msg = f'{len(ranked)} ranked lists but {len(positives)} positive sets'
        raise ValueError(msg)
    if any(k < 1 for k in ks):
        msg = f'K must be at least 1, got {list(ks)}'
        raise ValueError(msg)
    hits = dict.fromkeys(ks, 0)
    answerable = 0
    for retrieved, true in zip(ranked, positives, strict=True):
        true_set = {int(t) for t in true}
        if not true_set:
            continue
        answerable += 1
        for k in ks:
            if any(int(r) in true_set for r in list(retrieved)[:k]):
                hits[k] += 1
    if answerable == 0:
        return dict.fromkeys(ks, float('nan'))
    return {k: hits[k] / answerable for k in ks}


def revisit_queries(ids: Sequence[int], stamps: Sequence[float], positions: npt.ArrayLike,
                    radius: float, exclude_recent_s: float,
                    sessions: Sequence[int] | None = None) -> set[int]:
    """Keyframes that truly revisit an earlier place: the ones a perfect detector would close.

    Keyframe i is a revisit when some keyframe inserted before it (smaller id) lies within
    ``radius`` metres and is not too recent (same session and closer than
    ``exclude_recent_s`` in time), mirroring the selector's exclusion window.
    """
    order = np.argsort(np.asarray(ids))
    keys = np.asarray(ids)[order]
    times = np.asarray(stamps, dtype=np.float64)[order]
    pos = np.asarray(positions, dtype=np.float64)[order]
    sess = np.zeros(len(keys), dtype=np.int64) if sessions is None \
        else np.asarray(sessions)[order]
    found: set[int] = set()
    for i in range(1, len(keys)):
        near = np.linalg.norm(pos[:i] - pos[i], axis=1) <= radius
        recent = (sess[:i] == sess[i]) & (np.abs(times[:i] - times[i]) < exclude_recent_s)
        if np.any(near & ~recent):
            found.add(int(keys[i]))
    return found


@dataclass(frozen=True)
class PrecisionRecall:
    """Loop-closure quality at one operating point (`eval.loops.scoring.operating_point`)."""

    precision: float
    recall: float
    true_positives: int
    false_positives: int
    revisits: int
    detected: int


def precision_recall_curve(scores: Sequence[float], correct: Sequence[bool],
                           positives: int) -> tuple[npt.NDArray[np.float64],
                                              npt.NDArray[np.float64],
                                              npt.NDArray[np.float64]]:
    """Precision and recall as the score threshold sweeps down over the candidates.

    Args:
        scores: one score per candidate.
        correct: whether each candidate is a true loop closure.
        positives: how many true loop closures exist (the recall denominator).

    Returns:
        (thresholds, precision, recall), thresholds descending.

    """
    s = np.asarray(scores, dtype=np.float64)
    c = np.asarray(correct, dtype=bool)
    if s.shape != c.shape:
        msg = f'{s.size} scores but {c.size} correctness flags'
        raise ValueError(msg)
    order = np.argsort(-s, kind='stable')
    tp = np.cumsum(c[order])
    seen = np.arange(1, len(s) + 1)
    recall = tp / positives if positives > 0 else np.full(len(s), np.nan)
    return s[order], tp / seen, recall
