"""A pose-graph consumer of loop closures: drifting odometry plus loop edges, optimised by GTSAM.

What a SLAM user wants to know about published loops is what they do to a trajectory. This
module builds the graph such a back end would: one `Pose3` per node (keyframe), odometry
`BetweenFactorPose3(X(i), X(i+1))` from the ground-truth increments with simulated drift, and
each loop as `BetweenFactorPose3(X(match), X(query), Pose3(T_match_query), noise)` with a
robust kernel, then runs Levenberg-Marquardt and measures the absolute trajectory error.

Conventions (see `dad_ros.verify.edge`): `T_match_query` is the query's base pose in the match's
base frame, so GTSAM's `between(X(match), X(query)) = inv(X_match) X_query` must equal it. Our
covariances are over `delta = (x, y, z, rx, ry, rz)` with `T_true = T Exp(delta)` (right
perturbation, translation first); GTSAM's Pose3 tangent is rotation first and also right
(`retract(x, xi) = x Expmap(xi)`), so only the two 3x3 blocks swap (`to_gtsam_order`).

Robust kernel: Cauchy by default. Its weight `1 / (1 + (r/k)^2)` falls toward zero for a loop
many sigmas off, so a confident wrong loop stops pulling once the correct ones and the odometry
disagree with it; Huber's influence stays at k for any large residual, so every wrong loop
keeps pulling with a constant force. `k` is in units of the whitened residual norm of the whole
6-D factor (GTSAM reweights the block), so the default k = 3 sits near the 90th percentile of
a correct edge (chi-square with 6 degrees of freedom: sqrt(10.6) = 3.3).

GTSAM comes from the optional `[posegraph]` extra and is imported only inside the functions
that build and solve graphs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from dad_ros.eval.loops.errors import LoopDataError, MissingDependencyError
from dad_ros.eval.loops.settings import (
    DEFAULT_KERNEL_K,
    KERNELS,
    STAMP_TOLERANCE,
    DriftModel,
    GraphSettings,
    check_nominal_sigmas,
)
from dad_ros.eval.loops.trajectory import Trajectory
from dad_ros.mapping.loop_closure import Candidate
from dad_ros.util.jsontypes import JsonObject
from dad_ros.util.se3 import adjoint, invert, rotation_angle_deg, se3_exp, to_gtsam_order
from dad_ros.verify.edge import LoopEdge

if TYPE_CHECKING:
    import gtsam

#: A loop whose kernel weight ends below this is counted as rejected by the kernel (Cauchy with
#: k = 3: a residual above 9 sigma).
REJECTED_WEIGHT = 0.1
#: Standard deviation of the prior that anchors the first node at its ground-truth pose.
ANCHOR_SIGMA = 1e-6


# ------------------------------------------------------------------------------------ geometry


def require_gtsam() -> None:
    """Fail with one actionable line when GTSAM is not installed."""
    try:
        import gtsam  # noqa: F401
    except ImportError:
        msg = ("the pose graph needs GTSAM: pip install -e '.[posegraph]' (or pip install "
               "gtsam), or skip it with --no-graph")
        raise MissingDependencyError(msg) from None


def reverse_measurement(t_match_query: NDArray[np.float64], covariance: NDArray[np.float64]
                        ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The same loop seen from the query: `(T_query_match, its covariance)`, translation first.

    Back ends that store a loop from the new node to the old one (RTAB-Map's `Link(new, old)`,
    LIO-SAM's `BetweenFactor(current, previous)`) need `T_query_match = inv(T_match_query)`.
    With `T_true = T Exp(d)`, `inv(T_true) = inv(T) Exp(-Ad(T) d)`, so the right-perturbation
    covariance of the inverse is `Ad(T) cov Ad(T)^T` (expressed in the match's frame). A factor
    `BetweenFactorPose3(X(query), X(match), T_query_match, swap(cov'))` then has exactly the
    error of ours.
    """
    t = np.asarray(t_match_query, dtype=np.float64)
    ad = adjoint(t)
    return invert(t), ad @ np.asarray(covariance, dtype=np.float64) @ ad.T


# ------------------------------------------------------------------------------------ odometry


@dataclass(frozen=True, eq=False)
class Odometry:
    """Relative motions between consecutive nodes and their covariances.

    Attributes:
        increments: [N-1, 4, 4] `T_i_(i+1)` (base frame).
        covariances: [N-1, 6, 6] translation-first right-perturbation covariances.

    """

    increments: NDArray[np.float64]
    covariances: NDArray[np.float64]

    def integrate(self, first: NDArray[np.float64]) -> NDArray[np.float64]:
        """[N, 4, 4] dead-reckoned poses starting at `first`."""
        poses = [np.asarray(first, dtype=np.float64)]
        for inc in self.increments:
            poses.append(poses[-1] @ inc)
        return np.array(poses)


