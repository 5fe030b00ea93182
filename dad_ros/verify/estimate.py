"""Geometric verification of one loop-closure candidate: match, PnP RANSAC, checks, covariance.

Frames: a = the match (map) keyframe, b = the query. The result `T_match_query` is the pose of
the query camera in the match camera's frame, `X_match = T_match_query @ X_query`, in camera
optical frames (z forward, x right, y down), metres. Its covariance is over
`delta = (rho, phi)` with `T_true = T_match_query @ se3_exp(delta)`: a right perturbation in
the query frame, translation first (REP 103 order). `in_base` conjugates both into the robot
base frame with the static `camera_to_base` transform.

Pipeline: k=2 nearest neighbours with Lowe's ratio and a mutual check; PnP RANSAC from the
match keyframe's 3-D points to the query's pixels; Levenberg-Marquardt refinement on the
inliers; a 3-D agreement check where the query has depth; acceptance (inlier count, inlier
spread in the image, translation bound); when PnP gives nothing acceptable, 3-point 3-D/3-D
(Kabsch) RANSAC on the matches with depth on both sides. Degenerate input (black or
textureless images, no valid depth, fewer than 4 matches) is a rejection with a reason, never
an exception, a NaN pose or a singular covariance.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dad_ros.util.se3 import OPTICAL_IN_BODY, adjoint, gauss_newton, invert
from dad_ros.verify import essential as ess
from dad_ros.verify.config import VerifyConfig
from dad_ros.verify.edge import LoopEdge
from dad_ros.verify.features import Features
from dad_ros.verify.guided import guided_matches

#: Median of chi-square with 3 degrees of freedom: the squared norm of a 3-D Gaussian error,
#: so median / this = per-axis variance, robust to leftover outliers.
CHI2_MEDIAN_3 = 2.3660


@dataclass(frozen=True, eq=False)
class Estimate:
    """One pose hypothesis with the measurements acceptance looks at (before any threshold).

    Attributes:
        method: 'pnp' or 'kabsch'; '' when no pose could be computed.
        failure: why no pose was computed (None when `T_match_query` is set).
        T_match_query: 4x4, optical frames (see the module docstring), or None.
        raw_covariance: 6x6 residual covariance before inflation and flooring, or None.
        matches: putative matches (ratio + mutual); matches_3d: those with match-side depth.
        inliers: inlier count of the final pose.
        spread: smaller std of the inlier pixels in the query image, normalised by its size,
            with `VerifyConfig.spread_trim` of them left out (`inlier_spread`).
        pixels: the inliers' query pixels [inliers, 2] (what the spread is measured on).
        agree_checked: inliers whose query pixel has depth too.
        agree_fraction: fraction of those whose 3-D points agree (1.0 when none checked).
        rms_px: RMS reprojection error of the inliers, pixels.
        rms_m: RMS 3-D residual of the agreeing inliers, metres (NaN without query depth).

    """

    method: str = ''
    failure: str | None = None
    T_match_query: NDArray[np.float64] | None = None  # noqa: N815 (frame names are the point)
    raw_covariance: NDArray[np.float64] | None = None
    matches: int = 0
    matches_3d: int = 0
    inliers: int = 0
    spread: float = 0.0
    pixels: NDArray[np.float64] | None = None
    agree_checked: int = 0
    agree_fraction: float = 1.0
    rms_px: float = math.nan
    rms_m: float = math.nan


@dataclass(frozen=True, eq=False)
class Verification:
    """The verdict on one candidate.

    Attributes:
        accepted: whether the candidate is a verified loop closure.
        reason: why it was rejected (None when accepted); the text before ' (' is a stable
            key for counting.
        T_match_query: 4x4 pose of the query in the match's frame, optical frames, metres;
            None when rejected.
        covariance: 6x6 covariance of that pose (right perturbation, query frame, translation
            first), calibrated and floored; None when rejected.
        estimate: the measurements behind the verdict (also for rejected candidates).

    """

    accepted: bool
    reason: str | None
    T_match_query: NDArray[np.float64] | None = None  # noqa: N815
    covariance: NDArray[np.float64] | None = None
    estimate: Estimate = field(default_factory=Estimate)

    @property
    def inliers(self) -> int:
        """Inlier count of the pose (0 when none was computed)."""
        return self.estimate.inliers

    @property
    def matches(self) -> int:
        """Putative feature matches."""
        return self.estimate.matches

    @property
    def reason_key(self) -> str:
        """The reason without its figures ('' when accepted)."""
        return (self.reason or '').split(' (')[0]

    def in_base(self, camera_to_base: ArrayLike = OPTICAL_IN_BODY,
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(T_match_query, covariance) in the robot base frame.

        `camera_to_base` is the pose of the optical frame in the base frame (C). The loop
        becomes `C @ T @ C^-1`; the right-perturbation covariance moves with the adjoint of C.

        Raises:
            ValueError: the candidate was rejected (there is no pose to convert).

        """
        if self.T_match_query is None or self.covariance is None:
            raise ValueError(f'a rejected candidate has no pose ({self.reason})')
        c = np.asarray(camera_to_base, dtype=np.float64)
        ad = adjoint(c)
        return c @ self.T_match_query @ invert(c), ad @ self.covariance @ ad.T

    def to_edge(self, query_stamp: float, match_stamp: float, query_id: int, match_id: int,
                score: float, camera_to_base: ArrayLike = OPTICAL_IN_BODY) -> LoopEdge:
        """The verified loop as a `LoopEdge` in the base frame."""
        t, cov = self.in_base(camera_to_base)
        rms = self.estimate.rms_m
        return LoopEdge(query_stamp=query_stamp, match_stamp=match_stamp, query_id=query_id,
                        match_id=match_id, T_match_query=t, covariance=cov,
                        inliers=self.inliers, matches=self.matches, score=score,
                        rms=rms if math.isfinite(rms) else -1.0)


