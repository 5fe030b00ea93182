"""Scoring verification on pairs with known poses: recall, false accepts, NEES, latency.

Used by `bench/verify.py` (tuning and the held-out table) and the tests. A true pair counts as
recovered when it is accepted with a pose within `tol_t` metres and `tol_r` degrees of the
truth; any accepted false pair is a false accept; an accepted true pair outside 0.5 m / 5 deg
is a wrong loop (the issue's bar for a loop a pose graph may use).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from dad_ros import defaults
from dad_ros.sim.pairs import PairSpec, RenderedPair
from dad_ros.util.jsontypes import JsonObject
from dad_ros.util.se3 import invert, se3_log, transform_error
from dad_ros.verify.config import VerifyConfig
from dad_ros.verify.estimate import Verification, verify
from dad_ros.verify.features import Features, extract_features

#: chi-square(6): median and 95 % quantile, where a calibrated NEES must sit.
CHI2_6_MEDIAN = 5.348
CHI2_6_P95 = 12.592
#: An accepted true pair outside these (m, deg) is a wrong loop (`dad_ros.defaults`).
WRONG_T, WRONG_R = defaults.LOOP_MAX_TRANSLATION_M, defaults.LOOP_MAX_ROTATION_DEG


@dataclass(frozen=True, eq=False)
class PairFeatures:
    """Both feature sets of a pair and the time each extraction took (ms)."""

    spec: PairSpec
    query: Features
    match: Features
    extract_ms: tuple[float, float]


@dataclass(frozen=True, eq=False)
class PairRecord:
    """The outcome of verifying one pair (delta: truth = estimate @ Exp(delta))."""

    spec: PairSpec
    accepted: bool
    reason: str
    method: str
    inliers: int
    matches: int
    error_t: float
    error_r: float
    nees: float
    raw_nees: float
    verify_ms: float
    delta: npt.NDArray[np.float64] | None = None
    raw_covariance: npt.NDArray[np.float64] | None = None


def nees(estimate: npt.NDArray[np.float64], covariance: npt.NDArray[np.float64],
         truth: npt.NDArray[np.float64]) -> float:
    """delta^T cov^-1 delta with truth = estimate @ Exp(delta)."""
    delta = se3_log(invert(estimate) @ truth)
    return float(delta @ np.linalg.solve(covariance, delta))


def extract_pairs(pairs: Iterable[RenderedPair], config: VerifyConfig) -> list[PairFeatures]:
    """Features of both images of every pair, timed."""
    out = []
    for pair in pairs:
        times = []
        sets = []
        for rgb, depth in ((pair.query_rgb, pair.query_depth),
                           (pair.match_rgb, pair.match_depth)):
            start = time.perf_counter()
            sets.append(extract_features(rgb, depth, pair.intrinsics, config))
            times.append((time.perf_counter() - start) * 1000.0)
        out.append(PairFeatures(pair.spec, sets[0], sets[1], (times[0], times[1])))
    return out


def record(spec: PairSpec, result: Verification, verify_ms: float) -> PairRecord:
    """Score one verification against the pair's truth."""
    est = result.estimate
    truth = spec.truth()
    err_t = err_r = raw = value = math.nan
    delta = None
    if est.T_match_query is not None:
        err_t, err_r = transform_error(est.T_match_query, truth)
        delta = se3_log(invert(est.T_match_query) @ truth)
        if est.raw_covariance is not None:
            raw = nees(est.T_match_query, est.raw_covariance, truth)
    if result.accepted and result.covariance is not None and result.T_match_query is not None:
        value = nees(result.T_match_query, result.covariance, truth)
    return PairRecord(spec=spec, accepted=result.accepted, reason=result.reason_key,
                      method=est.method, inliers=est.inliers, matches=est.matches,
                      error_t=err_t, error_r=err_r, nees=value, raw_nees=raw,
                      verify_ms=verify_ms, delta=delta, raw_covariance=est.raw_covariance)


def evaluate(features: Sequence[PairFeatures], config: VerifyConfig) -> list[PairRecord]:
    """Verify every pair (query against match) and score it."""
    records = []
    for item in features:
        start = time.perf_counter()
        result = verify(item.query, item.match, config)
        elapsed = (time.perf_counter() - start) * 1000.0
        records.append(record(item.spec, result, elapsed))
    return records


