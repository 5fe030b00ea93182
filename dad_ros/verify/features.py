"""Local features of one RGB-D keyframe: SIFT where depth is valid, lifted to 3-D, as bytes.

Extracted once per keyframe and stored with it, so verifying a candidate later costs one match
and one RANSAC, never a re-extraction. Conventions: keypoints in OpenCV pixel coordinates
(pixel centres at integers), 3-D points in the camera optical frame (z forward, x right, y
down), metres, NaN where the keypoint has no usable depth; depth along the optical axis.
"""

from __future__ import annotations

import struct
import warnings
import zlib
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dad_ros.data.frame import Intrinsics
from dad_ros.errors import DadRosError, ImageFormatError
from dad_ros.verify.config import VerifyConfig

#: First bytes of every feature blob; the digit after it is the format version.
MAGIC = b'DADFEAT'
VERSION = 1
DESCRIPTOR_SIZE = 128
# magic+version, flags, keypoints, descriptor size, width, height, fx, fy, cx, cy, coverage
_HEADER = struct.Struct('<8sHHIHHII4dd')


class FeatureFormatError(DadRosError):
    """A feature blob that is not dad_ros features, is newer than this code, or is corrupt."""


@dataclass(frozen=True, eq=False)
class Features:
    """SIFT keypoints of one frame with their 3-D points.

    Attributes:
        keypoints: float32 [N, 2] pixel coordinates (u, v).
        descriptors: uint8 [N, 128] SIFT descriptors (OpenCV's SIFT values are whole numbers
            in 0..255, so uint8 loses nothing).
        points: float32 [N, 3] optical-frame points, metres; NaN rows have no depth.
        intrinsics: the camera of the image the keypoints come from.
        depth_coverage: fraction of pixels with valid depth in range (0 means no depth at all,
            which explains an empty feature set).

    """

    keypoints: NDArray[np.float32]
    descriptors: NDArray[np.uint8]
    points: NDArray[np.float32]
    intrinsics: Intrinsics
    depth_coverage: float = 1.0

    def __post_init__(self) -> None:
        kp = np.ascontiguousarray(self.keypoints, dtype=np.float32).reshape(-1, 2)
        n = kp.shape[0]
        desc = np.ascontiguousarray(self.descriptors, dtype=np.uint8).reshape(n, DESCRIPTOR_SIZE)
        pts = np.ascontiguousarray(self.points, dtype=np.float32).reshape(n, 3)
        object.__setattr__(self, 'keypoints', kp)
        object.__setattr__(self, 'descriptors', desc)
        object.__setattr__(self, 'points', pts)
        object.__setattr__(self, 'depth_coverage', float(self.depth_coverage))

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    @property
    def has_depth(self) -> NDArray[np.bool_]:
        """Which keypoints have a 3-D point (bool [N])."""
        return np.asarray(np.isfinite(self.points).all(axis=1), dtype=np.bool_)  # [N] already

    # -- serialisation ----------------------------------------------------------------------

    def to_bytes(self) -> bytes:
        """Versioned little-endian blob with a CRC32 trailer (see docs/verify.md)."""
        k = self.intrinsics
        header = _HEADER.pack(MAGIC + bytes([48 + VERSION]), 0, 0, len(self), DESCRIPTOR_SIZE, 0,
                              k.width, k.height, k.fx, k.fy, k.cx, k.cy, self.depth_coverage)
        body = b''.join([header, self.keypoints.astype('<f4').tobytes(),
                         self.descriptors.tobytes(), self.points.astype('<f4').tobytes()])
        return body + struct.pack('<I', zlib.crc32(body))

    @classmethod
    def from_bytes(cls, blob: bytes | bytearray | memoryview) -> Features:
        """Inverse of `to_bytes`.

        Raises:
            FeatureFormatError: not a feature blob, a newer version, truncated or corrupt.

        """
        data = bytes(blob)
        if not data.startswith(MAGIC):
            raise FeatureFormatError('not a dad_ros feature blob (no DADFEAT header)')
        if len(data) < _HEADER.size + 4:
            raise FeatureFormatError(f'corrupt feature blob (truncated to {len(data)} bytes)')
        version = data[len(MAGIC)] - 48
        if version != VERSION:
            raise FeatureFormatError(f'feature blob version {version}; this dad_ros reads '
                                     f'version {VERSION} (re-extract the features)')
        (crc,) = struct.unpack('<I', data[-4:])
        if zlib.crc32(data[:-4]) != crc:
            raise FeatureFormatError('corrupt feature blob (checksum mismatch)')
        (_, _, _, n, dim, _, width, height, fx, fy, cx, cy,
         coverage) = _HEADER.unpack_from(data)
        expected = _HEADER.size + n * (8 + dim + 12) + 4
        if dim != DESCRIPTOR_SIZE or len(data) != expected:
            raise FeatureFormatError(f'corrupt feature blob ({len(data)} bytes, expected '
                                     f'{expected} for {n} keypoints of {dim} values)')
        offset = _HEADER.size
        kp = np.frombuffer(data, '<f4', n * 2, offset).reshape(n, 2)
        offset += n * 8
        desc = np.frombuffer(data, np.uint8, n * dim, offset).reshape(n, dim)
        offset += n * dim
        pts = np.frombuffer(data, '<f4', n * 3, offset).reshape(n, 3)
        try:
            intrinsics = Intrinsics(fx, fy, cx, cy, width, height)
        except ValueError as err:
            raise FeatureFormatError(f'corrupt feature blob ({err})') from None
        return cls(kp.copy(), desc.copy(), pts.copy(), intrinsics, coverage)