# ------------------------------------------------------------------------------- matching


def _float_descriptors(features: Features, root: bool = False
                       ) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    desc = features.descriptors.astype(np.float32)
    if root:  # RootSIFT: sqrt of the L1-normalised descriptor (unit L2 norm)
        desc = np.sqrt(desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-6))
    return desc, np.einsum('ij,ij->i', desc, desc)


def descriptor_distances(query: Features, match: Features, root_sift: bool = False,
                         ) -> NDArray[np.float32]:
    """[query, match] squared SIFT (or RootSIFT) distances (float32, one BLAS product)."""
    dq, nq = _float_descriptors(query, root_sift)
    dm, nm = _float_descriptors(match, root_sift)
    dist = dq @ dm.T
    dist *= -2.0
    dist += nq[:, None]
    dist += nm[None, :]
    return dist


def match_features(query: Features, match: Features, ratio: float = VerifyConfig.ratio,
                   mutual: bool = VerifyConfig.mutual,
                   distances: NDArray[np.float32] | None = None
                   ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Indices (query_idx, match_idx) of putative matches: ratio test and mutual check.

    The defaults are `VerifyConfig`'s (what `verify` uses). `distances` (from
    `descriptor_distances`, left unchanged) saves computing them again.

    One distance matrix serves both directions (a BLAS product), cheaper than two brute-force
    kNN passes.
    """
    n_q, n_m = len(query), len(match)
    if n_q < 2 or n_m < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    dist = descriptor_distances(query, match) if distances is None else distances
    rows = np.arange(n_q)
    best = dist.argmin(axis=1)
    d1 = dist[rows, best].copy()
    if mutual:  # column minima, not argmin: numpy's argmin down columns is 20x slower
        keep = d1 <= dist.min(axis=0)[best]
    dist[rows, best] = np.inf
    d2 = dist.min(axis=1)
    dist[rows, best] = d1  # leave the matrix as it was (guided matching reads it)
    # squared distances: a ratio on distances is its square on squared distances
    ratio_ok = d1 < (ratio * ratio) * np.maximum(d2, 1e-12)
    keep = keep & ratio_ok if mutual else ratio_ok
    q_idx, m_idx = rows[keep], best[keep]
    # SIFT repeats a keypoint once per dominant orientation (~14 % of keypoints here): keep one
    # match per (query location, match location), else one surface patch counts as several
    # independent inliers and the covariance shrinks
    key = np.concatenate([np.rint(query.keypoints[q_idx] * 4),
                          np.rint(match.keypoints[m_idx] * 4)], axis=1).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    first.sort()
    return q_idx[first], m_idx[first]


# ----------------------------------------------------------------------------- geometry


def _project(points: NDArray[np.float64], k: NDArray[np.float64]) -> NDArray[np.float64]:
    z = points[:, 2]
    safe = np.where(np.abs(z) > 1e-9, z, 1e-9)
    return np.stack([k[0, 0] * points[:, 0] / safe + k[0, 2],
                     k[1, 1] * points[:, 1] / safe + k[1, 2]], axis=1)


def _transform(t: NDArray[np.float64], points: NDArray[np.float64]) -> NDArray[np.float64]:
    return points @ t[:3, :3].T + t[:3, 3]


def _smallest_eigenvalue(a: NDArray[np.float64], b: NDArray[np.float64], c: NDArray[np.float64]
                         ) -> NDArray[np.float64]:
    """Smaller eigenvalue of symmetric 2x2 matrices [[a, b], [b, c]] (arrays, closed form)."""
    return 0.5 * (a + c) - np.sqrt(0.25 * (a - c) ** 2 + b ** 2)


def inlier_spread(pixels: NDArray[np.float64], width: int, height: int, trim: int = 0) -> float:
    """Smaller std of the pixels (normalised by the image size) once `trim` are left out.

    The left-out pixels are the ones whose removal shrinks the spread most, one at a time
    (greedy; each step evaluates every leave-one-out covariance in closed form). Inliers on
    one trunk form a line in the image, and one or two coincidental inliers elsewhere made that
    line look spread (a wrong pose with 12 inliers on a trunk passed at spread 0.11); with
    `trim` of them left out the line is measured as the line it is.
    """
    pts = pixels / np.array([width, height], dtype=np.float64)
    for _ in range(trim):
        n = len(pts)
        if n < 4:
            return 0.0
        total, outer = pts.sum(axis=0), pts.T @ pts
        mean = (total[None, :] - pts) / (n - 1)                 # mean without point i
        sxx = outer[0, 0] - pts[:, 0] ** 2 - (n - 1) * mean[:, 0] ** 2
        syy = outer[1, 1] - pts[:, 1] ** 2 - (n - 1) * mean[:, 1] ** 2
        sxy = outer[0, 1] - pts[:, 0] * pts[:, 1] - (n - 1) * mean[:, 0] * mean[:, 1]
        pts = np.delete(pts, int(np.argmin(_smallest_eigenvalue(sxx, sxy, syy))), axis=0)
    if len(pts) < 3:
        return 0.0
    cov = np.cov(pts.T)
    return float(math.sqrt(max(float(_smallest_eigenvalue(cov[0, 0], cov[0, 1], cov[1, 1])),
                               0.0)))


class _PnPModel:
    """The reprojection residuals of a PnP pose with each inlier's noise, for weighted GN.

    Noise model per inlier: the query keypoint's position (pixel_sigma px), the match
    keypoint's (pixel_sigma px, seen from the query scaled by the depth ratio) and the match
    point's depth (sigma_z = depth_sigma_rel2 * Z^2, along the match camera's ray), all
    propagated to the query image. Far points, whose depth is noisy, count for less; the
    covariance below is this model's, not a uniform pixel noise's.
    """

    def __init__(self, obj: NDArray[np.float64], img: NDArray[np.float64], k: NDArray[np.float64],
                 cfg: VerifyConfig):
        self.obj, self.img, self.k = obj, img, k
        self.ray = obj / obj[:, 2:3]
        self.sigma_z = cfg.depth_sigma_rel2 * obj[:, 2] ** 2
        self.pixel2 = cfg.pixel_sigma ** 2

    def linearise(self, t_qm: NDArray[np.float64]
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]] | None:
        """(residuals [n, 2], Jacobians [n, 2, 6] of a left update of T_qm, weights [n, 2, 2])."""
        xq = _transform(t_qm, self.obj)
        z = xq[:, 2]
        if np.any(z <= 1e-6):
            return None
        fx, fy = self.k[0, 0], self.k[1, 1]
        dpi = np.zeros((len(xq), 2, 3))
        dpi[:, 0, 0] = fx / z
        dpi[:, 0, 2] = -fx * xq[:, 0] / z ** 2
        dpi[:, 1, 1] = fy / z
        dpi[:, 1, 2] = -fy * xq[:, 1] / z ** 2
        # T_qm <- Exp(xi) T_qm moves x_q by rho + phi x x_q = rho - [x_q]x phi
        dx = np.zeros((len(xq), 3, 6))
        dx[:, :, :3] = np.eye(3)
        dx[:, :, 3:] = -_skews(xq)
        jac = dpi @ dx
        e = _project(xq, self.k) - self.img
        g = (dpi @ (self.ray @ t_qm[:3, :3].T)[:, :, None])[:, :, 0]       # d e / d Z_m
        depth_ratio2 = (self.obj[:, 2] / z) ** 2
        cov = (self.pixel2 * (1.0 + depth_ratio2))[:, None, None] * np.eye(2)
        cov = cov + (self.sigma_z ** 2)[:, None, None] * (g[:, :, None] * g[:, None, :])
        det = cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] * cov[:, 1, 0]
        weights = np.empty_like(cov)
        weights[:, 0, 0] = cov[:, 1, 1] / det
        weights[:, 1, 1] = cov[:, 0, 0] / det
        weights[:, 0, 1] = weights[:, 1, 0] = -cov[:, 0, 1] / det
        return e, jac, weights

    def normal_equations(self, t_qm: NDArray[np.float64]
                         ) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """(J^T W J, J^T W e) at T_qm, for a left update; None where it cannot be linearised."""
        lin = self.linearise(t_qm)
        if lin is None:
            return None
        e, jac, w = lin
        jw = np.einsum('nij,nik->njk', jac, w)                     # J^T W per point
        return np.einsum('njk,nkl->jl', jw, jac), np.einsum('njk,nk->j', jw, e)

    def refine(self, t_qm: NDArray[np.float64], iterations: int = 5) -> NDArray[np.float64]:
        """Weighted Gauss-Newton from a RANSAC / LM pose (stops early when the step is tiny)."""
        return gauss_newton(t_qm, self.normal_equations, iterations)

    def covariance(self, t_qm: NDArray[np.float64]) -> NDArray[np.float64] | None:
        """Covariance of the pose under the noise model (the same for T_match_query, right).

        A left update xi of T_qm is a right update -xi of T_match_query = T_qm^-1, so the
        6x6 carries over unchanged.
        """
        lin = self.linearise(t_qm)
        if lin is None or len(self.obj) < 4:
            return None
        _, jac, w = lin
        info = np.einsum('nij,nik,nkl->jl', jac, w, jac)
        return _covariance_from_information(info, 1.0)


def _skews(v: NDArray[np.float64]) -> NDArray[np.float64]:
    out = np.zeros((len(v), 3, 3))
    out[:, 0, 1], out[:, 0, 2] = -v[:, 2], v[:, 1]
    out[:, 1, 0], out[:, 1, 2] = v[:, 2], -v[:, 0]
    out[:, 2, 0], out[:, 2, 1] = -v[:, 1], v[:, 0]
    return out


def _point_covariance(t_match_query: NDArray[np.float64], xq: NDArray[np.float64],
                      xm: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """sigma^2 (J^T J)^-1 of the 3-D residuals R X_q + t - X_m, J = [R, -R [X_q]x]."""
    if len(xq) < 4:
        return None
    r = _transform(t_match_query, xq) - xm
    sigma2 = float(np.median(np.einsum('ij,ij->i', r, r))) / CHI2_MEDIAN_3
    rot = t_match_query[:3, :3]
    jac = np.zeros((len(xq), 3, 6))
    jac[:, :, :3] = rot
    jac[:, :, 3:] = -rot @ _skews(xq)
    info = np.einsum('nij,nik->jk', jac, jac)
    return _covariance_from_information(info, max(sigma2, 1e-8))


def _covariance_from_information(info: NDArray[np.float64], sigma2: float
                                 ) -> NDArray[np.float64] | None:
    if not np.all(np.isfinite(info)):
        return None
    eig = np.linalg.eigvalsh(info)
    if eig[0] <= 1e-9 * max(eig[-1], 1e-300):
        return None  # degenerate geometry (collinear points): no honest covariance
    cov = sigma2 * np.linalg.inv(info)
    return 0.5 * (cov + cov.T)


def _triples(rng: np.random.Generator, n: int, count: int) -> NDArray[np.int64]:
    """[count, 3] uniformly drawn index triples of distinct values in [0, n), vectorised.

    The second index is drawn from n - 1 values and shifted past the first, the third from
    n - 2 values and shifted past both (smaller first): every ordered triple is equally likely,
    as with `rng.choice(n, 3, replace=False)` per row, without a Python loop.
    """
    a = rng.integers(0, n, count)
    b = rng.integers(0, n - 1, count)
    b += b >= a
    c = rng.integers(0, n - 2, count)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    c += c >= lo
    c += c >= hi
    return np.stack([a, b, c], axis=1)


def _kabsch(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Batched least-squares rotation+translation with a_i ~ R b_i + t ([..., n, 3] each)."""
    ca, cb = a.mean(axis=-2, keepdims=True), b.mean(axis=-2, keepdims=True)
    h = np.swapaxes(b - cb, -1, -2) @ (a - ca)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2)))
    fix = np.ones(u.shape[:-2] + (3,))
    fix[..., 2] = d
    rot = np.swapaxes(vt, -1, -2) @ (fix[..., :, None] * np.swapaxes(u, -1, -2))
    t = ca[..., 0, :] - (rot @ cb[..., 0, :, None])[..., 0]
    out = np.zeros(u.shape[:-2] + (4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


# ------------------------------------------------------------------------------ estimation


class _Context:
    """The putative matches of one (query, match) pair and their geometry."""

    def __init__(self, query: Features, match: Features, cfg: VerifyConfig,
                 pairs: tuple[NDArray[np.int64], NDArray[np.int64]] | None = None,
                 distances: NDArray[np.float32] | None = None) -> None:
        self.query, self.match, self.cfg = query, match, cfg
        self.distances = distances
        if pairs is None and len(query) >= 2 and len(match) >= 2:
            if self.distances is None:
                self.distances = descriptor_distances(query, match, cfg.root_sift)
            pairs = match_features(query, match, cfg.ratio, cfg.mutual, self.distances)
        if pairs is None:
            pairs = (np.zeros(0, np.int64), np.zeros(0, np.int64))
        self.q_idx: NDArray[np.int64] = pairs[0]
        self.m_idx: NDArray[np.int64] = pairs[1]
        has_m = match.has_depth[self.m_idx]
        self.q3, self.m3 = self.q_idx[has_m], self.m_idx[has_m]
        self.k = query.intrinsics.matrix()

    def finish(self, method: str, t_match_query: NDArray[np.float64], inl: NDArray[np.int64],
               raw_cov: NDArray[np.float64] | None) -> Estimate:
        """Measurements of a pose given inlier positions into (q3, m3)."""
        cfg, q, m = self.cfg, self.query, self.match
        qi, mi = self.q3[inl], self.m3[inl]
        xm = m.points[mi].astype(np.float64)
        img = q.keypoints[qi].astype(np.float64)
        t_qm = invert(t_match_query)
        e = _project(_transform(t_qm, xm), self.k) - img
        rms_px = float(math.sqrt(np.mean(np.einsum('ij,ij->i', e, e)))) if len(e) else math.nan
        q_depth = q.has_depth[qi]
        checked = int(q_depth.sum())
        fraction, rms_m = 1.0, math.nan
        if checked:
            xq = q.points[qi[q_depth]].astype(np.float64)
            r = np.linalg.norm(_transform(t_match_query, xq) - xm[q_depth], axis=1)
            limit = cfg.agree_dist_m + cfg.agree_dist_rel * xm[q_depth, 2]
            agree = r < limit
            fraction = float(agree.mean())
            if agree.any():
                rms_m = float(math.sqrt(np.mean(r[agree] ** 2)))
        return Estimate(method=method, T_match_query=t_match_query, raw_covariance=raw_cov,
                        matches=len(self.q_idx), matches_3d=len(self.q3), inliers=len(qi),
                        spread=inlier_spread(img, q.intrinsics.width, q.intrinsics.height,
                                             cfg.spread_trim), pixels=img,
                        agree_checked=checked, agree_fraction=fraction, rms_px=rms_px,
                        rms_m=rms_m)

    def failed(self, method: str, why: str) -> Estimate:
        return Estimate(method=method, failure=why, matches=len(self.q_idx),
                        matches_3d=len(self.q3))

    def pnp(self) -> Estimate:
        """PnP RANSAC (match 3-D -> query pixels), LM refinement, residual covariance."""
        import cv2

        cfg = self.cfg
        n = len(self.q3)
        if n < max(4, cfg.min_inliers):
            return self.failed('pnp', f'too few 3-D matches ({n} < {max(4, cfg.min_inliers)})')
        obj = np.ascontiguousarray(self.match.points[self.m3], dtype=np.float64)
        img = np.ascontiguousarray(self.query.keypoints[self.q3], dtype=np.float64)
        flags = cv2.USAC_MAGSAC if cfg.pnp_method == 'magsac' else cv2.SOLVEPNP_SQPNP
        try:
            ok, rvec, tvec, inl = cv2.solvePnPRansac(
                obj, img, self.k, None, iterationsCount=cfg.ransac_iterations,
                reprojectionError=cfg.reproj_px, confidence=cfg.confidence, flags=flags)
        except cv2.error:
            ok, inl = False, None
        if not ok or inl is None or len(inl) < 4:
            return self.failed('pnp', 'no PnP pose')
        inl = np.asarray(inl, dtype=np.intp).ravel()  # OpenCV types it as Mat | ndarray
        try:
            rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], self.k, None, rvec, tvec)
        except cv2.error:
            pass
        rot, _ = cv2.Rodrigues(rvec)
        t_qm = np.eye(4)
        t_qm[:3, :3] = rot
        t_qm[:3, 3] = tvec.ravel()
        for _ in range(2):  # weighted refinement, then re-select the inliers at that pose
            model = _PnPModel(obj[inl], img[inl], self.k, cfg)
            t_qm = model.refine(t_qm)
            xq = _transform(t_qm, obj)
            err = np.linalg.norm(_project(xq, self.k) - img, axis=1)
            new = np.nonzero((err < cfg.reproj_px) & (xq[:, 2] > 0))[0]
            if len(new) < 4 or np.array_equal(new, inl):
                break
            inl = new
        if not np.all(np.isfinite(t_qm)):
            return self.failed('pnp', 'no PnP pose')
        raw = _PnPModel(obj[inl], img[inl], self.k, cfg).covariance(t_qm)
        return self.finish('pnp', invert(t_qm), inl, raw)

    def guided(self, first: Estimate) -> Estimate:
        """PnP again on matches searched around the projections of `first`'s pose."""
        cfg = self.cfg
        if (first.T_match_query is None or first.inliers < cfg.guided_min_inliers
                or first.spread < cfg.guided_min_spread):
            return self.failed('guided', 'no first pose to guide matching')
        pairs = guided_matches(self.query, self.match, invert(first.T_match_query), self.k,
                               cfg.guided_window_px, cfg.guided_ratio, self.distances)
        est = _Context(self.query, self.match, cfg, pairs).pnp()
        return dataclasses.replace(est, method=f'guided {first.method}')

    def essential(self) -> Estimate:
        """A pose from the essential matrix of every match, scaled by either side's depth.

        That pose only guides re-matching in both images (`rematch_two_sided`), when the
        essential matrix' own inliers pass the `guided_*` gates; the estimate is the two-sided
        RANSAC on the re-matched set.
        """
        cfg, q, m = self.cfg, self.query, self.match
        if len(self.q_idx) < max(5, cfg.min_inliers):
            return self.failed('essential', f'too few matches ({len(self.q_idx)} < '
                                            f'{max(5, cfg.min_inliers)})')
        k_m = m.intrinsics.matrix()
        px_m = m.keypoints[self.m_idx].astype(np.float64)
        px_q = q.keypoints[self.q_idx].astype(np.float64)
        rel = ess.relative_pose(px_m, px_q, k_m, self.k, cfg.essential_px, cfg.confidence,
                                cfg.essential_iterations)
        if rel is None:
            return self.failed('essential', 'no essential matrix')
        t_qm, e_inl = rel
        scale, votes = ess.metric_scale(
            t_qm, ess.normalised(px_m[e_inl], k_m), ess.normalised(px_q[e_inl], self.k),
            m.points[self.m_idx[e_inl], 2].astype(np.float64),
            q.points[self.q_idx[e_inl], 2].astype(np.float64), cfg.essential_parallax_deg)
        if votes < cfg.essential_min_depths:
            return self.failed('essential', f'too few depths for the scale ({votes} < '
                                            f'{cfg.essential_min_depths})')
        t_qm[:3, 3] *= scale
        spread = inlier_spread(px_q[e_inl], q.intrinsics.width, q.intrinsics.height,
                               cfg.spread_trim)
        if e_inl.sum() < cfg.guided_min_inliers or spread < cfg.guided_min_spread:
            return self.failed('essential', f'essential inliers clustered or few '
                                            f'({int(e_inl.sum())}, spread {spread:.3f})')
        # the scaled essential pose only guides: the pose is estimated again from scratch
        return self.rematch_two_sided(invert(t_qm), 'essential')

    def two_sided_from(self, t_qm: NDArray[np.float64], method: str) -> Estimate:
        """Inliers of both sides' 3-D matches at T_qm, refined, re-selected (wide first)."""
        cfg = self.cfg
        for factor in (3.0, 2.0, 1.0, 1.0):  # the essential scale is only a median
            inl = self._two_sided_inliers(t_qm, factor * cfg.reproj_px)
            if len(inl) < 4:
                return self.failed(method, f'no pose ({method})')
            t_qm = self._two_sided(inl).refine(t_qm)
        inl = self._two_sided_inliers(t_qm, cfg.reproj_px)
        if len(inl) < 4 or not np.all(np.isfinite(t_qm)):
            return self.failed(method, f'no pose ({method})')
        info = self._two_sided(inl).information(t_qm)
        raw = None if info is None else _covariance_from_information(info, 1.0)
        return self.finish_matches(method, invert(t_qm), inl, raw)

    def guided_two_sided(self, first: Estimate) -> Estimate:
        """Re-match around `first` in both images, then refine over both sides' 3-D matches.

        Match points with depth are searched for around their projection into the query and
        query points with depth around theirs into the match; with the first matches, each
        query keypoint keeps its first match.
        """
        cfg = self.cfg
        if (first.T_match_query is None or first.inliers < cfg.guided_min_inliers
                or first.spread < cfg.guided_min_spread):
            return self.failed('two-sided', 'no first pose to guide matching')
        return self.rematch_two_sided(first.T_match_query, f'two-sided {first.method}')

    def rematch_two_sided(self, t_match_query: NDArray[np.float64], method: str) -> Estimate:
        """Guided matches in both images around a pose, then `two_sided_from` on them all."""
        cfg, q, m = self.cfg, self.query, self.match
        t_qm = invert(t_match_query)
        fq, fm = guided_matches(q, m, t_qm, self.k, cfg.guided_window_px, cfg.guided_ratio,
                                self.distances)
        back = None if self.distances is None else self.distances.T
        rm, rq = guided_matches(m, q, t_match_query, m.intrinsics.matrix(),
                                cfg.guided_window_px, cfg.guided_ratio, back)
        q_all = np.concatenate([fq, rq, self.q_idx])
        m_all = np.concatenate([fm, rm, self.m_idx])
        _, keep = np.unique(q_all, return_index=True)
        ctx = _Context(q, m, cfg, (q_all[keep], m_all[keep]), self.distances)
        return ctx.two_sided_ransac(method, np.random.default_rng(0))  # deterministic

    def two_sided_ransac(self, method: str, rng: np.random.Generator) -> Estimate:
        """P3P RANSAC over both sides' 3-D matches (from scratch), then `two_sided_from`.

        Samples come from one side at a time (match depth -> query pixels, or query depth ->
        match pixels), scored on both; a wrong guiding pose does not carry over unless the
        re-matched set agrees with it.
        """
        import cv2

        cfg, q, m = self.cfg, self.query, self.match
        fwd = np.nonzero(m.has_depth[self.m_idx])[0]
        rev = np.nonzero(q.has_depth[self.q_idx] & ~m.has_depth[self.m_idx])[0]
        if len(fwd) + len(rev) < max(4, cfg.min_inliers):
            return self.failed(method, f'too few 3-D matches ({len(fwd) + len(rev)} < '
                                       f'{max(4, cfg.min_inliers)})')
        sides = [(s, pts, px, k, inverse) for s, pts, px, k, inverse in (
            (fwd, m.points[self.m_idx], q.keypoints[self.q_idx], self.k, False),
            (rev, q.points[self.q_idx], m.keypoints[self.m_idx], m.intrinsics.matrix(), True))
            if len(s) >= 3]
        if not sides:
            return self.failed(method, 'too few 3-D matches (fewer than 3 on either side)')
        weights = np.array([len(side[0]) for side in sides], dtype=np.float64)
        weights /= weights.sum()
        best, best_count = None, 0
        for _ in range(cfg.two_sided_hypotheses):
            sel, pts, px, k, inverse = sides[int(rng.choice(len(sides), p=weights))]
            idx = rng.choice(sel, 3, replace=False)
            try:
                _, rvecs, tvecs = cv2.solveP3P(pts[idx].astype(np.float64),
                                               px[idx].astype(np.float64), k, None,
                                               flags=cv2.SOLVEPNP_P3P)
            except cv2.error:
                continue
            for rvec, tvec in zip(rvecs, tvecs, strict=True):
                pose = np.eye(4)
                pose[:3, :3] = cv2.Rodrigues(rvec)[0]
                pose[:3, 3] = np.asarray(tvec, dtype=np.float64).ravel()
                t_qm = invert(pose) if inverse else pose
                count = len(self._two_sided_inliers(t_qm, cfg.reproj_px))
                if count > best_count:
                    best, best_count = t_qm, count
        if best is None or best_count < 4:
            return self.failed(method, f'no pose ({method})')
        return self.two_sided_from(best, method)

    def _two_sided_inliers(self, t_qm: NDArray[np.float64], px: float) -> NDArray[np.int64]:
        err = ess.residual_px(t_qm, self.query, self.match, self.q_idx, self.m_idx)
        return np.nonzero(np.nan_to_num(err, nan=np.inf) < px)[0]

    def _two_sided(self, inl: NDArray[np.int64]) -> ess.TwoSided:
        """The refinement model over matches `inl` (into q_idx / m_idx) of either side."""
        q, m, cfg = self.query, self.match, self.cfg
        qi, mi = self.q_idx[inl], self.m_idx[inl]
        fwd = m.has_depth[mi]
        forward = reverse = None
        if fwd.any():
            forward = _PnPModel(m.points[mi[fwd]].astype(np.float64),
                                q.keypoints[qi[fwd]].astype(np.float64), self.k, cfg)
        if (~fwd).any():
            reverse = _PnPModel(q.points[qi[~fwd]].astype(np.float64),
                                m.keypoints[mi[~fwd]].astype(np.float64),
                                m.intrinsics.matrix(), cfg)
        return ess.TwoSided(forward, reverse)

    def finish_matches(self, method: str, t_match_query: NDArray[np.float64],
                       inl: NDArray[np.int64], raw_cov: NDArray[np.float64] | None) -> Estimate:
        """Measurements of a pose given inlier positions into (q_idx, m_idx), either side."""
        cfg, q, m = self.cfg, self.query, self.match
        qi, mi = self.q_idx[inl], self.m_idx[inl]
        err = ess.residual_px(invert(t_match_query), q, m, qi, mi)
        img = q.keypoints[qi].astype(np.float64)
        both = q.has_depth[qi] & m.has_depth[mi]
        checked = int(both.sum())
        fraction, rms_m = 1.0, math.nan
        if checked:
            xm = m.points[mi[both]].astype(np.float64)
            r = np.linalg.norm(_transform(t_match_query, q.points[qi[both]].astype(np.float64))
                               - xm, axis=1)
            agree = r < cfg.agree_dist_m + cfg.agree_dist_rel * xm[:, 2]
            fraction = float(agree.mean())
            if agree.any():
                rms_m = float(math.sqrt(np.mean(r[agree] ** 2)))
        with_depth = int((q.has_depth[self.q_idx] | m.has_depth[self.m_idx]).sum())
        return Estimate(method=method, T_match_query=t_match_query, raw_covariance=raw_cov,
                        matches=len(self.q_idx), matches_3d=with_depth, inliers=len(qi),
                        spread=inlier_spread(img, q.intrinsics.width, q.intrinsics.height,
                                             cfg.spread_trim), pixels=img,
                        agree_checked=checked, agree_fraction=fraction,
                        rms_px=float(math.sqrt(np.mean(err ** 2))), rms_m=rms_m)

    def kabsch(self, rng: np.random.Generator) -> Estimate:
        """3-point 3-D/3-D RANSAC on matches with depth on both sides, refined on inliers."""
        cfg = self.cfg
        both = np.nonzero(self.query.has_depth[self.q3])[0]
        if len(both) < max(4, cfg.min_inliers):
            return self.failed('kabsch', f'too few matches with depth on both sides '
                                         f'({len(both)} < {max(4, cfg.min_inliers)})')
        xq = self.query.points[self.q3[both]].astype(np.float64)
        xm = self.match.points[self.m3[both]].astype(np.float64)
        limit = cfg.kabsch_dist_m + cfg.agree_dist_rel * xm[:, 2]
        hyps = min(cfg.ransac_iterations, 500)
        samples = _triples(rng, len(both), hyps)
        models = _kabsch(xm[samples], xq[samples])
        pred = np.einsum('hij,nj->hni', models[:, :3, :3], xq) + models[:, None, :3, 3]
        counts = (np.linalg.norm(pred - xm[None], axis=2) < limit[None]).sum(axis=1)
        best = models[int(np.argmax(counts))]
        inl = np.zeros(0, np.int64)
        for _ in range(3):
            res = np.linalg.norm(_transform(best, xq) - xm, axis=1)
            new = np.nonzero(res < limit)[0]
            if len(new) < 4:
                break
            inl = new
            best = _kabsch(xm[inl], xq[inl])
        if len(inl) < 4 or not np.all(np.isfinite(best)):
            return self.failed('kabsch', 'no 3-D/3-D pose')
        raw = _point_covariance(best, xq[inl], xm[inl])
        return self.finish('kabsch', best, both[inl], raw)