def true_increments(truth: Trajectory) -> NDArray[np.float64]:
    """[N-1, 4, 4] ground-truth increments between consecutive nodes."""
    return np.array([truth.relative(i, i + 1) for i in range(len(truth) - 1)]).reshape(-1, 4, 4)


def simulate_odometry(truth: Trajectory, drift: DriftModel | None = None,
                      seed: int = 0) -> Odometry:
    """Odometry that drifts: ground-truth increments with seeded noise (see DriftModel)."""
    drift = drift or DriftModel()
    if len(truth) < 2:
        raise LoopDataError(f'a pose graph needs at least 2 nodes, got {len(truth)}')
    rng = np.random.default_rng(seed)
    incs, covs = [], []
    for inc in true_increments(truth):
        cov = drift.covariance(float(np.linalg.norm(inc[:3, 3])))
        delta = rng.normal(size=6) * np.sqrt(np.diag(cov))
        incs.append(inc @ se3_exp(delta))
        covs.append(cov)
    return Odometry(np.array(incs), np.array(covs))


# -------------------------------------------------------------------------------- loop factors


@dataclass(frozen=True, eq=False)
class LoopFactor:
    """One loop constraint between two graph nodes.

    Attributes:
        match_row, query_row: node rows (the factor is between X(match) and X(query)).
        T_match_query: measured pose of the query in the match's base frame.
        covariance: 6x6, translation first (our convention; swapped for GTSAM).
        correct: ground-truth verdict when known (for plots and counts), else None.

    """

    match_row: int
    query_row: int
    T_match_query: NDArray[np.float64]  # noqa: N815 (the frame names are the point)
    covariance: NDArray[np.float64]
    correct: bool | None = None


def edge_factors(edges: Sequence[LoopEdge], truth: Trajectory,
                 verdicts: Sequence[bool] | None = None,
                 tolerance: float = STAMP_TOLERANCE) -> list[LoopFactor]:
    """Loop factors of verified edges, their ends found among the nodes by stamp."""
    q_rows = truth.rows([e.query_stamp for e in edges], tolerance)
    m_rows = truth.rows([e.match_stamp for e in edges], tolerance)
    out = []
    for k, (edge, q, m) in enumerate(zip(edges, q_rows, m_rows, strict=True)):
        check_covariance(edge.covariance, f'edge {edge.query_stamp:.3f} -> {edge.match_stamp:.3f}')
        if q == m:
            continue  # an edge from a node to itself constrains nothing
        out.append(LoopFactor(m, q, edge.T_match_query, edge.covariance,
                              None if verdicts is None else bool(verdicts[k])))
    return out


def check_covariance(cov: NDArray[np.float64], what: str) -> None:
    """Refuse a covariance GTSAM cannot use as a noise model (not symmetric positive definite)."""
    c = np.asarray(cov, dtype=np.float64)
    try:
        np.linalg.cholesky(c)
        symmetric = np.allclose(c, c.T, rtol=1e-6, atol=1e-12)
    except np.linalg.LinAlgError:
        symmetric = False
    if not symmetric:
        raise LoopDataError(f'{what}: the covariance is not symmetric positive definite')


def nominal_covariance(sigma_m: float, sigma_deg: float) -> NDArray[np.float64]:
    """Diagonal translation-first covariance of a loop that carries no uncertainty of its own."""
    check_nominal_sigmas(sigma_m, sigma_deg)
    return np.diag([sigma_m ** 2] * 3 + [math.radians(sigma_deg) ** 2] * 3)


def candidate_factors(candidates: Sequence[Candidate], truth: Trajectory, sigma_m: float,
                      sigma_deg: float, max_rank: int = 1,
                      verdicts: Sequence[bool] | None = None,
                      tolerance: float = STAMP_TOLERANCE) -> list[LoopFactor]:
    """Loop factors of unverified candidates: identity transform, a nominal covariance.

    A candidate says only "these two places look alike"; a back end that takes it as a loop
    must assume the robot stood at the same pose (identity) with some nominal uncertainty.
    Only candidates of rank <= `max_rank` are used (1: what `~/loop_closure` publishes).
    """
    cov = nominal_covariance(sigma_m, sigma_deg)
    keep = [k for k, c in enumerate(candidates) if c.rank <= max_rank]
    q_rows = truth.rows([candidates[k].query_stamp for k in keep], tolerance)
    m_rows = truth.rows([candidates[k].match_stamp for k in keep], tolerance)
    out = []
    for k, q, m in zip(keep, q_rows, m_rows, strict=True):
        if q != m:
            out.append(LoopFactor(m, q, np.eye(4), cov,
                                  None if verdicts is None else bool(verdicts[k])))
    return out


