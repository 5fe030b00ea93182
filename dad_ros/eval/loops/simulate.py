"""Simulated loop closures with known truth, to exercise the scoring and the pose graph.

The verifier and the node produce real edges and candidates; these stand-ins have the same
types and a controllable mix of right and wrong, so the evaluation can be checked end to end
on a synthetic traversal (and in tests) without running either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dad_ros import defaults
from dad_ros.eval.loops.errors import LoopDataError
from dad_ros.eval.loops.trajectory import Trajectory
from dad_ros.mapping.loop_closure import Candidate
from dad_ros.mapping.selector_config import SelectorConfig
from dad_ros.util.se3 import rotation_angle_deg, se3_exp
from dad_ros.verify.edge import LoopEdge


@dataclass(frozen=True)
class LoopSimulation:
    """How simulated edges and candidates are drawn.

    Attributes:
        exclude_recent_s: a match must be at least this much older than its query (same
            session), as the node's recency window demands.
        edge_radius_m: a correct edge joins nodes at most this far apart...
        edge_max_angle_deg: ...and at most this much rotated (what a verifier can register).
        edge_every: try an edge at every n-th eligible query.
        edge_sigma_m, edge_sigma_deg: noise of a correct edge's transform, also its stated
            covariance (a calibrated verifier).
        wrong_edges: confident edges between places at least `wrong_min_distance_m` apart
            (perceptual aliasing that got through), with a near-identity transform.
        wrong_min_distance_m: see wrong_edges.
        candidate_precision: probability that a query's best candidate is a true match.
        candidate_radius_m: what "true match" means for a candidate.

    """

    exclude_recent_s: float = SelectorConfig.exclude_recent_s
    edge_radius_m: float = 3.0
    edge_max_angle_deg: float = 30.0
    edge_every: int = 1
    edge_sigma_m: float = 0.05
    edge_sigma_deg: float = 0.5
    wrong_edges: int = 5
    wrong_min_distance_m: float = 30.0
    candidate_precision: float = 0.4
    candidate_radius_m: float = defaults.WILDCROSS_RADIUS_M

    def __post_init__(self) -> None:
        if self.edge_every < 1 or self.wrong_edges < 0:
            raise LoopDataError('edge_every must be >= 1 and wrong_edges >= 0')
        if not 0.0 <= self.candidate_precision <= 1.0:
            raise LoopDataError(f'candidate_precision must be in [0, 1], got '
                                f'{self.candidate_precision}')

    def edge_covariance(self) -> NDArray[np.float64]:
        """Translation-first covariance of a simulated edge."""
        return np.diag([self.edge_sigma_m ** 2] * 3 + [math.radians(self.edge_sigma_deg) ** 2] * 3)


def _eligible(truth: Trajectory, q: int, exclude_recent_s: float) -> NDArray[np.int64]:
    """Rows a query may match: older than the recency window (or from another session)."""
    rows = np.arange(q)
    same = truth.sessions[:q] == truth.sessions[q]
    old = truth.stamps[q] - truth.stamps[:q] >= exclude_recent_s
    return rows[~same | old]


def _edge(truth: Trajectory, q: int, m: int, t: NDArray[np.float64], cov: NDArray[np.float64],
          inliers: int, score: float, rms: float) -> LoopEdge:
    return LoopEdge(query_stamp=float(truth.stamps[q]), match_stamp=float(truth.stamps[m]),
                    query_id=int(truth.ids[q]), match_id=int(truth.ids[m]), T_match_query=t,
                    covariance=cov, inliers=inliers, matches=inliers * 3, score=score, rms=rms)


def simulate_edges(truth: Trajectory, sim: LoopSimulation | None = None,
                   seed: int = 0) -> tuple[list[LoopEdge], list[bool]]:
    """Verified-looking edges: correct ones with noise, plus `wrong_edges` aliased ones.

    A correct edge joins a query to its nearest eligible node within `edge_radius_m` and
    `edge_max_angle_deg`; its transform is the truth perturbed by a draw from its covariance.
    A wrong edge joins a random query to a node at least `wrong_min_distance_m` away and claims
    a near-identity transform with the same confident covariance (and fewer inliers).

    Returns:
        (edges in query order, whether each is correct).

    """
    sim = sim or LoopSimulation()
    rng = np.random.default_rng(seed)
    cov = sim.edge_covariance()
    sigmas = np.sqrt(np.diag(cov))
    pos = truth.positions
    found: list[tuple[int, LoopEdge, bool]] = []
    tried = 0
    for q in range(len(truth)):
        rows = _eligible(truth, q, sim.exclude_recent_s)
        if len(rows) == 0:
            continue
        gap = np.linalg.norm(pos[rows] - pos[q], axis=1)
        order = rows[np.argsort(gap, kind='stable')]
        m = next((int(r) for r in order
                  if np.linalg.norm(pos[r] - pos[q]) <= sim.edge_radius_m
                  and rotation_angle_deg(truth.relative(int(r), q)) <= sim.edge_max_angle_deg),
                 None)
        if m is None:
            continue
        tried += 1
        if (tried - 1) % sim.edge_every:
            continue
        t = truth.relative(m, q) @ se3_exp(rng.normal(size=6) * sigmas)
        found.append((q, _edge(truth, q, m, t, cov, int(rng.integers(40, 200)),
                               float(rng.uniform(0.6, 0.9)), float(rng.uniform(0.02, 0.06))),
                      True))
    queries = [q for q in range(len(truth)) if len(_eligible(truth, q, sim.exclude_recent_s))]
    for _ in range(sim.wrong_edges):
        if not queries:
            break
        q = int(rng.choice(queries))
        rows = _eligible(truth, q, sim.exclude_recent_s)
        far = rows[np.linalg.norm(pos[rows] - pos[q], axis=1) >= sim.wrong_min_distance_m]
        if len(far) == 0:
            continue
        m = int(rng.choice(far))
        t = se3_exp(np.concatenate([rng.normal(size=3) * [1.0, 0.5, 0.05],
                                    rng.normal(size=3) * np.radians([1.0, 1.0, 5.0])]))
        found.append((q, _edge(truth, q, m, t, cov, int(rng.integers(12, 60)),
                               float(rng.uniform(0.5, 0.8)), float(rng.uniform(0.03, 0.08))),
                      False))
    found.sort(key=lambda item: item[0])
    return [e for _, e, _ in found], [ok for _, _, ok in found]


def simulate_candidates(truth: Trajectory, sim: LoopSimulation | None = None,
                        seed: int = 0) -> tuple[list[Candidate], list[bool]]:
    """One rank-1 retrieval candidate per query that has eligible nodes.

    With probability `candidate_precision` (and when one exists) the candidate is a node
    within `candidate_radius_m`, otherwise a node farther away; correct ones score higher on
    average (N(0.80, 0.05) against N(0.72, 0.06)), so the precision-recall curve has a shape.

    Returns:
        (candidates in query order, whether each lies within candidate_radius_m).

    """
    sim = sim or LoopSimulation()
    rng = np.random.default_rng(seed)
    pos = truth.positions
    out: list[Candidate] = []
    verdicts: list[bool] = []
    for q in range(len(truth)):
        rows = _eligible(truth, q, sim.exclude_recent_s)
        if len(rows) == 0:
            continue
        gap = np.linalg.norm(pos[rows] - pos[q], axis=1)
        near, far = rows[gap <= sim.candidate_radius_m], rows[gap > sim.candidate_radius_m]
        right = len(near) > 0 and (len(far) == 0 or rng.random() < sim.candidate_precision)
        m = int(rng.choice(near if right else far))
        score = rng.normal(0.80, 0.05) if right else rng.normal(0.72, 0.06)
        out.append(Candidate(query_id=int(truth.ids[q]), query_stamp=float(truth.stamps[q]),
                             match_id=int(truth.ids[m]), match_stamp=float(truth.stamps[m]),
                             match_session=int(truth.sessions[m]), score=float(score), rank=1))
        verdicts.append(bool(right))
    return out, verdicts
