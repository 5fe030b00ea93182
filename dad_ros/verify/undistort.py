"""Keypoints without lens distortion, so PnP and back-projection can use the pinhole K.

RGB-D drivers often publish `image_raw` with a calibrated plumb_bob or rational_polynomial
distortion (and fisheye lenses equidistant); ignoring it bends every ray by up to several
pixels at the image edge, which verification then reads as a pose error. OpenCV inverts all
three models; the depth stays sampled at the observed (distorted) pixel, where it was measured.
"""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

from dad_ros.data.frame import Intrinsics

#: Iterations and tolerance of OpenCV's inverse distortion (the default 5 leave ~0.1 px).
CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)


def undistort_pixels(pixels: npt.ArrayLike, camera: Intrinsics) -> npt.NDArray[np.float32]:
    """Observed pixels [N, 2] -> where a pinhole camera with the same K would see them."""
    pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
    if not camera.distorted or pts.shape[0] == 0:
        return np.asarray(pixels, dtype=np.float32).reshape(-1, 2)
    k = camera.matrix()
    d = np.asarray(camera.distortion, dtype=np.float64)
    if camera.distortion_model == 'equidistant':
        out = cv2.fisheye.undistortPoints(pts, k, d[:4], P=k, criteria=CRITERIA)
    else:
        n = 8 if camera.distortion_model == 'rational_polynomial' else 5
        out = cv2.undistortPoints(pts, k, d[:n], P=k, criteria=CRITERIA)
    return np.asarray(out, dtype=np.float32).reshape(-1, 2)


def distort_points(points: npt.ArrayLike, camera: Intrinsics) -> npt.NDArray[np.float64]:
    """Project camera-frame 3-D points [N, 3] through the distorted camera (tests, demos)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 1, 3)
    zero = np.zeros(3)
    k = camera.matrix()
    d = np.asarray(camera.distortion, dtype=np.float64)
    if camera.distortion_model == 'equidistant':
        out, _ = cv2.fisheye.projectPoints(pts, zero, zero, k, d[:4])
    else:
        out, _ = cv2.projectPoints(pts, zero, zero, k, d if camera.distorted else None)
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)
