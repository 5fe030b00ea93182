"""Covariance inflation, calibration and the NEES statistics, on synthetic records.

The rendered pairs of test_verify_calibration cost about a second each; here the records are
drawn directly from known covariances (delta ~ N(0, s * raw)), so the factor calibration must
find is known (s) and every check costs milliseconds. Expected chi-square figures come from
scipy, not from the module's own closed form.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from dad_ros.sim.calibration import calibrate_tail, nees_values
from dad_ros.sim.evaluate import (
    CHI2_6_MEDIAN,
    CHI2_6_P95,
    PairRecord,
    calibrate_inflation,
    chi2_6_cdf,
    chi2_6_quantile,
    nees,
    nees_tolerance,
)
from dad_ros.sim.pairs import PairSpec
from dad_ros.util.se3 import OPTICAL_IN_BODY, adjoint, invert, se3_exp, se3_log
from dad_ros.verify import VerifyConfig
from dad_ros.verify.estimate import (
    Estimate,
    Verification,
    accept,
    calibrated_covariance,
    choose,
    estimator,
    reversed_estimate,
)

stats = pytest.importorskip('scipy.stats')

#: tiny floors, so the factor alone sets the covariance (the floor is tested on its own)
FLOORLESS = VerifyConfig(cov_floor_t_m=1e-9, cov_floor_r_rad=1e-12)
SCALE = 2.5  # the true factor between the raw covariances and the errors drawn


def _spd(rng: np.random.Generator) -> np.ndarray:
    """A random 6x6 covariance with correlated axes (translation ~ cm, rotation ~ mrad)."""
    a = rng.normal(size=(6, 6)) * np.array([1e-2] * 3 + [1e-3] * 3)[:, None]
    return a @ a.T + np.diag([1e-6] * 3 + [1e-8] * 3)


def _spec(kind: str = 'true') -> PairSpec:
    return PairSpec(id='p', seed=0, layout='forest', kind=kind, match=(0.0, 0.0, 0.0),
                    query=(0.5, 0.0, 0.1), match_look=0, query_look=0, noise_seed=0)


def _record(rng: np.random.Generator, scale: float = SCALE, *, kind: str = 'true',
            accepted: bool = True, method: str = 'pnp') -> PairRecord:
    raw = _spd(rng)
    delta = rng.multivariate_normal(np.zeros(6), scale * raw)
    return PairRecord(spec=_spec(kind), accepted=accepted, reason='', method=method,
                      inliers=50, matches=80, error_t=0.0, error_r=0.0, nees=math.nan,
                      raw_nees=math.nan, verify_ms=1.0, delta=delta, raw_covariance=raw)


@pytest.fixture(scope='module')
def records() -> list[PairRecord]:
    rng = np.random.default_rng(26)
    return [_record(rng) for _ in range(150)]


def _median_nees(records: list[PairRecord], k: float) -> float:
    return float(np.median([r.delta @ np.linalg.solve(k * r.raw_covariance, r.delta)
                            for r in records]))


# ------------------------------------------------------------------------ chi-square helpers


def test_chi2_6_cdf_and_quantile_match_scipy() -> None:
    for x in (0.5, 2.0, 5.348, 12.592, 30.0):
        assert chi2_6_cdf(x) == pytest.approx(stats.chi2.cdf(x, 6), abs=1e-12)
    assert chi2_6_cdf(0.0) == 0.0 and chi2_6_cdf(-3.0) == 0.0
    for p in (0.05, 0.5, 0.92, 0.95, 0.999):
        assert chi2_6_quantile(p) == pytest.approx(stats.chi2.ppf(p, 6), rel=1e-9)
    assert CHI2_6_MEDIAN == pytest.approx(stats.chi2.median(6), abs=1e-3)
    assert CHI2_6_P95 == pytest.approx(stats.chi2.ppf(0.95, 6), abs=1e-3)


def test_nees_tolerance_is_the_binomial_band_of_the_sample_quantile() -> None:
    for n, q, z in ((20, 0.5, 3.0), (150, 0.5, 2.0), (400, 0.9, 3.0)):
        half = z * math.sqrt(q * (1 - q) / n)
        lo, hi = nees_tolerance(n, q, z)
        assert lo == pytest.approx(stats.chi2.ppf(q - half, 6), rel=1e-6)
        assert hi == pytest.approx(stats.chi2.ppf(q + half, 6), rel=1e-6)
    # a band wider than [0, 1] in probability is clipped, not NaN
    lo, hi = nees_tolerance(2, 0.5, 3.0)
    assert lo == pytest.approx(stats.chi2.ppf(1e-6, 6), rel=1e-4)
    assert hi == pytest.approx(stats.chi2.ppf(1 - 1e-6, 6), rel=1e-4)
    # the default is the median at 3 sigma
    assert nees_tolerance(50) == nees_tolerance(50, 0.5, 3.0)


def test_nees_is_the_right_perturbation_error_weighted_by_the_covariance() -> None:
    rng = np.random.default_rng(3)
    est = se3_exp(rng.normal(size=6))
    cov = _spd(rng)
    delta = np.array([0.02, -0.01, 0.03, 0.004, -0.002, 0.001])
    expected = float(delta @ np.linalg.inv(cov) @ delta)
    assert nees(est, cov, est @ se3_exp(delta)) == pytest.approx(expected, rel=1e-6)
    # a left perturbation of the same size is a different error (unless est is identity)
    assert nees(est, cov, se3_exp(delta) @ est) != pytest.approx(expected, rel=1e-3)


# ---------------------------------------------------------------------- inflation and floor


def test_calibrated_covariance_is_the_methods_factor_times_raw_plus_the_floor() -> None:
    rng = np.random.default_rng(4)
    raw = _spd(rng)
    cfg = VerifyConfig(cov_inflation=1.7, kabsch_cov_inflation=4.0, cov_floor_t_m=0.01,
                       cov_floor_r_rad=0.002)
    floor = np.diag([1e-4, 1e-4, 1e-4, 4e-6, 4e-6, 4e-6])
    for method, k in (('pnp', 1.7), ('guided pnp', 1.7), ('guided kabsch', 1.7),
                      ('pnp reversed', 1.7), ('kabsch', 4.0), ('kabsch reversed', 4.0)):
        np.testing.assert_allclose(calibrated_covariance(raw, cfg, method), k * raw + floor,
                                   rtol=1e-12, atol=0)
        assert estimator(method) == ('kabsch' if k == 4.0 else 'pnp')
    np.testing.assert_allclose(calibrated_covariance(raw, cfg), 1.7 * raw + floor, rtol=1e-12)
    # a zero raw covariance still gives an invertible one: the floor
    np.testing.assert_allclose(calibrated_covariance(np.zeros((6, 6)), cfg), floor)
    assert estimator('') == 'pnp' and estimator('kabschish') == 'pnp'


def test_the_drawn_errors_are_consistent_with_their_true_scale(records) -> None:
    """The fixture itself: with the true factor the median NEES is chi-square(6)'s."""
    assert _median_nees(records, SCALE) == pytest.approx(CHI2_6_MEDIAN, rel=0.1)


