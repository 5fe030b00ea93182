"""A pose from 2-D/2-D matches when few of them have depth: essential matrix, metric scale, PnP.

Sparse depth (stereo on untextured areas, short-range time of flight) leaves most keypoints
without a 3-D point, so PnP (match depth -> query pixels) and its reverse (query depth -> match
pixels) each see too few 3-D matches although the images match well. Every ratio-test match
constrains the relative pose through the epipolar geometry, though: the essential matrix
(OpenCV's USAC MAGSAC, known intrinsics) gives the rotation and the translation's direction,
the matches with depth on *either* side give the metric scale (median of measured over
triangulated depth). That pose guides re-matching in both images; the pose itself is then
estimated again from scratch (`estimate._Context.two_sided_ransac`: P3P RANSAC and one
weighted refinement over both sides' 3-D matches, each match point with depth reprojected into
the query, each query point with depth into the match), with its inliers and covariance going
through the same acceptance gates as PnP.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from dad_ros.util.se3 import adjoint, gauss_newton, invert
from dad_ros.verify.features import Features


def normalised(pixels: NDArray[np.float64], k: NDArray[np.float64]) -> NDArray[np.float64]:
    """Pixels as normalised image coordinates (x / z, y / z) of camera matrix k."""
    return np.stack([(pixels[:, 0] - k[0, 2]) / k[0, 0], (pixels[:, 1] - k[1, 2]) / k[1, 1]], 1)


def relative_pose(px_m: NDArray[np.float64], px_q: NDArray[np.float64], k_m: NDArray[np.float64],
                  k_q: NDArray[np.float64], threshold_px: float, confidence: float,
                  iterations: int) -> tuple[NDArray[np.float64], NDArray[np.bool_]] | None:
    """(T_query_match with a unit translation, inlier mask) from matched pixels, or None.

    Both sides are normalised first, so the two cameras may differ; the threshold is scaled
    by the mean focal length.
    """
    import cv2

    if len(px_m) < 5:
        return None
    a = np.ascontiguousarray(normalised(px_m, k_m))
    b = np.ascontiguousarray(normalised(px_q, k_q))
    focal = 0.25 * (k_m[0, 0] + k_m[1, 1] + k_q[0, 0] + k_q[1, 1])
    try:
        e, mask = cv2.findEssentialMat(a, b, np.eye(3), method=cv2.USAC_MAGSAC,
                                       prob=confidence, threshold=threshold_px / focal,
                                       maxIters=iterations)
    except cv2.error:
        return None
    if e is None or e.shape[0] < 3 or mask is None:
        return None
    try:
        _, rot, t, mask = cv2.recoverPose(e[:3], a, b, np.eye(3), mask=mask.copy())
    except cv2.error:
        return None
    inliers = np.asarray(mask).ravel() > 0
    if inliers.sum() < 5 or not np.all(np.isfinite(rot)) or not np.all(np.isfinite(t)):
        return None
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = np.asarray(t, dtype=np.float64).ravel()
    return pose, inliers


def triangulate(t_qm: NDArray[np.float64], ray_m: NDArray[np.float64],
                ray_q: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Depths (in the match camera, in the query camera) of matched normalised rays.

    Midpoint of the closest approach of the two rays; NaN where they are (nearly) parallel.
    """
    rot, t = t_qm[:3, :3], t_qm[:3, 3]
    d_m = np.concatenate([ray_m, np.ones((len(ray_m), 1))], axis=1)
    d_q = np.concatenate([ray_q, np.ones((len(ray_q), 1))], axis=1) @ rot  # in the match frame
    c_q = -rot.T @ t                                                   # query centre, match frame
    # z_m d_m - z_q d_q = c_q, least squares per match (2 unknowns, 3 equations)
    aa = np.einsum('ij,ij->i', d_m, d_m)
    bb = np.einsum('ij,ij->i', d_m, d_q)
    cc = np.einsum('ij,ij->i', d_q, d_q)
    pm, pq = d_m @ c_q, d_q @ c_q
    det = aa * cc - bb * bb
    with np.errstate(divide='ignore', invalid='ignore'):
        z_m = np.where(det > 1e-12 * aa * cc, (cc * pm - bb * pq) / det, np.nan)
        z_q = np.where(det > 1e-12 * aa * cc, (bb * pm - aa * pq) / det, np.nan)
    return z_m, z_q