def _gray(rgb: ArrayLike) -> NDArray[np.uint8]:
    import cv2

    image = np.asarray(rgb)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2:
        gray = image
    elif image.ndim == 3 and image.shape[2] in (3, 4):
        gray = cv2.cvtColor(np.ascontiguousarray(image[:, :, :3]), cv2.COLOR_RGB2GRAY)
    else:
        raise ImageFormatError(f'expected an RGB or grey image, got shape {image.shape}')
    if gray.dtype != np.uint8:
        if gray.dtype.kind == 'f':
            gray = np.clip(np.nan_to_num(gray) * 255.0, 0, 255).astype(np.uint8)
        else:  # 16-bit: keep the top byte
            gray = (gray.astype(np.uint32) >> 8).astype(np.uint8)
    return np.ascontiguousarray(gray)


def _lift_depths(depth: NDArray[np.float32], keypoints: NDArray[np.float32], edge_ratio: float
                 ) -> NDArray[np.float32]:
    """Depth of each keypoint from its 3x3 window, NaN on silhouettes and holes.

    Where the valid window values agree within `edge_ratio` of their median: bilinear
    interpolation at the sub-pixel position when its 4 neighbours are valid, else the nearest
    pixel, else the median of at least 5 valid values. NaN otherwise (a point on a trunk's
    rim would land on the background).
    """
    h, w = depth.shape
    u = np.clip(np.rint(keypoints[:, 0]).astype(np.int64), 0, w - 1)
    v = np.clip(np.rint(keypoints[:, 1]).astype(np.int64), 0, h - 1)
    offsets = np.array([-1, 0, 1])
    uu = np.clip(u[:, None, None] + offsets[None, None, :], 0, w - 1)
    vv = np.clip(v[:, None, None] + offsets[None, :, None], 0, h - 1)
    window = depth[vv, uu].reshape(-1, 9)
    valid = np.isfinite(window)
    count = valid.sum(axis=1)
    out = np.full(len(keypoints), np.nan, dtype=np.float32)
    if not count.any():
        return out
    with np.errstate(invalid='ignore'), warnings.catch_warnings():
        warnings.simplefilter('ignore', RuntimeWarning)  # all-NaN windows: NaN is the answer
        median = np.nanmedian(window, axis=1)
        spread = np.nanmax(window, axis=1) - np.nanmin(window, axis=1)
    consistent = spread <= edge_ratio * median
    centre = window[:, 4]
    use_centre = np.isfinite(centre) & consistent
    use_median = ~use_centre & consistent & (count >= 5)
    out[use_centre] = centre[use_centre]
    out[use_median] = median[use_median]
    # bilinear at the sub-pixel keypoint where its 4 neighbours are valid: on ground seen at a
    # grazing angle depth changes by several cm per pixel, and rounding would add that error
    x, y = keypoints[:, 0].astype(np.float64), keypoints[:, 1].astype(np.float64)
    x0 = np.clip(np.floor(x).astype(np.int64), 0, w - 2)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, h - 2)
    fx, fy = np.clip(x - x0, 0, 1), np.clip(y - y0, 0, 1)
    quad = np.stack([depth[y0, x0], depth[y0, x0 + 1], depth[y0 + 1, x0],
                     depth[y0 + 1, x0 + 1]], axis=1)
    bilinear = ((1 - fy) * ((1 - fx) * quad[:, 0] + fx * quad[:, 1])
                + fy * ((1 - fx) * quad[:, 2] + fx * quad[:, 3]))
    smooth = use_centre & np.isfinite(quad).all(axis=1)
    out[smooth] = bilinear[smooth]
    return out


