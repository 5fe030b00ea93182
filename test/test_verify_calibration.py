"""Covariance calibration: on generated pairs the NEES follows chi-square(6)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dad_ros.sim.evaluate import (
    CHI2_6_MEDIAN,
    CHI2_6_P95,
    calibrate_inflation,
    chi2_6_cdf,
    chi2_6_quantile,
    evaluate,
    extract_pairs,
    nees_tolerance,
)
from dad_ros.sim.pairs import plan_pairs, render_all
from dad_ros.verify import VerifyConfig


def test_chi2_6_helpers() -> None:
    assert chi2_6_quantile(0.5) == pytest.approx(CHI2_6_MEDIAN, abs=1e-3)
    assert chi2_6_quantile(0.95) == pytest.approx(CHI2_6_P95, abs=1e-3)
    assert chi2_6_cdf(chi2_6_quantile(0.3)) == pytest.approx(0.3)
    rng = np.random.default_rng(0)
    draws = (rng.normal(size=(20000, 6)) ** 2).sum(axis=1)
    assert np.median(draws) == pytest.approx(CHI2_6_MEDIAN, rel=0.03)
    wide, narrow = nees_tolerance(10), nees_tolerance(1000)
    assert wide[0] < narrow[0] < CHI2_6_MEDIAN < narrow[1] < wide[1]


@pytest.fixture(scope='module')
def records():
    specs = (plan_pairs(5, 'forest', n_true=10, n_false=0, size=(320, 240),
                        max_distance=1.5, max_yaw_deg=15)
             + plan_pairs(6, 'plantation', n_true=6, n_false=0, size=(320, 240),
                          max_distance=1.5, max_yaw_deg=15))
    cfg = VerifyConfig()
    return evaluate(extract_pairs(render_all(specs), cfg), cfg)


def test_nees_median_and_tail_within_the_sample_size_tolerance(records) -> None:
    values = np.array([r.nees for r in records if r.accepted and math.isfinite(r.nees)])
    n = len(values)
    assert n >= 8, f'only {n} accepted true pairs'
    lo, hi = nees_tolerance(n, 0.5, z=3.0)
    median = float(np.median(values))
    # calibrated on the tail (92nd percentile at chi2's), the median may sit below chi2's
    assert lo / 2 <= median <= hi, (median, lo, hi)
    # 95 % of chi2(6) draws lie below 12.59: allow 3 binomial sigmas for this sample size
    below = float(np.mean(values < CHI2_6_P95))
    assert below >= 0.95 - 3 * math.sqrt(0.95 * 0.05 / n)
    # the test has teeth: a covariance 10x too small or too large leaves the band
    assert not lo <= median * 10 <= hi and not lo <= median / 10 <= hi


def test_calibration_puts_the_median_at_chi2_and_undoes_a_scale_error(records) -> None:
    from dataclasses import replace

    from dad_ros.verify.estimate import calibrated_covariance, estimator

    cfg = VerifyConfig()
    k = calibrate_inflation(records, cfg)
    use = [r for r in records if r.accepted and estimator(r.method) == 'pnp']
    tuned = cfg.replace(cov_inflation=k)
    values = [r.delta @ np.linalg.solve(calibrated_covariance(r.raw_covariance, tuned), r.delta)
              for r in use]
    assert np.median(values) == pytest.approx(CHI2_6_MEDIAN, rel=0.02)
    # a noise model 25x over-confident is inflated back by about 25 (the floor takes a little)
    shrunk = [replace(r, raw_covariance=r.raw_covariance / 25) for r in records
              if r.raw_covariance is not None]
    assert 12 < calibrate_inflation(shrunk, cfg) / k < 26


def test_tail_calibration_puts_the_quantile_at_chi2_and_undoes_a_scale_error(records) -> None:
    from dataclasses import replace

    from dad_ros.sim.calibration import calibrate_tail, nees_values

    cfg = VerifyConfig()
    k = calibrate_tail(records, cfg, quantile=0.9)
    values = nees_values(records, cfg.replace(cov_inflation=k))
    assert np.quantile(values, 0.9) == pytest.approx(chi2_6_quantile(0.9), rel=0.02)
    shrunk = [replace(r, raw_covariance=r.raw_covariance / 25) for r in records
              if r.raw_covariance is not None]
    assert 12 < calibrate_tail(shrunk, cfg, quantile=0.9) / k < 26
    with pytest.raises(ValueError, match='at least 10 accepted true pairs'):
        calibrate_tail(records[:3], cfg)


def test_the_default_inflation_is_what_tail_calibration_gives_on_these_pairs(records) -> None:
    """The shipped `cov_inflation` against `calibrate_tail` on the same accepted pairs.

    If the default k0 is right, the NEES at k0 has its sample 92nd percentile inside
    `nees_tolerance(n, 0.92)`; NEES scales as 1 / k (the floor aside), so the factor
    calibration finds on these pairs, over k0, lies in that band over chi-square(6)'s 92nd
    percentile. On this fixture's 14 pairs the band is 0.64x to 3.4x (its top clipped where the
    92nd percentile of 14 draws is no longer bounded): calibration here gives 0.79x the
    default, so a default 1.5x too large fails, one too small only beyond about 4x; a tighter
    check needs the bench's hundreds of pairs (docs/testing.md).
    """
    from dad_ros.sim.calibration import TAIL_QUANTILE, calibrate_tail, nees_values

    cfg = VerifyConfig()
    n = len(nees_values(records, cfg))
    k = calibrate_tail(records, cfg, quantile=TAIL_QUANTILE)
    lo, hi = nees_tolerance(n, TAIL_QUANTILE, z=3.0)
    target = chi2_6_quantile(TAIL_QUANTILE)
    assert lo / target <= k / cfg.cov_inflation <= hi / target, (k, cfg.cov_inflation, n)
    # the resolution claimed above: these wrong defaults leave the band
    for wrong in (cfg.cov_inflation * 1.5, cfg.cov_inflation / 5.0):
        assert not lo / target <= k / wrong <= hi / target
