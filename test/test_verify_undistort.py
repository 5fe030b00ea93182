"""Keypoint undistortion (plumb_bob, rational_polynomial, equidistant) and what it buys PnP.

The generated pair: 200 points 2-6 m in front of a 640x480 camera with a real-camera-like
lens (RealSense-class plumb_bob k1 = -0.30; an 8-coefficient rational model; a fisheye), the
query camera moved 0.5 m and turned 10 degrees. PnP on the observed pixels with the pinhole K
(what verification did before) against PnP on undistorted pixels.
"""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from dad_ros.data.frame import Intrinsics
from dad_ros.util.se3 import make_transform
from dad_ros.verify.undistort import distort_points, undistort_pixels

LENSES = {
    'plumb_bob': (-0.30, 0.10, 0.001, -0.001, 0.0),
    # Azure Kinect colour camera class (k1 k2 p1 p2 k3 k4 k5 k6)
    'rational_polynomial': (0.50, -2.50, 0.0007, -0.0002, 1.45, 0.38, -2.33, 1.38),
    'equidistant': (-0.05, 0.01, -0.002, 0.0005),
}


def _camera(model: str) -> Intrinsics:
    return Intrinsics(380.0, 380.0, 319.5, 239.5, 640, 480, model, LENSES[model])


def _pair(camera: Intrinsics, seed: int = 0):
    """Points in the match camera, the query pose in it, and the query's observed pixels."""
    rng = np.random.default_rng(seed)
    points = np.column_stack([rng.uniform(-2, 2, 400), rng.uniform(-1.5, 1.5, 400),
                              rng.uniform(2, 6, 400)])
    h = np.radians(10) / 2
    t_match_query = make_transform([0.5, 0.0, 0.1], [0.0, np.sin(h), 0.0, np.cos(h)])
    in_query = (np.linalg.inv(t_match_query) @ np.column_stack(
        [points, np.ones(len(points))]).T).T[:, :3]
    pixels = distort_points(in_query, camera)
    inside = ((pixels >= 0) & (pixels < [camera.width, camera.height])).all(axis=1)
    return points[inside][:200], pixels[inside][:200], t_match_query


def _pnp_error(points: np.ndarray, pixels: np.ndarray, camera: Intrinsics,
               truth: np.ndarray) -> float:
    ok, rvec, tvec = cv2.solvePnP(points, pixels.astype(np.float64), camera.matrix(), None,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
    assert ok
    r, _ = cv2.Rodrigues(rvec)
    t_query_match = make_transform(tvec.ravel(), [0, 0, 0, 1])
    t_query_match[:3, :3] = r
    return float(np.linalg.norm(np.linalg.inv(t_query_match)[:3, 3] - truth[:3, 3]))


@pytest.mark.parametrize('model', sorted(LENSES))
def test_undistortion_inverts_the_lens(model) -> None:
    camera = _camera(model)
    rays = np.column_stack([np.random.default_rng(1).uniform(-0.6, 0.6, (50, 2)),
                            np.ones(50)])
    ideal = rays[:, :2] * camera.fx + [camera.cx, camera.cy]
    observed = distort_points(rays, camera)
    assert np.abs(observed - ideal).max() > 5.0  # a lens worth correcting
    np.testing.assert_allclose(undistort_pixels(observed, camera), ideal, atol=1e-3)


@pytest.mark.parametrize('model', sorted(LENSES))
def test_pnp_recovers_the_pose_once_keypoints_are_undistorted(model) -> None:
    camera = _camera(model)
    points, pixels, truth = _pair(camera)
    ignored = _pnp_error(points, pixels, camera, truth)
    corrected = _pnp_error(points, undistort_pixels(pixels, camera), camera, truth)
    assert corrected < 1e-3, corrected  # exact up to the solver
    assert ignored > 0.05, ignored  # what ignoring the lens cost (cm to dm, see docs/verify.md)


def test_camera_info_carries_the_distortion_and_rectified_is_untouched() -> None:
    msg = SimpleNamespace(k=[380.0, 0, 319.5, 0, 380.0, 239.5, 0, 0, 1], width=640, height=480,
                          distortion_model='plumb_bob', d=list(LENSES['plumb_bob']))
    camera = Intrinsics.from_camera_info(msg)
    assert camera.distorted and camera.distortion == LENSES['plumb_bob']
    half = camera.for_size(320, 240)
    assert half.distortion == camera.distortion  # coefficients are scale-free
    assert not camera.pinhole().distorted
    rectified = Intrinsics.from_camera_info(SimpleNamespace(
        k=msg.k, width=640, height=480, distortion_model='plumb_bob', d=[0.0] * 5))
    pixels = np.array([[10.0, 20.0], [600.0, 400.0]], np.float32)
    np.testing.assert_array_equal(undistort_pixels(pixels, rectified), pixels)


@pytest.mark.parametrize(('model', 'd', 'match'), [
    ('kannala', (0.1, 0, 0, 0), "distortion model 'kannala' is not one of plumb_bob"),
    ('rational_polynomial', (0.1, 0, 0, 0, 0), 'rational_polynomial needs 8 coefficients'),
])
def test_bad_distortion_is_one_line(model, d, match) -> None:
    with pytest.raises(ValueError, match=match):
        Intrinsics(380.0, 380.0, 319.5, 239.5, 640, 480, model, d)