def extract_features(rgb: ArrayLike, depth: ArrayLike | None, intrinsics: Intrinsics,
                     config: VerifyConfig | None = None) -> Features:
    """SIFT keypoints where depth is valid, with their 3-D points.

    Args:
        rgb: uint8 [H, W, 3] RGB (or a grey image).
        depth: float32 [H, W] metres, NaN invalid (`dad_ros.data.images.metric_depth`),
            pixel-aligned with `rgb`; None when there is no depth (then nothing is detected:
            features without 3-D points cannot anchor a loop).
        intrinsics: the camera; scaled if it was given for another size of the same aspect.
        config: thresholds (default VerifyConfig()).

    Returns:
        Features; an empty set (never an exception) for a black, textureless or all-invalid
        depth image.

    Raises:
        ImageFormatError: depth and image sizes differ, or intrinsics of another aspect ratio.

    """
    import cv2

    cfg = config or VerifyConfig()
    gray = _gray(rgb)
    h, w = gray.shape
    try:
        camera = intrinsics.for_size(w, h)
    except ValueError as err:
        raise ImageFormatError(str(err)) from None
    empty = Features(np.zeros((0, 2), dtype=np.float32),
                     np.zeros((0, DESCRIPTOR_SIZE), dtype=np.uint8),
                     np.zeros((0, 3), dtype=np.float32), camera, 0.0)
    if depth is None:
        return empty
    depth = np.asarray(depth, dtype=np.float32)
    if depth.shape != (h, w):
        raise ImageFormatError(f'depth is {depth.shape[1]}x{depth.shape[0]} but the image is '
                               f'{w}x{h}; register depth to the colour image first')
    with np.errstate(invalid='ignore'):
        valid = np.isfinite(depth) & (depth >= cfg.min_depth_m) & (depth <= cfg.max_depth_m)
    coverage = float(valid.mean())
    if coverage == 0.0:
        return empty
    depth = np.where(valid, depth, np.float32(np.nan))
    mask = valid.astype(np.uint8) * 255
    if cfg.mask_dilate_px > 0:
        size = 2 * cfg.mask_dilate_px + 1
        mask = cv2.dilate(mask, np.ones((size, size), np.uint8))
    if cfg.clahe_clip > 0:
        grid = (cfg.clahe_grid, cfg.clahe_grid)
        clahe = cv2.createCLAHE(clipLimit=cfg.clahe_clip, tileGridSize=grid)
        gray = np.asarray(clahe.apply(gray), dtype=np.uint8)  # uint8 in, uint8 out
    # all seven arguments: with six, OpenCV's other overload reads CV_8U (0) as
    # enable_precise_upscale and returns float32 descriptors (the same whole numbers)
    sift = cv2.SIFT.create(cfg.max_features, cfg.sift_octave_layers, cfg.contrast_threshold,
                           10.0, 1.6, cv2.CV_8U, cfg.sift_precise_upscale)
    keypoints, descriptors = sift.detectAndCompute(
        gray, None if cfg.detect_without_depth else mask)
    if descriptors is None or not keypoints:
        return Features(empty.keypoints, empty.descriptors, empty.points, camera, coverage)
    from dad_ros.verify.undistort import undistort_pixels

    observed = np.array([k.pt for k in keypoints], dtype=np.float32)
    z = _lift_depths(depth, observed, cfg.depth_edge_ratio)  # depth where it was measured
    kp = undistort_pixels(observed, camera)  # pinhole pixels from here on (PnP, lifting)
    camera = camera.pinhole()
    points = np.stack([(kp[:, 0] - camera.cx) / camera.fx * z,
                       (kp[:, 1] - camera.cy) / camera.fy * z, z], axis=1)
    # uint8 already: the SIFT above is created with descriptorType CV_8U
    return Features(kp, np.asarray(descriptors, dtype=np.uint8), points, camera, coverage)
