"""Metrics on hand-made poses, ranks and candidates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dad_ros.mapping.metrics import (
    positives_within,
    precision_recall_curve,
    recall_at_k,
    revisit_queries,
)


def test_positives_within_radius_inclusive() -> None:
    db = np.array([[0, 0, 0], [3, 0, 0], [10, 0, 0]], dtype=float)
    q = np.array([[0, 0, 0], [6.5, 0, 0], [100, 0, 0]], dtype=float)
    out = positives_within(q, db, radius=3.5)
    assert [o.tolist() for o in out] == [[0, 1], [1, 2], []]
    with pytest.raises(ValueError, match='positions'):
        positives_within(q[:, :2], db, 1.0)


def test_recall_at_k_skips_unanswerable_queries() -> None:
    ranked = [[5, 1, 2], [3, 4, 9], [7, 8, 6], [1, 2, 3]]
    positives = [{1}, {9}, {0}, set()]
    r = recall_at_k(ranked, positives, ks=(1, 2, 3))
    assert r == {1: 0.0, 2: pytest.approx(1 / 3), 3: pytest.approx(2 / 3)}
    assert recall_at_k([[1]], [{1}], ks=(1,)) == {1: 1.0}
    assert math.isnan(recall_at_k([[1]], [set()], ks=(1,))[1])
    with pytest.raises(ValueError, match='ranked lists'):
        recall_at_k([[1]], [], ks=(1,))


def test_revisit_queries_respects_the_exclusion_window() -> None:
    ids = [1, 2, 3, 4, 5]
    stamps = [0.0, 10.0, 20.0, 100.0, 105.0]
    pos = np.array([[0, 0, 0], [50, 0, 0], [1, 0, 0], [0.5, 0, 0], [200, 0, 0]], float)
    # 3 is near 1 but only 20 s later (window 30 s); 4 is near 1 and 3 and 100 s after 1.
    assert revisit_queries(ids, stamps, pos, radius=2.0, exclude_recent_s=30.0) == {4}
    assert revisit_queries(ids, stamps, pos, radius=2.0, exclude_recent_s=5.0) == {3, 4}
    # Another session is never "too recent".
    assert revisit_queries(ids, stamps, pos, 2.0, 30.0, sessions=[1, 1, 2, 2, 2]) == {3, 4}


def test_precision_recall_curve() -> None:
    thresholds, precision, recall = precision_recall_curve(
        [0.9, 0.5, 0.8, 0.7], [True, False, True, False], positives=4)
    assert thresholds.tolist() == [0.9, 0.8, 0.7, 0.5]
    np.testing.assert_allclose(precision, [1, 1, 2 / 3, 0.5])
    np.testing.assert_allclose(recall, [0.25, 0.5, 0.5, 0.5])