# ------------------------------------------------------------------------------ calibration


def test_calibration_finds_the_scale_the_errors_were_drawn_with(records) -> None:
    k = calibrate_inflation(records, FLOORLESS)
    # defining property: the median NEES at k is chi-square(6)'s (bisection to ~1e-12)
    assert _median_nees(records, k) == pytest.approx(CHI2_6_MEDIAN, rel=1e-6)
    # on 150 draws the sample median's relative error is about 6 % (0.76 / sqrt(n)): 0.2
    # is 3 of them, and a 1.5x error lies outside
    assert k == pytest.approx(SCALE, rel=0.2)
    # it undoes a scale error of the raw covariance exactly
    shrunk = [replace(r, raw_covariance=r.raw_covariance / 8) for r in records]
    assert calibrate_inflation(shrunk, FLOORLESS) == pytest.approx(8 * k, rel=1e-6)
    # and one the other way: a factor below 1 (a noise model that over-estimates)
    grown = [replace(r, raw_covariance=r.raw_covariance * 10) for r in records]
    assert calibrate_inflation(grown, FLOORLESS) == pytest.approx(k / 10, rel=1e-6)


def test_calibration_uses_only_accepted_true_pairs_of_its_method(records) -> None:
    rng = np.random.default_rng(5)
    k = calibrate_inflation(records, FLOORLESS)
    wild = 1e4  # errors far larger than their covariance: they would drag k up
    noise = ([_record(rng, wild, kind='far') for _ in range(100)]
             + [_record(rng, wild, accepted=False) for _ in range(100)]
             + [_record(rng, wild, method='kabsch') for _ in range(100)]
             + [replace(_record(rng, wild), delta=None) for _ in range(10)]
             + [replace(_record(rng, wild), raw_covariance=None) for _ in range(10)])
    mixed = noise[::2] + records + noise[1::2]
    assert calibrate_inflation(mixed, FLOORLESS) == pytest.approx(k, rel=1e-9)
    # 'guided kabsch' and 'pnp reversed' are PnP covariances and count for pnp
    guided = [replace(r, method='guided kabsch') for r in records]
    assert calibrate_inflation(guided, FLOORLESS) == pytest.approx(k, rel=1e-9)
    # the Kabsch factor is calibrated on the Kabsch records only, through its own field
    kabsch = ([replace(r, method='kabsch reversed') for r in records]
              + [_record(rng, wild) for _ in range(50)])
    assert calibrate_inflation(kabsch, FLOORLESS, 'kabsch') == pytest.approx(k, rel=1e-9)
    with pytest.raises(ValueError, match='at least 5 accepted true pairs'):
        calibrate_inflation(records[:4] + noise, FLOORLESS)
    assert calibrate_inflation(records[:5], FLOORLESS) > 0


