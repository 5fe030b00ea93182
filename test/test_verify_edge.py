import numpy as np
import pytest

from dad_ros.util.se3 import (
    OPTICAL_IN_BODY,
    adjoint,
    invert,
    make_transform,
    matrix_to_quat,
    quat_to_matrix,
    split_transform,
    transform_error,
)
from dad_ros.verify import EDGE_FIELDS, LoopEdge


def _random_transform(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return make_transform(rng.normal(size=3) * 5, q / np.linalg.norm(q))


def test_quaternion_round_trip_and_sign() -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        back = matrix_to_quat(quat_to_matrix(q))
        assert back[3] >= 0
        assert np.allclose(back, q if q[3] >= 0 else -q, atol=1e-12)


def test_invert_and_error() -> None:
    rng = np.random.default_rng(2)
    t = _random_transform(rng)
    assert np.allclose(invert(t) @ t, np.eye(4), atol=1e-12)
    moved = t @ make_transform([0.3, 0.0, 0.4], [0.0, 0.0, np.sin(0.05), np.cos(0.05)])
    err_t, err_r = transform_error(moved, t)
    assert err_t == pytest.approx(0.5)
    assert err_r == pytest.approx(np.degrees(0.1))


def test_optical_frame_axes() -> None:
    # optical z (forward) is body x, optical x (right) is body -y, optical y (down) is body -z
    r = OPTICAL_IN_BODY[:3, :3]
    assert np.allclose(r @ [0, 0, 1], [1, 0, 0])
    assert np.allclose(r @ [1, 0, 0], [0, -1, 0])
    assert np.allclose(r @ [0, 1, 0], [0, 0, -1])


def test_adjoint_moves_a_small_right_perturbation() -> None:
    rng = np.random.default_rng(3)
    t_ab = _random_transform(rng)
    t = _random_transform(rng)
    delta = rng.normal(size=6) * 1e-4

    def exp(d: np.ndarray) -> np.ndarray:  # first order is enough at 1e-4
        out = np.eye(4)
        out[:3, 3] = d[:3]
        out[:3, :3] += np.array([[0, -d[5], d[4]], [d[5], 0, -d[3]], [-d[4], d[3], 0]])
        return out

    # conjugating T @ Exp(delta) by t_ab equals (t_ab T t_ab^-1) @ Exp(Ad(t_ab) delta)
    lhs = t_ab @ t @ exp(delta) @ invert(t_ab)
    rhs = t_ab @ t @ invert(t_ab) @ exp(adjoint(t_ab) @ delta)
    assert np.allclose(lhs, rhs, atol=1e-6)


def test_edge_row_round_trip_and_gtsam_order() -> None:
    rng = np.random.default_rng(4)
    a = rng.normal(size=(6, 6))
    edge = LoopEdge(1.5, 0.25, 7, 3, _random_transform(rng), a @ a.T, 40, 90, 0.8, 0.02)
    row = edge.to_row()
    assert len(row) == len(EDGE_FIELDS) == 51
    back = LoopEdge.from_row(row)
    assert np.allclose(back.T_match_query, edge.T_match_query)
    assert np.allclose(back.covariance, edge.covariance)
    assert (back.query_id, back.match_id, back.inliers, back.matches) == (7, 3, 40, 90)
    assert LoopEdge.from_dict(edge.to_dict()).to_row() == pytest.approx(row)
    g = edge.gtsam_covariance()
    assert np.allclose(g[:3, :3], edge.covariance[3:, 3:])
    assert np.allclose(g[3:, :3], edge.covariance[:3, 3:])
    xyz, quat = split_transform(edge.T_match_query)
    assert row[4:11] == pytest.approx([*xyz, *quat])


def test_edge_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError, match='4x4'):
        LoopEdge(0, 0, 0, 0, np.eye(3), np.eye(6), 0, 0, 0, 0)
    with pytest.raises(ValueError, match='6x6'):
        LoopEdge(0, 0, 0, 0, np.eye(4), np.full((6, 6), np.nan), 0, 0, 0, 0)
