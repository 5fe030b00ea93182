"""Fidelity figures: cosines to the reference, top-1 agreement and the margin of changes."""

from __future__ import annotations

import numpy as np

from dad_ros.model.fidelity import compare, row_cosines


def unit(rows: np.ndarray) -> np.ndarray:
    return rows / np.linalg.norm(rows, axis=1, keepdims=True)


def test_identical_descriptors_agree_fully() -> None:
    rng = np.random.default_rng(0)
    q, db = unit(rng.normal(size=(5, 8))), unit(rng.normal(size=(7, 8)))
    fid = compare(q, db, q.copy(), db.copy())
    assert fid.min_cosine == fid.median_cosine == 1.0
    assert fid.top1_agreement == 1.0 and fid.queries == 5 and fid.max_flip_margin == 0.0


def test_a_near_tie_flip_is_counted_with_its_margin() -> None:
    db = unit(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))
    q = unit(np.array([[1.0, 0.999, 0.0], [0.0, 0.0, 1.0]]))  # query 0: db 0 by a hair
    moved = unit(np.array([[0.999, 1.0, 0.0], [0.0, 0.0, 1.0]]))  # now db 1 wins
    fid = compare(q, db, moved, db)
    assert fid.top1_agreement == 0.5
    sims = q @ db.T
    assert np.isclose(fid.max_flip_margin, sims[0, 0] - sims[0, 1])
    assert fid.min_cosine == row_cosines(q, moved).min() < 1.0
