"""Rigid transforms as 4x4 numpy matrices, quaternions in ROS order (x, y, z, w).

Conventions used across dad_ros: `T_a_b` is the pose of frame b expressed in frame a, so
`X_a = T_a_b @ X_b`; covariances of a pose `T` are of `delta = (rho, phi)` with
`T_true = T @ Exp(delta)` (a right perturbation, in b's frame), translation first as REP 103
orders `PoseWithCovariance`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

#: A 3x3 or 4x4 (or 6x6) float64 matrix.
Matrix = NDArray[np.float64]
#: A vector: a quaternion, a position, a rotation or twist vector, as a sequence or an array.
VectorLike = Sequence[float] | NDArray[np.float64] | NDArray[np.float32]


def quat_to_matrix(q: VectorLike) -> Matrix:
    """3x3 rotation of a quaternion (x, y, z, w); it is normalised first."""
    x, y, z, w = (float(v) for v in np.asarray(q, dtype=np.float64).ravel())
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not n > 0 or not math.isfinite(n):
        raise ValueError(f'quaternion {list(q)} has no rotation (zero or non-finite norm)')
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(r: Matrix) -> NDArray[np.float64]:
    """Quaternion (x, y, z, w) with w >= 0 of a 3x3 rotation (Shepperd's stable branch)."""
    m = np.asarray(r, dtype=np.float64)[:3, :3]
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
    out = np.array(q)
    out /= np.linalg.norm(out)
    return -out if out[3] < 0 else out


def make_transform(position: VectorLike,
                   quaternion: VectorLike) -> Matrix:
    """4x4 transform from a translation and a quaternion (x, y, z, w)."""
    t = np.eye(4)
    t[:3, :3] = quat_to_matrix(quaternion)
    t[:3, 3] = np.asarray(position, dtype=np.float64).ravel()[:3]
    return t


def split_transform(t: Matrix) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(translation xyz, quaternion xyzw with w >= 0) of a 4x4 transform."""
    t = np.asarray(t, dtype=np.float64)
    return t[:3, 3].copy(), matrix_to_quat(t[:3, :3])


def invert(t: Matrix) -> Matrix:
    """Inverse of a rigid 4x4 transform (no general matrix inverse)."""
    t = np.asarray(t, dtype=np.float64)
    out = np.eye(4)
    r = t[:3, :3]
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t[:3, 3]
    return out


def rotation_angle_deg(r: Matrix) -> float:
    """Angle of a rotation (3x3 or the rotation block of a 4x4) in degrees."""
    m = np.asarray(r, dtype=np.float64)[:3, :3]
    c = (np.trace(m) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def transform_error(estimate: Matrix, truth: Matrix) -> tuple[float, float]:
    """(translation error m, rotation error deg) of `estimate` against `truth`."""
    delta = invert(truth) @ np.asarray(estimate, dtype=np.float64)
    return float(np.linalg.norm(delta[:3, 3])), rotation_angle_deg(delta)


def skew(v: VectorLike) -> Matrix:
    """The cross-product matrix: `skew(v) @ u == cross(v, u)`."""
    x, y, z = (float(a) for a in np.asarray(v, dtype=np.float64).ravel())
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


#: Translation-first tangent order -> GTSAM's rotation-first Pose3 order (its own inverse).
_GTSAM_ORDER = [3, 4, 5, 0, 1, 2]


def to_gtsam_order(cov: Matrix) -> Matrix:
    """A translation-first 6x6 covariance reordered to GTSAM's rotation-first Pose3 tangent.

    Both are right perturbations (GTSAM's `retract(x, xi) = x Expmap(xi)`), so only the two
    3x3 blocks swap; applied twice it gives the input back.
    """
    c = np.asarray(cov, dtype=np.float64)
    return c[np.ix_(_GTSAM_ORDER, _GTSAM_ORDER)]


def adjoint(t: Matrix) -> Matrix:
    """6x6 adjoint of T = (R, p) for tangent vectors ordered (translation, rotation).

    A right-perturbation covariance of a pose in frame b moves to frame a as
    `Ad(T_a_b) @ cov @ Ad(T_a_b).T`.
    """
    t = np.asarray(t, dtype=np.float64)
    r, p = t[:3, :3], t[:3, 3]
    out = np.zeros((6, 6))
    out[:3, :3] = r
    out[:3, 3:] = skew(p) @ r
    out[3:, 3:] = r
    return out


#: Pose of the camera optical frame (z forward, x right, y down) in a REP 103 body frame
#: (x forward, y left, z up) when the two share an origin.
OPTICAL_IN_BODY = np.array([
    [0.0, 0.0, 1.0, 0.0],
    [-1.0, 0.0, 0.0, 0.0],
    [0.0, -1.0, 0.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
])


def so3_exp(phi: VectorLike) -> Matrix:
    """Rotation matrix of a rotation vector (Rodrigues)."""
    w = np.asarray(phi, dtype=np.float64).ravel()[:3]
    angle = float(np.linalg.norm(w))
    k = skew(w)
    if angle < 1e-8:
        return np.eye(3) + k + 0.5 * k @ k
    return (np.eye(3) + math.sin(angle) / angle * k
            + (1.0 - math.cos(angle)) / angle ** 2 * k @ k)


def so3_log(r: Matrix) -> NDArray[np.float64]:
    """Rotation vector of a rotation matrix (angle in [0, pi]), accurate up to pi.

    The angle is `atan2(sin, cos)` with the sine from the skew part and the cosine from the
    trace, accurate everywhere (`acos` of the trace loses half the digits near 0 and pi).
    Beyond 2 pi / 3 the axis comes from the symmetric part, `(R + R^T) / 2 - cos I =
    (1 - cos) a a^T`, which is well conditioned there, with its sign taken from the skew part;
    the skew part alone shrinks to nothing as the angle nears pi.
    """
    m = np.asarray(r, dtype=np.float64)[:3, :3]
    vee = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    sin = 0.5 * float(np.linalg.norm(vee))
    cos = 0.5 * (float(np.trace(m)) - 1.0)
    angle = math.atan2(sin, cos)
    if angle < 1e-8:
        return 0.5 * vee
    if cos > -0.5:
        return angle / (2.0 * sin) * vee
    sym = 0.5 * (m + m.T) - cos * np.eye(3)
    i = int(np.argmax(np.diag(sym)))
    axis = sym[i] / math.sqrt(max(sym[i, i] * (1.0 - cos), 1e-300))
    if axis @ vee < 0:
        axis = -axis
    return angle * axis / np.linalg.norm(axis)


def _left_jacobian(phi: NDArray[np.float64]) -> Matrix:
    angle = float(np.linalg.norm(phi))
    k = skew(phi)
    if angle < 1e-8:
        return np.eye(3) + 0.5 * k
    return (np.eye(3) + (1.0 - math.cos(angle)) / angle ** 2 * k
            + (angle - math.sin(angle)) / angle ** 3 * k @ k)


def se3_exp(xi: VectorLike) -> Matrix:
    """4x4 transform of a twist (rho, phi): translation part first, as covariances here are."""
    v = np.asarray(xi, dtype=np.float64).ravel()
    out = np.eye(4)
    out[:3, :3] = so3_exp(v[3:6])
    out[:3, 3] = _left_jacobian(v[3:6]) @ v[:3]
    return out


def se3_log(t: Matrix) -> NDArray[np.float64]:
    """Twist (rho, phi) of a 4x4 transform; inverse of `se3_exp`.

    The error of an estimate against the truth in the right-perturbation convention is
    `se3_log(invert(estimate) @ truth)`: `truth = estimate @ se3_exp(delta)`.
    """
    m = np.asarray(t, dtype=np.float64)
    phi = so3_log(m[:3, :3])
    rho = np.linalg.solve(_left_jacobian(phi), m[:3, 3])
    return np.concatenate([rho, phi])


def gauss_newton(t: Matrix, normal_equations: Callable[[Matrix], tuple[Matrix, Matrix] | None],
                 iterations: int) -> Matrix:
    """Left-update Gauss-Newton on SE(3) from `normal_equations(t) -> (J^T W J, J^T W e)`.

    Stops early, keeping the last good pose, when the system cannot be built or solved, the
    step is not finite, or it is tiny.
    """
    for _ in range(iterations):
        ne = normal_equations(t)
        if ne is None:
            break
        try:
            step = -np.linalg.solve(ne[0], ne[1])
        except np.linalg.LinAlgError:
            break
        if not np.all(np.isfinite(step)):
            break
        t = se3_exp(step) @ t
        if np.linalg.norm(step) < 1e-9:
            break
    return t