def reversed_estimate(est: Estimate) -> Estimate:
    """An estimate of match -> query seen as query -> match: inverse pose, moved covariance.

    Verifying (match, query) gives T_query_match = T with `T_true = T Exp(d)`; its inverse is
    `inv(T) Exp(-Ad(T) d)`, so the right-perturbation covariance becomes `Ad(T) cov Ad(T)^T`.
    """
    if est.T_match_query is None:
        return est
    t = est.T_match_query
    ad = adjoint(t)
    cov = None if est.raw_covariance is None else ad @ est.raw_covariance @ ad.T
    return dataclasses.replace(est, method=f'{est.method} reversed', T_match_query=invert(t),
                               raw_covariance=cov)


def hypotheses(query: Features, match: Features, cfg: VerifyConfig,
               seed: int = 0) -> Iterator[Estimate]:
    """Pose estimates in the order verification tries them (lazily: it stops at one accepted).

    Per direction (query -> match, then match -> query when `both_directions`): PnP and its
    guided re-estimate, then Kabsch and its guided re-estimate; of each two, the one with more
    inliers first (the guided one on a tie), the other stays a candidate. Then, with
    `cfg.two_sided`, P3P RANSAC over both sides' 3-D matches, and the same after re-matching
    in both images around each first pose; with `cfg.essential`, last, the same around the
    essential-matrix pose.
    """
    directions = [(query, match, False)]
    if cfg.both_directions:
        directions.append((match, query, True))
    distances = None
    first_context: _Context | None = None
    firsts: list[Estimate] = []  # every first pose, as query -> match
    for q, m, backwards in directions:
        if distances is not None:  # the reverse direction: the same distances, transposed
            distances = np.ascontiguousarray(distances.T)
        ctx = _Context(q, m, cfg, distances=distances)
        distances = ctx.distances
        first_context = first_context or ctx
        if len(ctx.q_idx) < 4:
            yield ctx.failed('pnp', f'too few matches ({len(ctx.q_idx)} < 4)')
            continue
        methods = ('pnp', 'kabsch') if cfg.kabsch_fallback else ('pnp',)
        for method in methods:
            first = ctx.pnp() if method == 'pnp' else ctx.kabsch(np.random.default_rng(seed))
            firsts.append(reversed_estimate(first) if backwards else first)
            tries = [ctx.guided(first), first] if cfg.guided else [first]
            for est in sorted(tries, key=lambda e: -e.inliers):  # guided first on a tie
                yield reversed_estimate(est) if backwards else est
    if first_context is None:
        return
    if cfg.two_sided:  # both sides' depth at once: the plain matches, then around each pose
        yield first_context.two_sided_ransac('two-sided', np.random.default_rng(seed))
        for first in sorted(firsts, key=lambda e: -e.inliers):
            yield first_context.guided_two_sided(first)
    if cfg.essential:
        yield first_context.essential()