def test_calibration_accounts_for_the_floor(records) -> None:
    """With a floor comparable to the errors, k must be larger to keep the median (the floor
    is added after the factor, so it is not scaled)."""
    floored = VerifyConfig(cov_floor_t_m=0.01, cov_floor_r_rad=1e-3)
    k = calibrate_inflation(records, floored)
    values = [r.delta @ np.linalg.solve(calibrated_covariance(r.raw_covariance, floored),
                                        r.delta) for r in records]
    assert np.median(values) > CHI2_6_MEDIAN  # the configured 1.13 is over-confident here
    tuned = [r.delta @ np.linalg.solve(calibrated_covariance(r.raw_covariance,
                                                             floored.replace(cov_inflation=k)),
                                       r.delta) for r in records]
    assert np.median(tuned) == pytest.approx(CHI2_6_MEDIAN, rel=1e-6)
    assert k < calibrate_inflation(records, FLOORLESS)


def test_tail_calibration_puts_the_quantile_on_chi2s_and_finds_the_scale(records) -> None:
    for q in (0.5, 0.92):
        k = calibrate_tail(records, FLOORLESS, quantile=q)
        values = nees_values(records, FLOORLESS.replace(cov_inflation=k))
        assert len(values) == len(records)
        assert np.quantile(values, q) == pytest.approx(stats.chi2.ppf(q, 6), rel=1e-6)
        # the 92nd percentile of 150 draws: about 12 % relative error; 1.5x lies outside
        assert k == pytest.approx(SCALE, rel=0.3)
    # factors below 1 are found as well
    grown = [replace(r, raw_covariance=r.raw_covariance * 10) for r in records]
    assert calibrate_tail(grown, FLOORLESS, quantile=0.5) == pytest.approx(
        calibrate_tail(records, FLOORLESS, quantile=0.5) / 10, rel=1e-6)
    # the default quantile is 0.92
    assert calibrate_tail(records, FLOORLESS) == calibrate_tail(records, FLOORLESS,
                                                                quantile=0.92)
    kabsch = [replace(r, method='kabsch') for r in records]
    k = calibrate_tail(kabsch, FLOORLESS, 'kabsch', quantile=0.92)
    assert k == pytest.approx(calibrate_tail(records, FLOORLESS, quantile=0.92), rel=1e-9)
    values = nees_values(kabsch, FLOORLESS.replace(kabsch_cov_inflation=k), 'kabsch')
    assert np.quantile(values, 0.92) == pytest.approx(stats.chi2.ppf(0.92, 6), rel=1e-6)
    with pytest.raises(ValueError, match='at least 10 accepted true pairs'):
        calibrate_tail(records[:9], FLOORLESS)
    assert calibrate_tail(records[:10], FLOORLESS) > 0


def test_tail_calibration_ignores_pairs_it_must_not_use(records) -> None:
    rng = np.random.default_rng(6)
    wild = 1e4
    noise = ([_record(rng, wild, kind='alias') for _ in range(100)]
             + [_record(rng, wild, accepted=False) for _ in range(100)]
             + [_record(rng, wild, method='kabsch') for _ in range(100)]
             + [replace(_record(rng, wild), delta=None) for _ in range(5)]
             + [replace(_record(rng, wild), raw_covariance=None) for _ in range(5)])
    assert len(nees_values(noise + records, FLOORLESS)) == len(records)
    assert calibrate_tail(noise + records, FLOORLESS) == pytest.approx(
        calibrate_tail(records, FLOORLESS), rel=1e-9)