def metric_scale(t_qm: NDArray[np.float64], ray_m: NDArray[np.float64],
                 ray_q: NDArray[np.float64], depth_m: NDArray[np.float64],
                 depth_q: NDArray[np.float64], min_parallax_deg: float) -> tuple[float, int]:
    """(median of measured / triangulated depth, samples) over matches with depth on a side.

    Only matches whose rays meet at `min_parallax_deg` or more count: nearly parallel rays
    triangulate to any depth.
    """
    z_m, z_q = triangulate(t_qm, ray_m, ray_q)
    d_m = np.concatenate([ray_m, np.ones((len(ray_m), 1))], axis=1)
    d_q = np.concatenate([ray_q, np.ones((len(ray_q), 1))], axis=1) @ t_qm[:3, :3]
    cos = np.einsum('ij,ij->i', d_m, d_q) / (np.linalg.norm(d_m, axis=1)
                                            * np.linalg.norm(d_q, axis=1))
    wide = cos < math.cos(math.radians(min_parallax_deg))
    with np.errstate(invalid='ignore', divide='ignore'):
        ratios = np.concatenate([(depth_m / z_m)[wide & (z_m > 0) & np.isfinite(depth_m)],
                                 (depth_q / z_q)[wide & (z_q > 0) & np.isfinite(depth_q)]])
    ratios = ratios[np.isfinite(ratios) & (ratios > 0)]
    if len(ratios) == 0:
        return math.nan, 0
    return float(np.median(ratios)), len(ratios)


class Reprojection(Protocol):
    """Residuals of points seen by a camera at a pose (`estimate._PnPModel`)."""

    def linearise(self, t: NDArray[np.float64]
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]] | None:
        """(residuals [n, 2], Jacobians [n, 2, 6] of a left update of t, weights [n, 2, 2])."""
        ...


class TwoSided:
    """Weighted reprojection over both sides' 3-D matches of one pose T_query_match.

    `forward` reprojects match points into the query (a `_PnPModel` at T_qm), `reverse`
    query points into the match (at T_mq); a left update xi of T_qm is the left update
    `-Ad(T_mq) xi` of T_mq, which puts both into one 6x6 normal system.
    """

    def __init__(self, forward: Reprojection | None, reverse: Reprojection | None) -> None:
        self.forward, self.reverse = forward, reverse

    def normal_equations(self, t_qm: NDArray[np.float64]
                         ) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """(information J^T W J, gradient J^T W e) over both sides, for a left update of T_qm."""
        h, g = np.zeros((6, 6)), np.zeros(6)
        t_mq = invert(t_qm)
        for model, pose, to_xi in ((self.forward, t_qm, np.eye(6)),
                                   (self.reverse, t_mq, -adjoint(t_mq))):
            if model is None:
                continue
            lin = model.linearise(pose)
            if lin is None:
                return None
            e, jac, w = lin
            jac = jac @ to_xi
            jw = np.einsum('nij,nik->njk', jac, w)
            h += np.einsum('njk,nkl->jl', jw, jac)
            g += np.einsum('njk,nk->j', jw, e)
        return h, g

    def refine(self, t_qm: NDArray[np.float64], iterations: int = 8) -> NDArray[np.float64]:
        """Gauss-Newton on both sides (stops early when the step is tiny)."""
        return gauss_newton(t_qm, self.normal_equations, iterations)

    def information(self, t_qm: NDArray[np.float64]) -> NDArray[np.float64] | None:
        """The information matrix at T_qm (its inverse is the pose covariance)."""
        ne = self.normal_equations(t_qm)
        return None if ne is None else ne[0]


def residual_px(t_qm: NDArray[np.float64], query: Features, match: Features,
                q_idx: NDArray[np.int64], m_idx: NDArray[np.int64],
                ) -> NDArray[np.float64]:
    """Reprojection error (px) of each match through its 3-D side (NaN without depth).

    A match with match depth is reprojected into the query, one with only query depth into
    the match: each match counts once.
    """
    err = np.full(len(q_idx), np.nan)
    fwd = match.has_depth[m_idx]
    rev = ~fwd & query.has_depth[q_idx]
    for sel, pose, pts, px, k in (
            (fwd, t_qm, match.points[m_idx], query.keypoints[q_idx], query.intrinsics.matrix()),
            (rev, invert(t_qm), query.points[q_idx], match.keypoints[m_idx],
             match.intrinsics.matrix())):
        x = pts[sel].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
        z = x[:, 2]
        with np.errstate(divide='ignore', invalid='ignore'):
            uv = np.stack([k[0, 0] * x[:, 0] / z + k[0, 2], k[1, 1] * x[:, 1] / z + k[1, 2]], 1)
        e = np.linalg.norm(uv - px[sel], axis=1)
        err[sel] = np.where(z > 1e-6, e, np.inf)
    return err