def accept(est: Estimate, cfg: VerifyConfig) -> str | None:
    """None if the estimate passes every acceptance test, else the rejection reason."""
    if est.T_match_query is None:
        return est.failure or 'no pose'
    if est.inliers < cfg.min_inliers:
        return f'too few inliers ({est.inliers} < {cfg.min_inliers})'
    sparse = est.method.startswith(('two-sided', 'essential'))
    if sparse and est.inliers < cfg.two_sided_min_inliers:
        return f'too few inliers ({est.inliers} < {cfg.two_sided_min_inliers}, two-sided)'
    if est.spread < cfg.min_spread:
        return f'inliers clustered (spread {est.spread:.3f} < {cfg.min_spread})'
    if est.agree_checked >= cfg.min_agree_checked and est.agree_fraction < cfg.min_agree_fraction:
        return (f'3-D disagreement ({est.agree_fraction:.0%} of {est.agree_checked} inliers '
                f'agree < {cfg.min_agree_fraction:.0%})')
    distance = float(np.linalg.norm(est.T_match_query[:3, 3]))
    if distance > cfg.max_translation_m:
        return f'translation too large ({distance:.1f} m > {cfg.max_translation_m} m)'
    if est.raw_covariance is None:
        return 'degenerate geometry (no covariance)'
    return None