# ---------------------------------------------------------------------------------- optimising


@dataclass(frozen=True, eq=False)
class GraphResult:
    """An optimised trajectory and what the optimiser made of the loops.

    Attributes:
        poses: [N, 4, 4] optimised `T_world_base`.
        iterations: Levenberg-Marquardt iterations run.
        initial_error, final_error: the graph's total (robust) cost before and after.
        loop_residuals: [L] whitened residual norm of each loop factor at the solution.
        loop_weights: [L] the robust kernel's weight of each loop there (1 without kernel).

    """

    poses: NDArray[np.float64]
    iterations: int
    initial_error: float
    final_error: float
    loop_residuals: NDArray[np.float64]
    loop_weights: NDArray[np.float64]


def kernel_weight(kernel: str, k: float, residual: NDArray[np.float64]) -> NDArray[np.float64]:
    """The weight a robust kernel gives a factor with this whitened residual norm."""
    r = np.asarray(residual, dtype=np.float64)
    if kernel == 'cauchy':
        return 1.0 / (1.0 + (r / k) ** 2)
    if kernel == 'huber':
        return np.where(r <= k, 1.0, k / np.maximum(r, 1e-300))
    return np.ones_like(r)


def _pose3(t: NDArray[np.float64]) -> gtsam.Pose3:
    import gtsam

    m = np.asarray(t, dtype=np.float64)
    return gtsam.Pose3(gtsam.Rot3(m[:3, :3]), gtsam.Point3(*m[:3, 3]))


def loop_noise(covariance: NDArray[np.float64], kernel: str = 'cauchy',
               kernel_k: float = DEFAULT_KERNEL_K) -> gtsam.noiseModel.Base:
    """GTSAM noise model of a loop: our covariance block-swapped, wrapped in the kernel."""
    import gtsam

    if kernel not in KERNELS:
        raise LoopDataError(f'kernel must be one of {", ".join(KERNELS)}, not {kernel!r}')
    base = gtsam.noiseModel.Gaussian.Covariance(to_gtsam_order(covariance))
    if kernel == 'none':
        return base
    if not kernel_k > 0:
        raise LoopDataError(f'kernel width must be positive, got {kernel_k}')
    m_est = gtsam.noiseModel.mEstimator
    estimator = (m_est.Cauchy if kernel == 'cauchy' else m_est.Huber).Create(kernel_k)
    return gtsam.noiseModel.Robust.Create(estimator, base)


def loop_factor(factor: LoopFactor, kernel: str = 'cauchy',
                kernel_k: float = DEFAULT_KERNEL_K) -> gtsam.BetweenFactorPose3:
    """`BetweenFactorPose3(X(match), X(query), Pose3(T_match_query), noise)`."""
    import gtsam
    from gtsam.symbol_shorthand import X

    return gtsam.BetweenFactorPose3(X(factor.match_row), X(factor.query_row),
                                    _pose3(factor.T_match_query),
                                    loop_noise(factor.covariance, kernel, kernel_k))


