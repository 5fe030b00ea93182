"""Calibration frames for post-training quantisation: forest views the project renders itself.

INT8 quantisation needs the activation ranges of frames like the ones the robot will see.
The simulated forest (`dad_ros.sim.forest`) gives RGB and depth of the same views, with each
traversal in its own light and season, without a dataset to download; the frames are seeded,
so a quantised graph is reproducible and its cache key can name them (`CALIBRATION_FORMAT`,
count, seed). Views come from several traversals, round robin, so every look is sampled.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from torch import Tensor

from dad_ros.model.preprocess import Preprocessor

#: Bump when the frames for a given (count, seed, size) change: cached INT8 graphs then
#: no longer match and are quantised again.
CALIBRATION_FORMAT = 1
#: Traversals the frames are drawn from (each its own appearance).
TRAVERSALS = 4
#: Metres between two calibration views along one traversal.
SPACING_M = 15.0


@dataclass(frozen=True)
class CalibrationSpec:
    """Which calibration frames: how many, from which forest, at which network input size."""

    count: int = 16
    seed: int = 0

    def meta(self) -> dict[str, int]:
        """The part of a cache key that names these frames."""
        return {'calibration_format': CALIBRATION_FORMAT, 'count': self.count, 'seed': self.seed}


def render_views(spec: CalibrationSpec, camera_size: tuple[int, int]
                 ) -> list[tuple[np.ndarray, np.ndarray]]:
    """(uint8 RGB [H, W, 3], depth in metres [H, W]) of `spec.count` forest views.

    `camera_size` is (height, width) of the rendered image.
    """
    from dad_ros.sim.forest import Camera, Forest, camera_pose, plan_traversal

    per = -(-spec.count // TRAVERSALS)
    forest = Forest(seed=spec.seed, path_length=SPACING_M * (per + 20) * 2)
    cam = Camera(width=camera_size[1], height=camera_size[0])
    travs = [plan_traversal(forest, i, SPACING_M * per, SPACING_M) for i in range(TRAVERSALS)]
    views = []
    for k in range(spec.count):
        trav = travs[k % TRAVERSALS]
        x, y, yaw = camera_pose(forest, trav, float(k // TRAVERSALS))
        views.append(forest.render(x, y, yaw, cam, trav.appearance))
    return views


def calibration_batches(spec: CalibrationSpec, pre: Preprocessor, batch: int = 1
                        ) -> list[tuple[Tensor, Tensor]]:
    """Preprocessed (rgb [b, 3, h, w], depth [b, 1, h, w]) batches of the calibration views.

    Rendered at the network's input size (4:3 views would be squeezed for a square input
    anyway, as the Pillow resize does for camera frames).
    """
    views = render_views(spec, pre.image_size)
    out = []
    for i in range(0, len(views), batch):
        chunk = views[i:i + batch]
        rgb, depth = pre.batch([v[0] for v in chunk], [v[1] for v in chunk])
        assert depth is not None  # depths were given
        out.append((rgb, depth))
    return out