# ------------------------------------------------------------------- acceptance and reversal


def _estimate(**kw: object) -> Estimate:
    base: dict[str, object] = dict(method='pnp', T_match_query=np.eye(4),
                                   raw_covariance=np.eye(6) * 1e-4, matches=80, matches_3d=80,
                                   inliers=40, spread=0.2, agree_checked=30,
                                   agree_fraction=1.0)
    base.update(kw)
    return Estimate(**base)  # type: ignore[arg-type]


def test_accept_checks_each_threshold_at_its_boundary() -> None:
    cfg = VerifyConfig()
    assert accept(_estimate(), cfg) is None
    assert accept(_estimate(inliers=cfg.min_inliers), cfg) is None
    assert accept(_estimate(inliers=cfg.min_inliers - 1), cfg) == (
        f'too few inliers ({cfg.min_inliers - 1} < {cfg.min_inliers})')
    assert accept(_estimate(spread=cfg.min_spread), cfg) is None
    assert accept(_estimate(spread=cfg.min_spread * 0.99), cfg).startswith('inliers clustered')
    low = cfg.min_agree_fraction * 0.99
    assert accept(_estimate(agree_fraction=cfg.min_agree_fraction), cfg) is None
    assert accept(_estimate(agree_fraction=low), cfg).startswith('3-D disagreement')
    # too few checked points: the agreement is not judged
    assert accept(_estimate(agree_fraction=low, agree_checked=cfg.min_agree_checked - 1),
                  cfg) is None
    assert accept(_estimate(agree_fraction=low, agree_checked=cfg.min_agree_checked),
                  cfg).startswith('3-D disagreement')
    far = np.eye(4)
    far[:3, 3] = [0.0, 0.0, cfg.max_translation_m]
    assert accept(_estimate(T_match_query=far), cfg) is None
    far[2, 3] = cfg.max_translation_m * 1.01
    assert accept(_estimate(T_match_query=far), cfg).startswith('translation too large')
    assert accept(_estimate(raw_covariance=None), cfg) == 'degenerate geometry (no covariance)'
    assert accept(Estimate(failure='no PnP pose'), cfg) == 'no PnP pose'
    assert accept(Estimate(), cfg) == 'no pose'


def test_choose_takes_the_first_accepted_and_reports_the_plain_pnp_rejection() -> None:
    cfg = VerifyConfig()
    good_a, good_b = _estimate(method='kabsch'), _estimate()
    bad_guided = _estimate(method='guided pnp', inliers=1)
    bad_pnp = _estimate(inliers=2)
    bad_kabsch = _estimate(method='kabsch', inliers=3)
    assert choose([bad_guided, good_a, good_b], cfg) == (good_a, None)
    est, reason = choose([bad_guided, bad_pnp, bad_kabsch], cfg)
    assert est is bad_pnp and reason.startswith('too few inliers (2')
    est, reason = choose([bad_guided, bad_kabsch], cfg)
    assert est is bad_guided and reason.startswith('too few inliers (1')
    est, reason = choose([], cfg)
    assert est.T_match_query is None and reason == 'too few matches (< 4)'


def test_reversed_estimate_is_the_same_constraint_seen_from_the_other_end() -> None:
    rng = np.random.default_rng(7)
    t = se3_exp(rng.normal(size=6) * 0.5)
    raw = _spd(rng)
    est = _estimate(T_match_query=t, raw_covariance=raw, method='guided pnp')
    rev = reversed_estimate(est)
    assert rev.method == 'guided pnp reversed' and rev.inliers == est.inliers
    np.testing.assert_allclose(rev.T_match_query, invert(t), atol=1e-12)
    # draws of T_true = T Exp(d) seen from the other end have the moved covariance
    d = rng.multivariate_normal(np.zeros(6), raw, 4000)
    seen = np.array([se3_log(invert(rev.T_match_query) @ invert(t @ se3_exp(x))) for x in d])
    np.testing.assert_allclose(np.cov(seen.T), rev.raw_covariance,
                               atol=0.1 * np.abs(rev.raw_covariance).max())
    np.testing.assert_allclose(rev.raw_covariance, adjoint(t) @ raw @ adjoint(t).T, rtol=1e-9)
    assert reversed_estimate(Estimate(failure='x')).T_match_query is None
    assert reversed_estimate(_estimate(raw_covariance=None)).raw_covariance is None