def estimator(method: str) -> str:
    """'kabsch' when the pose (and its covariance) comes from the 3-D/3-D fit, else 'pnp'.

    A guided re-estimate is a PnP pose whichever first pose seeded it; reversing a pose
    does not change where its covariance came from.
    """
    words = method.split()
    return 'kabsch' if words[:1] == ['kabsch'] else 'pnp'


def calibrated_covariance(raw: ArrayLike, cfg: VerifyConfig, method: str = 'pnp',
                          ) -> NDArray[np.float64]:
    """Inflated by the calibrated factor plus the floor: never zero, never singular."""
    k = cfg.kabsch_cov_inflation if estimator(method) == 'kabsch' else cfg.cov_inflation
    floor = np.array([cfg.cov_floor_t_m ** 2] * 3 + [cfg.cov_floor_r_rad ** 2] * 3)
    return k * np.asarray(raw, dtype=np.float64) + np.diag(floor)


def choose(estimates: Iterable[Estimate], cfg: VerifyConfig) -> tuple[Estimate, str | None]:
    """The first accepted estimate, else the reason of the most telling rejection.

    Rejected, the report is the plain query -> match PnP's (the one every earlier version
    reported), so rejection reasons stay comparable.
    """
    shown: tuple[Estimate, str] | None = None
    for est in estimates:
        reason = accept(est, cfg)
        if reason is None:
            return est, None
        if shown is None or (shown[0].method != 'pnp' and est.method == 'pnp'):
            shown = (est, reason)
    if shown is None:
        return Estimate(), 'too few matches (< 4)'
    return shown


def _empty_reason(features: Features, role: str) -> str | None:
    if len(features) >= 4:
        return None
    if features.depth_coverage == 0.0:
        return f'no valid depth in the {role} image'
    return f'too few features in the {role} image ({len(features)}: black or textureless)'


def verify(query: Features, match: Features, config: VerifyConfig | None = None, *,
           seed: int = 0) -> Verification:
    """Verify that `query` revisits `match`; never raises on degenerate data.

    Args:
        query: features of the new frame.
        match: features of the retrieved map keyframe.
        config: thresholds (default VerifyConfig()).
        seed: seeds the Kabsch fallback's sampling (OpenCV's PnP RANSAC is deterministic).

    """
    cfg = config or VerifyConfig()
    for features, role in ((match, 'match'), (query, 'query')):
        why = _empty_reason(features, role)
        if why is not None:
            return Verification(False, why)
    est, reason = choose(hypotheses(query, match, cfg, seed), cfg)
    if reason is not None:
        return Verification(False, reason, estimate=est)
    assert est.T_match_query is not None and est.raw_covariance is not None
    return Verification(True, None, est.T_match_query,
                        calibrated_covariance(est.raw_covariance, cfg, est.method), est)
