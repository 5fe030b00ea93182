"""Guided re-matching: match again where a first pose says each point must appear.

The ratio test compares a feature's nearest neighbour with its second over the *whole* image,
so on repetitive texture (bark, needles, a plantation's lattice) most true matches fail it: the
second-best lies on the next trunk. Once a first pose exists (PnP or the Kabsch fallback), each
of the match keyframe's 3-D points projects to a predicted pixel in the query; looking for its
descriptor only within a window around that pixel makes the ratio test local, and the true
match usually has no look-alike there. RTAB-Map does this (`Reg/RepeatOnce`, window
`Vis/CorGuessWinSize` = 40 px), ORB-SLAM3 too (`SearchByProjection` after Sim3). The re-matched
set is then estimated again from scratch (RANSAC), so a wrong first pose does not carry over
unless the new matches agree with it.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from dad_ros.verify.features import Features


def predicted_pixels(match: Features, t_qm: npt.NDArray[np.float64], k: npt.NDArray[np.float64]
                     ) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.float64]]:
    """(indices of match keypoints with depth in front of the query camera, their query pixels)."""
    idx = np.nonzero(match.has_depth)[0]
    pts = match.points[idx].astype(np.float64) @ t_qm[:3, :3].T + t_qm[:3, 3]
    front = pts[:, 2] > 1e-3
    idx, pts = idx[front], pts[front]
    uv = np.stack([k[0, 0] * pts[:, 0] / pts[:, 2] + k[0, 2],
                   k[1, 1] * pts[:, 1] / pts[:, 2] + k[1, 2]], axis=1)
    return idx, uv  # off-image predictions find no keypoint within the window anyway


def guided_matches(query: Features, match: Features, t_qm: npt.NDArray[np.float64],
                   k: npt.NDArray[np.float64], window_px: float, ratio: float,
                   distances: npt.NDArray[np.float32] | None = None,
                   ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Indices (query_idx, match_idx) of matches found within `window_px` of the prediction.

    For each match point: the nearest query descriptor among the query keypoints within the
    window, kept when it beats the window's second-nearest by `ratio` (or is alone there);
    a query keypoint claimed by several points keeps the closest descriptor only.

    Args:
        query: the query frame's features (searched).
        match: the match keyframe's features (its 3-D points are projected).
        t_qm: the first estimate as T_query_match (maps match-camera points into the query).
        k: the query camera matrix.
        window_px: half-size of the search window (radius), pixels.
        ratio: Lowe's ratio within the window (1.0 keeps every nearest neighbour).
        distances: [query, match] squared descriptor distances when already computed (the
            first matching's); otherwise only the window pairs' are computed.

    """
    m_idx, uv = predicted_pixels(match, t_qm, k)
    rows, cols = window_pairs(uv, query.keypoints, window_px)
    if len(rows) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if distances is not None:
        dist = distances[cols, m_idx[rows]]
    else:  # squared, only for the pairs inside a window
        dm = match.descriptors[m_idx[rows]].astype(np.float32)
        dq = query.descriptors[cols].astype(np.float32)
        dist = ((dm - dq) ** 2).sum(axis=1)
    # per match point (rows are sorted): nearest and second nearest in its window
    order = np.lexsort((dist, rows))
    rows, cols, dist = rows[order], cols[order], dist[order]
    first = np.ones(len(rows), dtype=bool)
    first[1:] = rows[1:] != rows[:-1]
    starts = np.nonzero(first)[0]
    d1 = dist[starts]
    has_second = np.append(starts[1:], len(rows)) - starts > 1
    d2 = np.full(len(starts), np.inf, dtype=np.float32)
    d2[has_second] = dist[starts[has_second] + 1]
    keep = d1 < (ratio * ratio) * d2 if ratio < 1.0 else np.ones(len(starts), dtype=bool)
    keep |= ~has_second  # alone in its window: nothing to confuse it with
    q_sel, m_sel, d_sel = cols[starts[keep]], m_idx[rows[starts[keep]]], d1[keep]
    order = np.lexsort((d_sel, q_sel))  # by query keypoint, closest descriptor first
    q_sel, m_sel = q_sel[order], m_sel[order]
    unique = np.ones(len(q_sel), dtype=bool)
    unique[1:] = q_sel[1:] != q_sel[:-1]
    return q_sel[unique].astype(np.int64), m_sel[unique].astype(np.int64)


def window_pairs(predicted: npt.NDArray[np.float64],
                 keypoints: npt.NDArray[np.float32] | npt.NDArray[np.float64], window_px: float
                 ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """(row into `predicted`, row into `keypoints`) of every pair closer than `window_px`.

    Keypoints are bucketed in square cells of the window's size, so each prediction compares
    against the 3x3 cells around it instead of every keypoint.
    """
    if len(predicted) == 0 or len(keypoints) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    kp = np.asarray(keypoints, dtype=np.float64)
    cell = np.floor(kp / window_px).astype(np.int64)
    key = cell[:, 0] * 100003 + cell[:, 1]
    order = np.argsort(key, kind='stable')
    sorted_keys = key[order]
    pc = np.floor(np.asarray(predicted) / window_px).astype(np.int64)
    rows_out, cols_out = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            want = (pc[:, 0] + dx) * 100003 + (pc[:, 1] + dy)
            lo = np.searchsorted(sorted_keys, want, 'left')
            hi = np.searchsorted(sorted_keys, want, 'right')
            counts = hi - lo
            r = np.repeat(np.arange(len(pc)), counts)
            offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
            rows_out.append(r)
            cols_out.append(order[np.repeat(lo, counts) + offsets])
    rows = np.concatenate(rows_out)
    cols = np.concatenate(cols_out)
    d2 = ((np.asarray(predicted)[rows] - kp[cols]) ** 2).sum(axis=1)
    inside = d2 <= window_px * window_px
    return rows[inside], cols[inside]
