"""The records every frame source yields: a timestamped RGB image, metric depth and a pose.

Bags, WildCross folders, the synthetic forest and the live node all produce these, so the model,
training, evaluation and map code never see where a frame came from.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt


class CameraInfoLike(Protocol):
    """The sensor_msgs/CameraInfo fields always read.

    K, D and the distortion model are looked up by name: ROS 1 spells them `K` and `D`.
    """

    width: int
    height: int


@dataclass(frozen=True, eq=False)
class Pose:
    """A rigid pose in a world frame.

    Attributes:
        position: float64 [3], metres (x, y, z).
        orientation: float64 [4], unit quaternion in ROS order (x, y, z, w).

    """

    position: npt.NDArray[np.float64]
    orientation: npt.NDArray[np.float64]

    def __post_init__(self) -> None:
        position = np.asarray(self.position, dtype=np.float64).reshape(-1)
        orientation = np.asarray(self.orientation, dtype=np.float64).reshape(-1)
        if position.shape != (3,) or orientation.shape != (4,):
            msg = (f'a pose needs 3 position and 4 quaternion values, got {position.size} and '
                   f'{orientation.size}')
            raise ValueError(msg)
        norm = float(np.linalg.norm(orientation))
        if np.isfinite(norm) and norm > 0:
            orientation = orientation / norm
        object.__setattr__(self, 'position', position)
        object.__setattr__(self, 'orientation', orientation)

    @property
    def yaw(self) -> float:
        """Heading about +z in radians (the direction a ground robot faces)."""
        x, y, z, w = self.orientation
        return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))

    def is_finite(self) -> bool:
        """Whether every value is a real number (sequence files store NaN for 'no pose')."""
        return bool(np.isfinite(self.position).all() and np.isfinite(self.orientation).all())

    def __repr__(self) -> str:
        p = ', '.join(f'{v:.3f}' for v in self.position)
        q = ', '.join(f'{v:.3f}' for v in self.orientation)
        return f'Pose(position=[{p}], orientation=[{q}])'


#: CameraInfo distortion models OpenCV undistorts, and the coefficients each needs.
DISTORTION_MODELS = {'plumb_bob': 5, 'rational_polynomial': 8, 'equidistant': 4}


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera's intrinsics in OpenCV's pixel convention (pixel centres at integers).

    The convention of `sensor_msgs/CameraInfo.k` and of OpenCV keypoints: pixel (0, 0) covers
    [-0.5, 0.5]^2, so a centred principal point of a W-pixel image is cx = (W - 1) / 2.
    Lens distortion is CameraInfo's (`distortion_model`, `d`): empty or all zero for rectified
    images; `dad_ros.verify.undistort` removes it from keypoints before estimation.

    Attributes:
        fx, fy: focal lengths in pixels.
        cx, cy: principal point, pixels.
        width, height: the image size these values apply to.
        distortion_model: plumb_bob, rational_polynomial, equidistant, or '' (none).
        distortion: the model's coefficients (scale-free: resizing keeps them).

    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion_model: str = ''
    distortion: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy)
        if not all(math.isfinite(float(v)) for v in values):
            raise ValueError(f'intrinsics must be finite, got fx, fy, cx, cy = {values}')
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f'focal lengths must be positive, got fx={self.fx}, fy={self.fy}')
        if int(self.width) < 1 or int(self.height) < 1:
            raise ValueError(f'image size must be positive, got {self.width}x{self.height}')
        for name in ('fx', 'fy', 'cx', 'cy'):
            object.__setattr__(self, name, float(getattr(self, name)))
        object.__setattr__(self, 'width', int(self.width))
        object.__setattr__(self, 'height', int(self.height))
        object.__setattr__(self, 'distortion', tuple(float(v) for v in self.distortion))
        if self.distorted:
            needed = DISTORTION_MODELS.get(self.distortion_model)
            if needed is None:
                raise ValueError(f'distortion model {self.distortion_model!r} is not one of '
                                 f'{", ".join(DISTORTION_MODELS)}')
            if len(self.distortion) < needed:
                raise ValueError(f'distortion model {self.distortion_model} needs {needed} '
                                 f'coefficients, got {len(self.distortion)}')

    @property
    def distorted(self) -> bool:
        """Whether any distortion coefficient is non-zero."""
        return any(v != 0.0 for v in self.distortion)

    def pinhole(self) -> Intrinsics:
        """The same K without distortion (for keypoints already undistorted)."""
        return Intrinsics(self.fx, self.fy, self.cx, self.cy, self.width, self.height)

    @classmethod
    def from_matrix(cls, k: npt.ArrayLike, width: int, height: int) -> Intrinsics:
        """From a 3x3 K or its 9 row-major values (`CameraInfo.k`)."""
        m = np.asarray(k, dtype=np.float64).reshape(-1)
        if m.size != 9:
            raise ValueError(f'K needs 9 values, got {m.size}')
        return cls(fx=m[0], fy=m[4], cx=m[2], cy=m[5], width=width, height=height)

    @classmethod
    def from_camera_info(cls, msg: CameraInfoLike) -> Intrinsics:
        """From a `sensor_msgs/CameraInfo`-like object (`k` or ROS 1 `K`, `width`, `height`).

        Raises:
            ValueError: an uncalibrated camera (K all zero) or an inconsistent message.

        """
        k = getattr(msg, 'k', None)
        if k is None:
            k = getattr(msg, 'K', None)
        if k is None:
            raise ValueError('a CameraInfo message has no K matrix')
        plain = cls.from_matrix(k, int(msg.width), int(msg.height))
        d = getattr(msg, 'd', None)
        if d is None:
            d = getattr(msg, 'D', ())
        coefficients = tuple(float(v) for v in d)
        if not any(coefficients):  # rectified: the plain pinhole camera
            return plain
        model = str(getattr(msg, 'distortion_model', '') or '')
        return cls(plain.fx, plain.fy, plain.cx, plain.cy, plain.width, plain.height,
                   model, coefficients)

    def matrix(self) -> npt.NDArray[np.float64]:
        """3x3 K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The intrinsics of the same camera after resizing the image to width x height.

        Pixel centres move as u' = (u + 0.5) * s - 0.5, so the principal point does too.
        """
        sx, sy = width / self.width, height / self.height
        return Intrinsics(fx=self.fx * sx, fy=self.fy * sy, cx=(self.cx + 0.5) * sx - 0.5,
                          cy=(self.cy + 0.5) * sy - 0.5, width=width, height=height,
                          distortion_model=self.distortion_model, distortion=self.distortion)

    def for_size(self, width: int, height: int) -> Intrinsics:
        """These intrinsics for an image of width x height: scaled if the aspect ratio holds.

        Raises:
            ValueError: the image has another aspect ratio (a crop, or another camera).

        """
        if (width, height) == (self.width, self.height):
            return self
        if abs(width * self.height - height * self.width) > max(width, height):
            raise ValueError(f'intrinsics for {self.width}x{self.height} do not fit a '
                             f'{width}x{height} image (another aspect ratio)')
        return self.scaled(width, height)

    def as_dict(self) -> dict[str, float | int]:
        """JSON-friendly form."""
        return {'fx': self.fx, 'fy': self.fy, 'cx': self.cx, 'cy': self.cy,
                'width': self.width, 'height': self.height}


@dataclass(eq=False)
class Frame:
    """One synchronised RGB(-D) observation.

    Attributes:
        stamp: acquisition time of the RGB image, float seconds (header stamp).
        rgb: uint8 [H, W, 3], RGB channel order.
        depth: float32 [H', W'] metres along the optical axis, NaN where there is no measurement;
            None when the source has no depth.
        pose: camera/robot pose at `stamp` in the source's world frame, or None.
        frame_id: the optical frame of the RGB image.
        index: position of the frame in its source (before any `every` subsampling).
        intrinsics: the RGB camera's intrinsics (for this image size), or None when the
            source does not say.

    """

    stamp: float
    rgb: npt.NDArray[np.uint8]
    depth: npt.NDArray[np.float32] | None = None
    pose: Pose | None = None
    frame_id: str = ''
    index: int = 0
    intrinsics: Intrinsics | None = None


def yaw_to_quaternion(yaw: float, pitch: float = 0.0, roll: float = 0.0,
                      ) -> npt.NDArray[np.float64]:
    """Quaternion (x, y, z, w) of an intrinsic z-y-x (yaw, pitch, roll) rotation."""
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    return np.array([
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ])