def optimise(odometry: Odometry, loops: Sequence[LoopFactor], anchor: NDArray[np.float64],
             initial: NDArray[np.float64] | None = None, kernel: str = 'cauchy',
             kernel_k: float = DEFAULT_KERNEL_K, max_iterations: int = 100) -> GraphResult:
    """Optimise odometry plus loops with Levenberg-Marquardt.

    Args:
        odometry: N-1 increments and covariances (plain Gaussian factors).
        loops: loop factors (robust when `kernel` is not 'none').
        anchor: the first node's pose, held by a tight prior (fixes the gauge, so the result
            is in the ground-truth world frame and needs no alignment to compare).
        initial: [N, 4, 4] starting estimate (default: the dead-reckoned odometry).
        kernel: 'cauchy', 'huber' or 'none'.
        kernel_k: kernel width in whitened residual units.
        max_iterations: LM iteration cap.

    """
    import gtsam
    from gtsam.symbol_shorthand import X

    n = len(odometry.increments) + 1
    start = odometry.integrate(anchor) if initial is None else np.asarray(initial)
    if start.shape != (n, 4, 4):
        raise LoopDataError(f'initial estimate must be [{n}, 4, 4], got {start.shape}')
    for f in loops:
        if not (0 <= f.match_row < n and 0 <= f.query_row < n):
            raise LoopDataError(f'loop between nodes {f.match_row} and {f.query_row} of {n}')
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(X(0), _pose3(anchor),
                                     gtsam.noiseModel.Isotropic.Sigma(6, ANCHOR_SIGMA)))
    for i, (inc, cov) in enumerate(zip(odometry.increments, odometry.covariances, strict=True)):
        graph.add(gtsam.BetweenFactorPose3(X(i), X(i + 1), _pose3(inc),
                                           gtsam.noiseModel.Gaussian.Covariance(
                                               to_gtsam_order(cov))))
    loop_factors = [loop_factor(f, kernel, kernel_k) for f in loops]
    for factor in loop_factors:
        graph.add(factor)
    values = gtsam.Values()
    for i in range(n):
        values.insert(X(i), _pose3(start[i]))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(int(max_iterations))
    params.setRelativeErrorTol(1e-6)
    params.setAbsoluteErrorTol(1e-9)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    initial_error = float(graph.error(values))
    result = optimizer.optimize()
    poses = np.array([result.atPose3(X(i)).matrix() for i in range(n)])
    residuals = []
    for f in loops:
        predicted = invert(poses[f.match_row]) @ poses[f.query_row]
        err = _log_gtsam(invert(f.T_match_query) @ predicted)
        info = np.linalg.inv(to_gtsam_order(f.covariance))
        residuals.append(math.sqrt(max(float(err @ info @ err), 0.0)))
    r = np.array(residuals)
    return GraphResult(poses, int(optimizer.iterations()), initial_error,
                       float(graph.error(result)), r, kernel_weight(kernel, kernel_k, r))


def _log_gtsam(t: NDArray[np.float64]) -> NDArray[np.float64]:
    """GTSAM's Pose3 Logmap (rotation first) of a 4x4 transform."""
    import gtsam

    return np.asarray(gtsam.Pose3.Logmap(_pose3(t)), dtype=np.float64)


# ---------------------------------------------------------------------------- trajectory error


def align_se3(estimate: NDArray[np.float64], truth: NDArray[np.float64]) -> NDArray[np.float64]:
    """4x4 rigid transform (no scale) that best maps `estimate` positions onto `truth` (Umeyama).

    Args:
        estimate: [N, 3] positions.
        truth: [N, 3] positions.

    """
    a = np.asarray(estimate, dtype=np.float64)
    b = np.asarray(truth, dtype=np.float64)
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    u, _, vt = np.linalg.svd((b - mb).T @ (a - ma))
    d = np.eye(3)
    d[2, 2] = np.sign(np.linalg.det(u @ vt)) or 1.0
    r = u @ d @ vt
    out = np.eye(4)
    out[:3, :3] = r
    out[:3, 3] = mb - r @ ma
    return out


@dataclass(frozen=True)
class TrajectoryError:
    """Absolute trajectory error of an estimate against ground truth (metres, degrees).

    Attributes:
        ate_rmse_m: RMSE of position errors as estimated: the graph is anchored at the first
            node's true pose, so no alignment is applied.
        ate_aligned_rmse_m: the same after the best rigid (SE(3), no scale) Umeyama alignment
            of all positions, as evo/TUM report ATE; it forgives a global rotation of drift.
        max_error_m: largest position error (unaligned).
        rotation_rmse_deg: RMSE of the rotation angle of `inv(P_true) P_est` (unaligned).

    """

    ate_rmse_m: float
    ate_aligned_rmse_m: float
    max_error_m: float
    rotation_rmse_deg: float


def trajectory_error(poses: NDArray[np.float64], truth: Trajectory) -> TrajectoryError:
    """ATE and rotation error of `poses` [N, 4, 4] against the ground-truth nodes."""
    est = np.asarray(poses, dtype=np.float64)
    if est.shape != truth.poses.shape:
        raise LoopDataError(f'{est.shape[0]} estimated poses for {len(truth)} nodes')
    err = np.linalg.norm(est[:, :3, 3] - truth.positions, axis=1)
    fit = align_se3(est[:, :3, 3], truth.positions)
    aligned = est[:, :3, 3] @ fit[:3, :3].T + fit[:3, 3]
    err_aligned = np.linalg.norm(aligned - truth.positions, axis=1)
    rot = np.array([rotation_angle_deg(invert(g) @ e) for g, e in zip(truth.poses, est,
                                                                       strict=True)])
    return TrajectoryError(float(np.sqrt(np.mean(err ** 2))),
                           float(np.sqrt(np.mean(err_aligned ** 2))), float(err.max()),
                           float(np.sqrt(np.mean(rot ** 2))))