def _within(r: PairRecord, tol_t: float, tol_r: float) -> bool:
    return r.error_t <= tol_t and r.error_r <= tol_r


def summarise(records: Sequence[PairRecord], tol_t: float = 0.2,
              tol_r: float = 2.0) -> JsonObject:
    """The figures the issue asks for, over a set of records."""
    true = [r for r in records if r.spec.is_true]
    false = [r for r in records if not r.spec.is_true]
    accepted_true = [r for r in true if r.accepted]
    good = [r for r in accepted_true if _within(r, tol_t, tol_r)]
    wrong = [r for r in accepted_true if not _within(r, WRONG_T, WRONG_R)]
    values = np.array([r.nees for r in accepted_true if math.isfinite(r.nees)])
    times = np.array([r.verify_ms for r in records])
    return {
        'pairs': len(records), 'true': len(true), 'false': len(false),
        'accepted_true': len(accepted_true), 'recovered': len(good),
        'recall': len(good) / len(true) if true else math.nan,
        'outside_tolerance': len(accepted_true) - len(good), 'wrong_loops': len(wrong),
        'false_accepts': sum(r.accepted for r in false),
        'nees_median': float(np.median(values)) if len(values) else math.nan,
        'nees_below_p95': float(np.mean(values < CHI2_6_P95)) if len(values) else math.nan,
        'nees_count': len(values),
        'verify_p50_ms': float(np.percentile(times, 50)) if len(times) else math.nan,
        'verify_p95_ms': float(np.percentile(times, 95)) if len(times) else math.nan,
    }


def calibrate_inflation(records: Sequence[PairRecord], config: VerifyConfig,
                        method: str = 'pnp') -> float:
    """The covariance factor k that puts the median NEES of accepted true pairs at chi2(6)'s.

    The covariance is k * raw + floor (`calibrated_covariance`), so NEES falls monotonically
    in k and a bisection finds it. The median, not the mean: a few slightly wrong poses would
    dominate a mean. Only true pairs accepted by `method` ('pnp' or 'kabsch') count.

    Raises:
        ValueError: fewer than 5 such pairs.

    """
    from dad_ros.verify.estimate import calibrated_covariance, estimator

    use = [(r.delta, r.raw_covariance) for r in records
           if r.spec.is_true and r.accepted and estimator(r.method) == method
           and r.delta is not None and r.raw_covariance is not None]
    if len(use) < 5:
        raise ValueError(f'need at least 5 accepted true pairs to calibrate, got {len(use)}')
    field = 'kabsch_cov_inflation' if method == 'kabsch' else 'cov_inflation'

    def median_nees(k: float) -> float:
        cfg = config.replace(**{field: k})
        return float(np.median([
            delta @ np.linalg.solve(calibrated_covariance(raw, cfg, method), delta)
            for delta, raw in use]))

    lo, hi = 1e-4, 1e4
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        if median_nees(mid) > CHI2_6_MEDIAN:
            lo = mid
        else:
            hi = mid
    return math.sqrt(lo * hi)


def nees_tolerance(n: int, quantile: float = 0.5, z: float = 3.0) -> tuple[float, float]:
    """Range the sample `quantile` of n chi2(6) draws falls in with ~z-sigma confidence.

    The sample quantile's rank is binomial(n, q): rank q n +- z sqrt(n q (1 - q)), mapped back
    through chi2(6)'s quantile function (closed form for even degrees of freedom, solved
    here by bisection).
    """
    spread = z * math.sqrt(n * quantile * (1 - quantile))
    lo_q = max(quantile - spread / n, 1e-6)
    hi_q = min(quantile + spread / n, 1 - 1e-6)
    return chi2_6_quantile(lo_q), chi2_6_quantile(hi_q)


def chi2_6_cdf(x: float) -> float:
    """P(chi2(6) <= x) = 1 - exp(-x/2) (1 + x/2 + x^2/8)."""
    if x <= 0:
        return 0.0
    h = x / 2.0
    return 1.0 - math.exp(-h) * (1.0 + h + h * h / 2.0)


def chi2_6_quantile(p: float) -> float:
    """Inverse of `chi2_6_cdf` by bisection."""
    lo, hi = 0.0, 200.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if chi2_6_cdf(mid) < p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
