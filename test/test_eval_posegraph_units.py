"""Pose-graph inputs whose mistakes no optimiser would show: nominal sigmas and stamp matching.

A nominal covariance with sigma instead of sigma squared, or candidate / edge ends matched with
the default stamp tolerance instead of the one asked for, still gives a graph that optimises;
only the numbers are wrong.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dad_ros.eval.loops import posegraph as pg
from dad_ros.eval.loops.errors import LoopDataError
from dad_ros.eval.loops.trajectory import Trajectory
from dad_ros.mapping.loop_closure import Candidate
from dad_ros.util.se3 import make_transform
from dad_ros.verify.edge import LoopEdge


def _line(n: int = 10) -> Trajectory:
    """Nodes 1 m and 1 s apart along x."""
    poses = np.array([make_transform([float(i), 0.0, 0.0], [0, 0, 0, 1]) for i in range(n)])
    return Trajectory.from_poses(np.arange(n, dtype=float), poses)


def test_nominal_covariance_is_the_squared_sigmas_translation_first() -> None:
    cov = pg.nominal_covariance(0.5, 3.0)
    np.testing.assert_allclose(cov, np.diag([0.25] * 3 + [math.radians(3.0) ** 2] * 3),
                               rtol=1e-12, atol=0)


def test_candidates_are_matched_to_nodes_within_the_tolerance_asked_for() -> None:
    truth = _line()
    late = [Candidate(query_id=9, query_stamp=8.2, match_id=2, match_stamp=1.2,
                      match_session=1, score=0.9, rank=1)]
    with pytest.raises(LoopDataError):
        pg.candidate_factors(late, truth, 0.5, 3.0)  # 0.2 s off: beyond the default 0.05 s
    (factor,) = pg.candidate_factors(late, truth, 0.5, 3.0, tolerance=0.3)
    assert (factor.match_row, factor.query_row) == (1, 8)
    np.testing.assert_array_equal(factor.T_match_query, np.eye(4))
    np.testing.assert_allclose(factor.covariance, pg.nominal_covariance(0.5, 3.0))


def test_edges_are_matched_to_nodes_within_the_tolerance_asked_for() -> None:
    truth = _line()
    t = make_transform([0.1, 0.0, 0.0], [0, 0, 0, 1])
    edge = LoopEdge(query_stamp=7.2, match_stamp=2.2, query_id=8, match_id=3,
                    T_match_query=t, covariance=np.eye(6) * 1e-4, inliers=40, matches=80,
                    score=0.9, rms=0.01)
    with pytest.raises(LoopDataError):
        pg.edge_factors([edge], truth)
    (factor,) = pg.edge_factors([edge], truth, verdicts=[False], tolerance=0.3)
    assert (factor.match_row, factor.query_row, factor.correct) == (2, 7, False)
    np.testing.assert_array_equal(factor.T_match_query, t)