# ---------------------------------------------------------------------------- the comparison


@dataclass(frozen=True, eq=False)
class GraphRun:
    """One row of the trajectory table."""

    name: str
    poses: NDArray[np.float64]
    error: TrajectoryError
    loops: tuple[LoopFactor, ...] = ()
    result: GraphResult | None = None

    def as_dict(self, kernel: str) -> JsonObject:
        """JSON-ready summary (without the poses)."""
        e = self.error
        out: JsonObject = {'name': self.name, 'loops': len(self.loops),
                               'loops_correct': sum(f.correct is True for f in self.loops),
                               'loops_wrong': sum(f.correct is False for f in self.loops),
                               'ate_rmse_m': e.ate_rmse_m,
                               'ate_aligned_rmse_m': e.ate_aligned_rmse_m,
                               'max_error_m': e.max_error_m,
                               'rotation_rmse_deg': e.rotation_rmse_deg}
        if self.result is not None:
            good, bad = self.rejected()
            out.update(kernel=kernel, iterations=self.result.iterations,
                       initial_error=self.result.initial_error,
                       final_error=self.result.final_error,
                       rejected_by_kernel={'correct': good, 'wrong': bad,
                                           'weight_below': REJECTED_WEIGHT})
        return out

    def rejected(self) -> tuple[int, int]:
        """(correct, wrong) loops the kernel weighs below REJECTED_WEIGHT at the solution."""
        if self.result is None:
            return 0, 0
        low = self.result.loop_weights < REJECTED_WEIGHT
        good = sum(bool(w) and f.correct is True for w, f in zip(low, self.loops, strict=True))
        bad = sum(bool(w) and f.correct is False for w, f in zip(low, self.loops, strict=True))
        return good, bad


def compare(truth: Trajectory, settings: GraphSettings,
            edges: Sequence[LoopEdge] | None = None,
            candidates: Sequence[Candidate] | None = None,
            edge_verdicts: Sequence[bool] | None = None,
            candidate_verdicts: Sequence[bool] | None = None) -> list[GraphRun]:
    """Odometry only, with verified edges, with unverified candidates: side by side.

    All runs share one simulated odometry (same drift, same seed) and start from it.
    """
    odometry = simulate_odometry(truth, settings.drift, settings.seed)
    dead = odometry.integrate(truth.poses[0])
    runs = [GraphRun('odometry only', dead, trajectory_error(dead, truth))]
    sets: list[tuple[str, list[LoopFactor]]] = []
    if edges is not None:
        sets.append(('odometry + verified edges',
                     edge_factors(edges, truth, edge_verdicts, settings.tolerance_s)))
    if candidates is not None:
        sets.append(('odometry + unverified candidates (identity)',
                     candidate_factors(candidates, truth, settings.nominal_sigma_m,
                                       settings.nominal_sigma_deg, settings.candidate_max_rank,
                                       candidate_verdicts, settings.tolerance_s)))
    for name, loops in sets:
        result = optimise(odometry, loops, truth.poses[0], dead, settings.kernel,
                          settings.kernel_k, settings.max_iterations)
        runs.append(GraphRun(name, result.poses, trajectory_error(result.poses, truth),
                             tuple(loops), result))
    return runs