def test_a_verification_in_the_base_frame_conjugates_pose_and_covariance() -> None:
    rng = np.random.default_rng(8)
    t = se3_exp(rng.normal(size=6) * 0.3)
    cov = _spd(rng)
    est = _estimate(T_match_query=t, raw_covariance=cov, rms_m=0.02)
    v = Verification(True, None, t, cov, est)
    c = OPTICAL_IN_BODY
    pose, moved = v.in_base()
    np.testing.assert_allclose(pose, c @ t @ invert(c), atol=1e-12)
    # a right perturbation in the optical frame is c Exp(d) c^-1 = Exp(Ad(c) d) in the base
    d = rng.normal(size=6) * 1e-4
    lhs = se3_log(invert(pose) @ (c @ t @ se3_exp(d) @ invert(c)))
    np.testing.assert_allclose(lhs, adjoint(c) @ d, atol=1e-10)
    np.testing.assert_allclose(moved, adjoint(c) @ cov @ adjoint(c).T, rtol=1e-9)
    edge = v.to_edge(2.0, 1.0, 7, 3, 0.9)
    assert (edge.query_stamp, edge.match_stamp, edge.query_id, edge.match_id) == (2.0, 1.0, 7, 3)
    assert (edge.inliers, edge.matches, edge.score, edge.rms) == (40, 80, 0.9, 0.02)
    np.testing.assert_allclose(edge.T_match_query, pose)
    np.testing.assert_allclose(edge.covariance, moved)
    no_rms = Verification(True, None, t, cov, _estimate(T_match_query=t))
    assert no_rms.to_edge(2.0, 1.0, 7, 3, 0.9).rms == -1.0
    with pytest.raises(ValueError, match='no pose'):
        Verification(False, 'too few inliers').in_base()


# --------------------------------------------------- the Kabsch and PnP covariance models


def test_the_3d_point_covariance_matches_the_scatter_of_fitted_poses() -> None:
    """Fit 300 noisy copies of one scene with Kabsch: the covariance `_point_covariance`
    predicts (from each fit's own residuals) whitens the scatter of the fit errors to I.

    test_verify_noise checks the same through `verify` on 150 pairs (a minute); this is the
    model alone, in a second. 300 draws: each whitened variance within 0.75-1.33, each
    correlation below 0.3 (five standard errors), so a 1.5x scale or a flipped lever-arm
    term fails.
    """
    from dad_ros.verify.estimate import _kabsch, _point_covariance

    rng = np.random.default_rng(9)
    t_true = se3_exp(np.array([0.3, -0.1, 0.5, 0.05, -0.1, 0.02]))
    xq = np.stack([rng.uniform(-4, 4, 60), rng.uniform(-2, 1.5, 60), rng.uniform(3, 10, 60)],
                  1)
    clean = xq @ t_true[:3, :3].T + t_true[:3, 3]
    sigma = 0.02
    errors, covs = [], []
    for _ in range(300):
        xm = clean + rng.normal(0, sigma, clean.shape)
        est = _kabsch(xm, xq)
        cov = _point_covariance(est, xq, xm)
        assert cov is not None
        errors.append(se3_log(invert(est) @ t_true))  # t_true = est Exp(delta)
        covs.append(cov)
    mean_cov = np.mean(covs, axis=0)
    chol = np.linalg.cholesky(mean_cov)
    white = np.linalg.solve(chol, np.array(errors).T)
    scatter = white @ white.T / len(errors)
    assert np.all((np.diag(scatter) > 0.75) & (np.diag(scatter) < 1.33)), np.diag(scatter)
    off = scatter - np.diag(np.diag(scatter))
    assert np.abs(off).max() < 0.3, off
    # four points are enough for a covariance; three are not
    assert _point_covariance(t_true, xq[:4], clean[:4]) is not None
    assert _point_covariance(t_true, xq[:3], clean[:3]) is None


def test_the_pnp_covariance_needs_four_points_in_front_of_the_camera() -> None:
    from dad_ros.data.frame import Intrinsics
    from dad_ros.verify.estimate import _PnPModel, _project, _transform

    k = Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240).matrix()
    obj = np.array([[-1.0, -0.5, 4.0], [1.2, -0.4, 5.0], [0.8, 0.9, 6.0], [-0.9, 0.7, 7.0],
                    [0.1, 0.2, 8.0]])
    t_qm = np.eye(4)
    img = _project(_transform(t_qm, obj), k)
    cfg = VerifyConfig()
    four = _PnPModel(obj[:4], img[:4], k, cfg).covariance(t_qm)
    assert four is not None and np.all(np.linalg.eigvalsh(four) > 0)
    assert _PnPModel(obj[:3], img[:3], k, cfg).covariance(t_qm) is None
    behind = t_qm.copy()
    behind[2, 3] = -6.5  # the nearest points end up behind the query camera
    assert _PnPModel(obj, img, k, cfg).covariance(behind) is None


