"""The records every frame source yields: a timestamped RGB image, metric depth and a pose.

Bags, WildCross folders, the synthetic forest and the live node all produce these, so the model,
training, evaluation and map code never see where a frame came from.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Pose:
    """A rigid pose in a world frame.

    Attributes:
        position: float64 [3], metres (x, y, z).
        orientation: float64 [4], unit quaternion in ROS order (x, y, z, w).

    """

    position: np.ndarray
    orientation: np.ndarray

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

    """

    stamp: float
    rgb: np.ndarray
    depth: np.ndarray | None = None
    pose: Pose | None = None
    frame_id: str = ''
    index: int = 0


def yaw_to_quaternion(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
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
