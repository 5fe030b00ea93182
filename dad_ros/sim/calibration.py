"""Covariance calibration against the tail, not only the median, of the NEES.

`evaluate.calibrate_inflation` puts the median NEES of accepted true pairs at chi-square(6)'s;
with errors heavier-tailed than a Gaussian (correlated rendering and depth errors no per-point
noise model sees) that leaves 13-30 % of the NEES above chi-square's 95 % bound, the
over-confidence a pose graph pays for with a robust kernel. `calibrate_tail` picks the factor
whose `quantile`-th NEES sits on chi-square(6)'s `quantile`-th instead: the bound then holds for
that share of loops and the body of the distribution is conservative (median below 5.35).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from dad_ros.sim.evaluate import PairRecord, chi2_6_quantile
from dad_ros.verify.config import VerifyConfig
from dad_ros.verify.estimate import calibrated_covariance, estimator

#: Default target: 92 % under the bound on the tuning seeds, a margin over the 90 % wanted on
#: held-out data.
TAIL_QUANTILE = 0.92


def nees_values(records: Sequence[PairRecord], config: VerifyConfig,
                method: str = 'pnp') -> npt.NDArray[np.float64]:
    """NEES of every accepted true pair of `method` with the covariance `config` gives."""
    return np.array([delta @ np.linalg.solve(calibrated_covariance(raw, config, method), delta)
                     for delta, raw in _usable(records, method)])


def _usable(records: Sequence[PairRecord],
            method: str) -> list[tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]]:
    return [(r.delta, r.raw_covariance) for r in records
            if r.spec.is_true and r.accepted and estimator(r.method) == method
            and r.delta is not None and r.raw_covariance is not None]


def calibrate_tail(records: Sequence[PairRecord], config: VerifyConfig, method: str = 'pnp',
                   quantile: float = TAIL_QUANTILE) -> float:
    """The factor whose `quantile`-th NEES equals chi-square(6)'s (bisection; NEES falls in k).

    Raises:
        ValueError: fewer than 10 accepted true pairs of `method`.

    """
    use = _usable(records, method)
    if len(use) < 10:
        raise ValueError(f'need at least 10 accepted true pairs to calibrate the tail, got '
                         f'{len(use)}')
    field = 'kabsch_cov_inflation' if method == 'kabsch' else 'cov_inflation'
    bound = chi2_6_quantile(quantile)
    lo, hi = 1e-4, 1e4
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        values = nees_values(records, config.replace(**{field: mid}), method)
        if float(np.quantile(values, quantile)) > bound:
            lo = mid
        else:
            hi = mid
    return math.sqrt(lo * hi)