def runs_table(runs: Sequence[GraphRun]) -> str:
    """The trajectory-error table as GitHub Markdown, with ratios against odometry only.

    The first error column is the usual ATE (positions aligned by the best rigid transform, as
    evo and the TUM tools report it); the second is the error as estimated, anchored at the
    first node, which also counts the drift no loop can observe (before the first revisit).
    """
    header = ['trajectory', 'loops (correct / wrong)', 'ATE RMSE, SE(3)-aligned (m)',
              'vs odometry', 'ATE RMSE, anchored (m)', 'vs odometry', 'max error (m)',
              'rotation RMSE (deg)', f'kernel weight < {REJECTED_WEIGHT:g} (correct / wrong)']
    lines = ['| ' + ' | '.join(header) + ' |', '|' + ' --- |' * len(header)]
    base = runs[0].error if runs else None
    for run in runs:
        e = run.error
        good = sum(f.correct is True for f in run.loops)
        bad = sum(f.correct is False for f in run.loops)
        loops = f'{len(run.loops)} ({good} / {bad})' if run.result is not None else '-'
        down = '-' if run.result is None else '{} / {}'.format(*run.rejected())
        cells = [run.name, loops, f'{e.ate_aligned_rmse_m:.2f}',
                 _ratio(e.ate_aligned_rmse_m, base.ate_aligned_rmse_m if base else math.nan),
                 f'{e.ate_rmse_m:.2f}', _ratio(e.ate_rmse_m, base.ate_rmse_m if base else
                                               math.nan),
                 f'{e.max_error_m:.2f}', f'{e.rotation_rmse_deg:.2f}', down]
        lines.append('| ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'


def _ratio(value: float, base: float) -> str:
    return f'{value / base:.2f}x' if base > 0 else 'n/a'


def plot_trajectories(truth: Trajectory, runs: Sequence[GraphRun], out: str | Path,
                      title: str = '') -> Path:
    """Trajectories, the loops each run used, and the error along the way, as one PNG.

    Left: x-y paths of ground truth, odometry and each optimised run. Middle: every run's
    loops drawn between their true node positions (green correct, red wrong; candidates thin).
    Right: position error against distance driven (anchored at the first node).
    """
    from dad_ros.util.figures import new_figure, save_figure

    fig = new_figure(figsize=(18, 5.8))
    ax, lx, bx = fig.subplots(1, 3)
    gt = truth.positions
    styles = ['--', '-', '-', '-', '-']
    colours = ['tab:orange', 'tab:blue', 'tab:purple', 'tab:brown', 'tab:olive']
    for a in (ax, lx):
        a.plot(gt[:, 0], gt[:, 1], color='black', lw=2.0, label='ground truth')
    for k, run in enumerate(runs):
        p = run.poses[:, :3, 3]
        label = f'{run.name} (ATE {run.error.ate_aligned_rmse_m:.2f} m aligned)'
        ax.plot(p[:, 0], p[:, 1], styles[k % 5], color=colours[k % 5], lw=1.2, label=label)
        err = np.linalg.norm(p - gt, axis=1)
        bx.plot(truth.travelled(), err, styles[k % 5], color=colours[k % 5], lw=1.2,
                label=run.name)
    for k, run in enumerate(runs):
        if run.result is None:
            continue
        thin = len(run.loops) > 150
        for f in run.loops:
            colour = 'tab:green' if f.correct else ('tab:red' if f.correct is False else '0.5')
            ends = [f.match_row, f.query_row]
            lx.plot(gt[ends, 0], gt[ends, 1], color=colour, lw=0.4 if thin else 1.0,
                    alpha=0.25 if thin else 0.8)
        good = sum(f.correct is True for f in run.loops)
        lx.plot([], [], color=colours[k % 5], lw=0,
                label=f'{run.name}: {len(run.loops)} loops, {good} correct')
    lx.plot([], [], color='tab:green', lw=1.0, label='correct loop (true ends)')
    lx.plot([], [], color='tab:red', lw=1.0, label='wrong loop (true ends)')
    for a, name in ((ax, title or 'pose graph: trajectories'), (lx, 'loops given to the graph')):
        a.set_aspect('equal', adjustable='datalim')
        a.set(xlabel='x (m)', ylabel='y (m)', title=name)
        a.legend(loc='best', fontsize=7)
    bx.set(xlabel='distance driven (m)', ylabel='position error (m)',
           title='error along the trajectory (anchored at the first node)')
    bx.grid(alpha=0.3)
    bx.legend(loc='upper left', fontsize=7)
    fig.tight_layout()
    return save_figure(fig, out, dpi=90)


def summary(runs: Sequence[GraphRun], settings: GraphSettings) -> JsonObject:
    """JSON-ready settings (every field of GraphSettings) and runs."""
    return {'settings': {**asdict(settings),
                         'optimiser': 'Levenberg-Marquardt (GTSAM), first node anchored'},
            'runs': [r.as_dict(settings.kernel) for r in runs]}


def ratios(runs: Sequence[GraphRun], aligned: bool = True) -> Mapping[str, float]:
    """ATE of each run divided by odometry-only ATE (SE(3)-aligned, or anchored)."""
    def ate(run: GraphRun) -> float:
        return run.error.ate_aligned_rmse_m if aligned else run.error.ate_rmse_m

    base = ate(runs[0])
    return {r.name: (ate(r) / base if base > 0 else math.nan) for r in runs}
