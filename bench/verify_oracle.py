"""How many right matches the true pose finds: whether the matcher or the estimator limits recall.

Why: on the hard pairs most true revisits are rejected for too few inliers or 3-D matches; a
better estimator only helps if the right matches are there. For every true pair of a
`bench/verify.py --features-cache` pickle this scores the ratio-test matches at the *true* pose
(epipolar distance; 3-D side reprojection, match depth into the query or query depth into the
match) and, as an upper bound for any pose-seeded re-matching, guided matching in both images
around the true pose, counted at `reproj_px` and at a depth-grown tolerance
(`hypot(reproj_px, 2 x the projection shift of a 1-sigma depth error)` under each pair's sensor
noise). Printed apart for the pairs `VerifyConfig()` accepts and rejects.

Run: `python bench/verify_oracle.py --features T.pkl`.
"""

from __future__ import annotations

import argparse
import pickle
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from dad_ros.sim.evaluate import PairFeatures
from dad_ros.sim.pairs import sensor_of
from dad_ros.util.se3 import invert
from dad_ros.verify import Features, VerifyConfig, verify
from dad_ros.verify import essential as ess
from dad_ros.verify.estimate import descriptor_distances, match_features
from dad_ros.verify.guided import guided_matches

#: depth noise a user would configure per generated sensor (as bench/verify_variants.py)
SENSOR_SIGMA = {'quadratic': 0.001, 'active_stereo': 0.0034, 'passive_stereo': 0.0045,
                'tof': 0.001}


def epipolar_px(t_qm: npt.NDArray[np.float64], query: Features, match: Features,
                q_idx: npt.NDArray[np.int64], m_idx: npt.NDArray[np.int64]
                ) -> npt.NDArray[np.float64]:
    """Distance (query px) of each query keypoint from its match's epipolar line."""
    a = ess.normalised(match.keypoints[m_idx].astype(np.float64), match.intrinsics.matrix())
    b = ess.normalised(query.keypoints[q_idx].astype(np.float64), query.intrinsics.matrix())
    t = t_qm[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    lines = np.c_[a, np.ones(len(a))] @ (tx @ t_qm[:3, :3]).T
    num = np.abs(np.einsum('ij,ij->i', np.c_[b, np.ones(len(b))], lines))
    return np.asarray(num / np.hypot(lines[:, 0], lines[:, 1]) * query.intrinsics.fx)


def depth_shift_px(t_qm: npt.NDArray[np.float64], query: Features, match: Features,
                   q_idx: npt.NDArray[np.int64], m_idx: npt.NDArray[np.int64], rel2: float
                   ) -> npt.NDArray[np.float64]:
    """Projection shift of each match's 3-D side when its depth moves by rel2 * Z^2."""
    fwd = match.has_depth[m_idx]
    pts = np.where(fwd[:, None], match.points[m_idx], query.points[q_idx]).astype(np.float64)
    out = np.zeros(len(q_idx))
    for sel, pose, k in ((fwd, t_qm, query.intrinsics.matrix()),
                         (~fwd, invert(t_qm), match.intrinsics.matrix())):
        x = pts[sel]
        if not len(x):
            continue
        moved = x * (1.0 + rel2 * x[:, 2:3])
        uv = [np.stack([k[0, 0] * y[:, 0] / y[:, 2], k[1, 1] * y[:, 1] / y[:, 2]], 1)
              for y in (x @ pose[:3, :3].T + pose[:3, 3], moved @ pose[:3, :3].T + pose[:3, 3])]
        out[sel] = np.nan_to_num(np.linalg.norm(uv[1] - uv[0], axis=1))
    return out


def oracle(item: PairFeatures, cfg: VerifyConfig) -> tuple[int, int, int, int, int]:
    """(matches, right by epipolar line, right 3-D, guided right 3-D, guided depth-grown)."""
    q, m = item.query, item.match
    truth = item.spec.truth()
    t_qm = invert(truth)
    dist = descriptor_distances(q, m)
    q_idx, m_idx = match_features(q, m, cfg.ratio, cfg.mutual, dist)
    epi = epipolar_px(t_qm, q, m, q_idx, m_idx)
    right = np.nan_to_num(ess.residual_px(t_qm, q, m, q_idx, m_idx), nan=np.inf) < cfg.reproj_px
    fq, fm = guided_matches(q, m, t_qm, q.intrinsics.matrix(), cfg.guided_window_px,
                            cfg.guided_ratio, dist)
    rm, rq = guided_matches(m, q, truth, m.intrinsics.matrix(), cfg.guided_window_px,
                            cfg.guided_ratio, dist.T)
    gq, gm = np.concatenate([fq, rq]), np.concatenate([fm, rm])
    _, keep = np.unique(gq, return_index=True)
    gq, gm = gq[keep], gm[keep]
    err = np.nan_to_num(ess.residual_px(t_qm, q, m, gq, gm), nan=np.inf)
    shift = depth_shift_px(t_qm, q, m, gq, gm, SENSOR_SIGMA[sensor_of(item.spec)])
    grown = np.hypot(cfg.reproj_px, 2.0 * shift)
    return (len(q_idx), int((epi < 2.0).sum()), int(right.sum()),
            int((err < cfg.reproj_px).sum()), int((err < grown).sum()))


def report(rows: Sequence[tuple[bool, tuple[int, int, int, int, int]]], need: int) -> None:
    """Medians and counts reaching `need` for the accepted and the rejected pairs."""
    print('| true pairs | n | matches (median) | right by epipolar line < 2 px (median) | right '
          f'3-D (median) | >= {need} right 3-D | guided at the truth: >= {need} right 3-D | '
          f'the same, depth-grown tolerance |')
    print('|---|---|---|---|---|---|---|---|')
    for label, want in (('accepted by VerifyConfig()', True), ('rejected', False)):
        sel = np.array([r for ok, r in rows if ok == want]).reshape(-1, 5)
        if not len(sel):
            continue
        med = np.median(sel, axis=0)
        print(f'| {label} | {len(sel)} | {med[0]:.0f} | {med[1]:.0f} | {med[2]:.0f} | '
              f'{(sel[:, 2] >= need).sum()} | {(sel[:, 3] >= need).sum()} | '
              f'{(sel[:, 4] >= need).sum()} |')


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--features', type=Path, required=True, help='features pickle')
    args = parser.parse_args()
    cv2.setNumThreads(1)
    with args.features.open('rb') as handle:
        features: list[PairFeatures] = pickle.load(handle)  # noqa: S301 (our own file)
    cfg = VerifyConfig()
    rows = [(verify(f.query, f.match, cfg).accepted, oracle(f, cfg))
            for f in features if f.spec.is_true]
    report(rows, cfg.min_inliers)


if __name__ == '__main__':
    main()
