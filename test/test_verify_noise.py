"""Covariance scale against known noise: the NEES of verified poses over many generated pairs.

Each pair is drawn with exactly the noise the covariance model assumes (keypoint positions,
depth along the match camera's ray for PnP; isotropic 3-D point noise for the Kabsch
fallback), so with an inflation of 1 the NEES follows chi-square(6): mean 6. On 150 pairs the
sample mean's standard error is sqrt(12 / 150) = 0.28, so a covariance 1.5x too large (mean 4)
or too small (mean 9) lies more than 7 standard errors outside the band asserted here.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dad_ros.data.frame import Intrinsics
from dad_ros.util.se3 import invert, make_transform, se3_log
from dad_ros.verify import Features, VerifyConfig, verify

K = Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)
PAIRS = 150
#: the mean NEES of a calibrated covariance: 6 +- ~4 standard errors of a 150-pair mean
BAND = (5.0, 7.2)


def _project(x: np.ndarray) -> np.ndarray:
    return np.stack([K.fx * x[:, 0] / x[:, 2] + K.cx, K.fy * x[:, 1] / x[:, 2] + K.cy], 1)


def _backproject(pixels: np.ndarray, depth: np.ndarray) -> np.ndarray:
    x = (pixels[:, 0] - K.cx) / K.fx
    y = (pixels[:, 1] - K.cy) / K.fy
    return np.stack([x * depth, y * depth, depth], 1)


def _truth(rng: np.random.Generator) -> np.ndarray:
    yaw = rng.uniform(-0.15, 0.15)
    return make_transform([rng.uniform(-0.6, 0.6), rng.uniform(-0.1, 0.1),
                           rng.uniform(-0.8, 0.8)], [0.0, math.sin(yaw / 2), 0.0,
                                                     math.cos(yaw / 2)])


def _scene(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T_match_query, match-frame points, the same points in the query frame), noise-free."""
    t_mq = _truth(rng)
    xm = np.stack([rng.uniform(-4, 4, n), rng.uniform(-2, 1.5, n), rng.uniform(3, 10, n)], 1)
    xq = xm @ invert(t_mq)[:3, :3].T + invert(t_mq)[:3, 3]
    return t_mq, xm, xq


def _pnp_pair(rng: np.random.Generator, cfg: VerifyConfig,
              n: int = 80) -> tuple[Features, Features, np.ndarray]:
    """Keypoints and match depth perturbed exactly as the PnP noise model says."""
    t_mq, xm, xq = _scene(rng, n)
    sigma = cfg.pixel_sigma
    pm = _project(xm) + rng.normal(0, sigma, (n, 2))
    depth = xm[:, 2] + rng.normal(0, 1, n) * cfg.depth_sigma_rel2 * xm[:, 2] ** 2
    pq = _project(xq) + rng.normal(0, sigma, (n, 2))
    desc = rng.integers(0, 256, (n, 128))
    query = Features(pq, desc, xq, K)
    match = Features(pm, desc, _backproject(pm, depth), K)
    return query, match, t_mq


def _kabsch_pair(rng: np.random.Generator, sigma: float,
                 n: int = 80) -> tuple[Features, Features, np.ndarray]:
    """3-D points with isotropic noise on both sides; the query keypoints are scrambled, so
    PnP finds no pose and the 3-D/3-D fallback answers."""
    t_mq, xm, xq = _scene(rng, n)
    pq = np.stack([rng.uniform(0, K.width, n), rng.uniform(0, K.height, n)], 1)
    desc = rng.integers(0, 256, (n, 128))
    query = Features(pq, desc, xq + rng.normal(0, sigma, (n, 3)), K)
    match = Features(_project(xm), desc, xm + rng.normal(0, sigma, (n, 3)), K)
    return query, match, t_mq


def _nees(t_est: np.ndarray, cov: np.ndarray, truth: np.ndarray) -> float:
    """Right-perturbation error of the estimate (t_est = truth Exp(xi)), weighted by cov."""
    xi = se3_log(invert(truth) @ t_est)
    return float(xi @ np.linalg.solve(cov, xi))


def _values(pairs, cfg: VerifyConfig, method: str) -> np.ndarray:
    out = []
    for query, match, truth in pairs:
        result = verify(query, match, cfg)
        assert result.accepted, result.reason
        assert result.estimate is not None and result.estimate.method == method
        out.append(_nees(result.T_match_query, result.covariance, truth))
    return np.array(out)


def _assert_calibrated(values: np.ndarray) -> None:
    mean = float(values.mean())
    assert BAND[0] <= mean <= BAND[1], f'mean NEES {mean:.2f} outside {BAND}'
    # a 1.5x scale error in either direction leaves the band (NEES scales as 1 / scale)
    assert not BAND[0] <= mean / 1.5 <= BAND[1] and not BAND[0] <= mean * 1.5 <= BAND[1]
    # and the spread is chi-square(6)'s, not one of a few outliers: median near 5.35
    assert 4.3 <= float(np.median(values)) <= 6.5


# Tiny floors: they would otherwise dominate this low-noise geometry. No guided re-matching:
# these pairs test the covariance of the first PnP / Kabsch estimate with exactly known
# correspondences (test_verify_guided covers the guided estimate).
FLOORLESS = dict(cov_floor_t_m=1e-6, cov_floor_r_rad=1e-8, guided=False)


@pytest.fixture(scope='module')
def pnp_pairs():
    rng = np.random.default_rng(2026)
    cfg = VerifyConfig()
    return [_pnp_pair(rng, cfg) for _ in range(PAIRS)]


@pytest.fixture(scope='module')
def kabsch_pairs():
    rng = np.random.default_rng(2027)
    return [_kabsch_pair(rng, sigma=0.02) for _ in range(PAIRS)]


def test_the_pnp_noise_model_covariance_matches_known_keypoint_and_depth_noise(
        pnp_pairs) -> None:
    # cov_inflation 1: the raw noise model alone must explain the drawn noise
    cfg = VerifyConfig(cov_inflation=1.0, kabsch_fallback=False, **FLOORLESS)
    _assert_calibrated(_values(pnp_pairs, cfg, 'pnp'))


def test_the_pnp_inflation_scales_the_nees_inversely(pnp_pairs) -> None:
    cfg = VerifyConfig(cov_inflation=2.0, kabsch_fallback=False, **FLOORLESS)
    mean = float(_values(pnp_pairs[:50], cfg, 'pnp').mean())
    assert 2.2 <= mean <= 3.8  # 6 / 2, within the 50-pair mean's +-4 standard errors (0.5)


def test_the_kabsch_fallback_covariance_and_its_own_inflation_match_known_point_noise(
        kabsch_pairs) -> None:
    # the fallback is scaled by kabsch_cov_inflation, never by the PnP factor (set far off)
    cfg = VerifyConfig(kabsch_cov_inflation=1.0, cov_inflation=5.0, **FLOORLESS)
    _assert_calibrated(_values(kabsch_pairs, cfg, 'kabsch'))
    doubled = cfg.replace(kabsch_cov_inflation=2.0)
    mean = float(_values(kabsch_pairs[:50], doubled, 'kabsch').mean())
    assert 2.2 <= mean <= 3.8
