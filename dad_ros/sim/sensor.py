"""Camera and depth-sensor defects for generated pairs: what a real RGB-D robot adds.

Why: the renderer's images are sharp, noise-free and evenly exposed, and its depth has one
noise law (sigma = 0.0008 Z^2, holes); real sensors differ from each other and from that.
`dad_ros.sim.pairs` applies these per image under a `Style` (the `hard` preset); each
function is deterministic in its random generator.

Depth models (sigma in metres at range Z, f the focal length in pixels):

- `quadratic`: the renderer's own noise (applied while rendering), kept as it was.
- `active_stereo` (RealSense D435-like: 50 mm baseline, IR projector): disparity noise 0.08 px
  and 1/32 px disparity steps, so sigma = Z^2 0.08 / (f b); no return beyond 10 m; flying pixels
  and dropouts along depth edges; an invalid band on the left, as wide as the disparity at the
  nearest range the matcher searches.
- `passive_stereo` (ZED-like: 120 mm baseline, no projector): disparity noise 0.25 px, no
  depth where the left image has no texture, foreground fattened by 3 px at depth edges.
- `tof` (Azure-Kinect-like time of flight): sigma = 2 mm + 0.2 % of Z, no return beyond 6 m
  or on dark surfaces (low return), mixed-pixel values between fore- and background at edges.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

DEPTH_MODELS = ('quadratic', 'active_stereo', 'passive_stereo', 'tof')


def motion_blur(rgb: NDArray[np.uint8], length_px: float, angle_rad: float) -> NDArray[np.uint8]:
    """Linear motion blur of `length_px` pixels along `angle_rad` (0 = horizontal)."""
    import cv2

    if length_px < 1.0:
        return rgb
    size = int(math.ceil(length_px)) | 1
    kernel = np.zeros((size, size), np.float32)
    c = size // 2
    dx, dy = math.cos(angle_rad) * length_px / 2, math.sin(angle_rad) * length_px / 2
    cv2.line(kernel, (round(c - dx), round(c - dy)), (round(c + dx), round(c + dy)), 1.0, 1,
             cv2.LINE_AA)
    kernel /= kernel.sum()
    # ddepth -1: uint8 in, uint8 out
    return np.asarray(cv2.filter2D(rgb, -1, kernel, borderType=cv2.BORDER_REFLECT),
                      dtype=np.uint8)


def exposure(rgb: NDArray[np.uint8], stops: float) -> NDArray[np.uint8]:
    """Scale the image by 2**stops, clipping what saturates (auto-exposure gets it wrong)."""
    if stops == 0.0:
        return rgb
    scaled = rgb.astype(np.float32) * np.float32(2.0 ** stops) + 0.5
    return np.clip(scaled, 0, 255).astype(np.uint8)


def sensor_noise(rgb: NDArray[np.uint8], rng: np.random.Generator, read_dn: float,
                 shot_gain: float) -> NDArray[np.uint8]:
    """Poisson-Gaussian sensor noise: variance read_dn^2 + shot_gain * value (digital numbers)."""
    if read_dn <= 0 and shot_gain <= 0:
        return rgb
    x = rgb.astype(np.float32)
    sigma = np.sqrt(np.float32(read_dn) ** 2 + np.float32(shot_gain) * x)
    noisy = x + sigma * rng.standard_normal(x.shape, dtype=np.float32)
    return np.clip(noisy + 0.5, 0, 255).astype(np.uint8)


def _edges(depth: NDArray[np.float32], ratio: float = 0.05
           ) -> tuple[NDArray[np.bool_], NDArray[np.float32], NDArray[np.float32]]:
    """Pixels at a depth discontinuity (3x3 spread over `ratio`), with the local min and max."""
    import cv2

    filled = np.where(np.isfinite(depth), depth, 1e3).astype(np.float32)
    kernel = np.ones((3, 3), np.uint8)
    lo = np.asarray(cv2.erode(filled, kernel), dtype=np.float32)  # float32 in, float32 out
    hi = np.asarray(cv2.dilate(filled, kernel), dtype=np.float32)
    return (hi - lo) > ratio * lo, lo, hi


def _stereo(depth: NDArray[np.float32], rng: np.random.Generator, fx: float, baseline: float,
            sigma_px: float, step_px: float, max_range: float) -> NDArray[np.float32]:
    """Depth through noisy, quantised disparity (NaN where no match)."""
    out = depth.astype(np.float32, copy=True)
    fb = np.float32(fx * baseline)
    with np.errstate(divide='ignore', invalid='ignore'):
        disparity = fb / out
        disparity += np.float32(sigma_px) * rng.standard_normal(out.shape, dtype=np.float32)
        disparity = np.round(disparity / np.float32(step_px)) * np.float32(step_px)
        out = np.where(disparity > 0, fb / disparity, np.nan).astype(np.float32)
    out[~(out <= max_range)] = np.nan
    return out


def active_stereo(depth: NDArray[np.float32], rng: np.random.Generator, fx: float
                  ) -> NDArray[np.float32]:
    """RealSense D435-like depth from clean depth (see the module docstring)."""
    edge, lo, hi = _edges(depth)
    out = _stereo(depth, rng, fx, 0.05, 0.08, 1.0 / 32.0, 10.0)
    flying = edge & (rng.random(depth.shape) < 0.5)
    mix = rng.random(depth.shape, dtype=np.float32)
    out[flying] = (lo + mix * (hi - lo))[flying]
    out[edge & ~flying] = np.nan
    band = min(depth.shape[1] // 8, int(fx * 0.05 / 0.3))  # disparity at 0.3 m minimum range
    out[:, :band] = np.nan
    out[~(out <= 10.0)] = np.nan
    return out


def passive_stereo(depth: NDArray[np.float32], rgb: NDArray[np.uint8], rng: np.random.Generator,
                   fx: float) -> NDArray[np.float32]:
    """ZED-like passive stereo depth: no depth on untextured image areas, fattened edges."""
    import cv2

    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    mean = cv2.blur(gray, (9, 9))
    texture = np.sqrt(np.maximum(cv2.blur(gray * gray, (9, 9)) - mean * mean, 0))
    out = _stereo(depth, rng, fx, 0.12, 0.25, 1.0 / 16.0, 20.0)
    edge, lo, _ = _edges(depth)
    fat = cv2.dilate(edge.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    near = cv2.erode(np.where(np.isfinite(out), out, 1e3).astype(np.float32),
                     np.ones((7, 7), np.uint8))
    out[fat] = near[fat]  # the foreground bleeds over the background
    out[texture < 3.0] = np.nan
    out[~(out <= 20.0)] = np.nan
    return out


def tof(depth: NDArray[np.float32], rgb: NDArray[np.uint8], rng: np.random.Generator
        ) -> NDArray[np.float32]:
    """Azure-Kinect-like time-of-flight depth: short range, low-return dropouts, mixed pixels."""
    out = depth.astype(np.float32, copy=True)
    sigma = np.float32(0.002) + np.float32(0.002) * out
    with np.errstate(invalid='ignore'):
        out += sigma * rng.standard_normal(out.shape, dtype=np.float32)
    edge, lo, hi = _edges(depth)
    mix = rng.random(depth.shape, dtype=np.float32)
    out[edge] = (lo + mix * (hi - lo))[edge]
    dark = rgb.astype(np.float32).mean(axis=2) < 12.0
    out[dark | ~(out <= 6.0)] = np.nan
    return out