def test_a_verification_without_a_covariance_has_no_pose_in_the_base_frame() -> None:
    with pytest.raises(ValueError, match='no pose'):
        Verification(True, None, np.eye(4), None).in_base()


def _information(eig: list[float]) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(10).normal(size=(6, 6)))
    return q @ np.diag(eig) @ q.T


def test_degenerate_information_gives_no_covariance_at_any_scale() -> None:
    from dad_ros.verify.estimate import _covariance_from_information

    for scale in (1e-12, 1.0, 1e6):  # relative to the largest eigenvalue, whatever the units
        good = _information([s * scale for s in (2e-6, 1, 1, 1, 1, 1000)])
        cov = _covariance_from_information(good, 0.5)
        assert cov is not None
        np.testing.assert_allclose(cov, 0.5 * np.linalg.inv(good), rtol=1e-6)
        np.testing.assert_array_equal(cov, cov.T)
        # 1e-7 of the largest: degenerate, even though the second largest is 1000x smaller
        assert _covariance_from_information(
            _information([s * scale for s in (1e-7, 1, 1, 1, 1, 1000)]), 0.5) is None
        # one flat direction is enough, however well the other five are measured
        assert _covariance_from_information(
            _information([s * scale for s in (0.0, 1, 1, 1, 1, 1)]), 0.5) is None
    assert _covariance_from_information(np.full((6, 6), np.nan), 1.0) is None


def test_choose_reports_the_first_plain_pnp_rejection() -> None:
    """Both directions can report a plain 'pnp' (the reverse one's "too few matches"): the
    forward one is shown."""
    cfg = VerifyConfig()
    forward, backward = _estimate(inliers=2), _estimate(inliers=3)
    est, reason = choose([forward, _estimate(method='kabsch', inliers=1), backward], cfg)
    assert est is forward and reason.startswith('too few inliers (2')


def test_the_pnp_covariance_matches_the_scatter_of_refined_poses() -> None:
    """As the Kabsch test above, for the PnP noise model: 300 scenes drawn with exactly its
    noise (both keypoints, the match depth), refined by `_PnPModel.refine`; its covariance
    whitens the scatter of the pose errors to I (same bounds and reasons)."""
    from dad_ros.data.frame import Intrinsics
    from dad_ros.verify.estimate import _PnPModel, _project, _transform

    intr = Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)
    k = intr.matrix()
    cfg = VerifyConfig()
    rng = np.random.default_rng(11)
    t_mq = se3_exp(np.array([0.3, -0.05, 0.4, 0.0, 0.1, 0.0]))  # X_match = t_mq @ X_query
    t_qm = invert(t_mq)
    n = 60
    xm = np.stack([rng.uniform(-4, 4, n), rng.uniform(-2, 1.5, n), rng.uniform(3, 10, n)], 1)
    xq = _transform(t_qm, xm)
    errors, covs = [], []
    for _ in range(300):
        pm = _project(xm, k) + rng.normal(0, cfg.pixel_sigma, (n, 2))
        depth = xm[:, 2] + rng.normal(0, 1, n) * cfg.depth_sigma_rel2 * xm[:, 2] ** 2
        ray = np.stack([(pm[:, 0] - intr.cx) / intr.fx, (pm[:, 1] - intr.cy) / intr.fy,
                        np.ones(n)], 1)
        pq = _project(xq, k) + rng.normal(0, cfg.pixel_sigma, (n, 2))
        model = _PnPModel(ray * depth[:, None], pq, k, cfg)
        est = model.refine(t_qm)
        cov = model.covariance(est)
        assert cov is not None
        errors.append(se3_log(est @ t_mq))  # T_match_query_true = inv(est) Exp(delta)
        covs.append(cov)
    chol = np.linalg.cholesky(np.mean(covs, axis=0))
    white = np.linalg.solve(chol, np.array(errors).T)
    scatter = white @ white.T / len(errors)
    assert np.all((np.diag(scatter) > 0.75) & (np.diag(scatter) < 1.33)), np.diag(scatter)
    off = scatter - np.diag(np.diag(scatter))
    assert np.abs(off).max() < 0.3, off
