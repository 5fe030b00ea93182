"""dad_ros.util.se3: quaternions, transforms, adjoints, the SO(3)/SE(3) exponential and log."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dad_ros.util.se3 import (
    OPTICAL_IN_BODY,
    adjoint,
    invert,
    make_transform,
    matrix_to_quat,
    quat_to_matrix,
    rotation_angle_deg,
    se3_exp,
    se3_log,
    skew,
    so3_exp,
    so3_log,
    to_gtsam_order,
    transform_error,
)


def _random_transform(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return make_transform(rng.normal(size=3) * 5, q / np.linalg.norm(q))


def _axes(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.normal(size=(n, 3))
    return a / np.linalg.norm(a, axis=1, keepdims=True)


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


def test_skew_is_the_cross_product() -> None:
    rng = np.random.default_rng(5)
    v, u = rng.normal(size=3), rng.normal(size=3)
    np.testing.assert_allclose(skew(v) @ u, np.cross(v, u), atol=1e-15)


def test_so3_exp_is_a_rotation_by_the_vector_length() -> None:
    rng = np.random.default_rng(6)
    for axis, angle in zip(_axes(rng, 50), rng.uniform(0, math.pi, 50), strict=True):
        r = so3_exp(angle * axis)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-14)
        assert np.linalg.det(r) == pytest.approx(1.0)
        np.testing.assert_allclose(r @ axis, axis, atol=1e-14)  # the axis stays put
        assert rotation_angle_deg(r) == pytest.approx(math.degrees(angle), abs=1e-6)


@pytest.mark.parametrize('gap', [2.0, 1.0, 1e-2, 1e-5, 1e-6, 1e-8, 1e-12])
def test_so3_log_inverts_exp_up_to_pi(gap) -> None:
    """Near pi the skew part vanishes: the log must still find the angle and the axis sign."""
    rng = np.random.default_rng(7)
    for axis in _axes(rng, 200):
        phi = (math.pi - gap) * axis
        np.testing.assert_allclose(so3_log(so3_exp(phi)), phi, atol=1e-12)


def test_so3_log_at_pi_and_near_zero() -> None:
    rng = np.random.default_rng(8)
    for axis in _axes(rng, 50):
        back = so3_log(so3_exp(math.pi * axis))  # +axis and -axis are the same rotation
        assert min(np.abs(back - math.pi * axis).max(), np.abs(back + math.pi * axis).max()) \
            < 1e-12
        for angle in (0.0, 1e-12, 1e-7, 1e-3):
            np.testing.assert_allclose(so3_log(so3_exp(angle * axis)), angle * axis,
                                       atol=1e-15 + 1e-12 * angle)


def test_se3_log_inverts_exp_translation_first() -> None:
    rng = np.random.default_rng(9)
    for axis in _axes(rng, 50):
        xi = np.concatenate([rng.normal(size=3) * 3, rng.uniform(0, math.pi - 1e-9) * axis])
        t = se3_exp(xi)
        np.testing.assert_allclose(se3_log(t), xi, atol=1e-9)
        np.testing.assert_allclose(t[:3, :3], so3_exp(xi[3:]), atol=1e-15)
    pure = se3_exp([1.0, -2.0, 0.5, 0.0, 0.0, 0.0])  # no rotation: the translation as given
    np.testing.assert_allclose(pure, make_transform([1.0, -2.0, 0.5], [0, 0, 0, 1]))


def test_se3_log_is_the_right_perturbation_error() -> None:
    rng = np.random.default_rng(10)
    estimate = _random_transform(rng)
    delta = rng.normal(size=6) * 0.1
    truth = estimate @ se3_exp(delta)
    np.testing.assert_allclose(se3_log(invert(estimate) @ truth), delta, atol=1e-12)


def test_gtsam_order_swaps_the_blocks_and_is_its_own_inverse() -> None:
    cov = np.arange(36.0).reshape(6, 6)
    g = to_gtsam_order(cov)
    np.testing.assert_array_equal(g[:3, :3], cov[3:, 3:])
    np.testing.assert_array_equal(g[:3, 3:], cov[3:, :3])
    np.testing.assert_array_equal(to_gtsam_order(g), cov)


def test_gauss_newton_recovers_a_pose_from_point_residuals() -> None:
    """Left updates with the point Jacobian [I, -[Tp]x] reach the pose that moved the points."""
    from dad_ros.util.se3 import gauss_newton, se3_exp, skew, transform_error

    rng = np.random.default_rng(3)
    pts = rng.normal(size=(20, 3))
    truth = se3_exp(np.array([0.4, -0.2, 0.3, 0.2, -0.1, 0.25]))
    targets = pts @ truth[:3, :3].T + truth[:3, 3]

    def normal_equations(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        moved = pts @ t[:3, :3].T + t[:3, 3]
        h, g = np.zeros((6, 6)), np.zeros(6)
        for p, e in zip(moved, moved - targets, strict=True):
            jac = np.hstack([np.eye(3), -skew(p)])
            h += jac.T @ jac
            g += jac.T @ e
        return h, g

    found = gauss_newton(np.eye(4), normal_equations, 20)
    dt, dr = transform_error(found, truth)
    assert dt < 1e-8 and dr < 1e-6
    # one step is not enough from this far away: the iterations are what converge
    assert transform_error(gauss_newton(np.eye(4), normal_equations, 1), truth)[0] > 1e-3


def test_gauss_newton_keeps_the_pose_when_the_system_fails() -> None:
    from dad_ros.util.se3 import gauss_newton, se3_exp

    start = se3_exp(np.array([0.1, 0, 0, 0, 0, 0.1]))
    assert np.array_equal(gauss_newton(start, lambda _t: None, 5), start)
    singular = (np.zeros((6, 6)), np.ones(6))
    assert np.array_equal(gauss_newton(start, lambda _t: singular, 5), start)
