"""Forest views to calibrate INT8 quantisation on (`dad_ros.model.calibration`'s source).

Seeded, so a quantised graph is reproducible and its cache key can name the frames
(`CALIBRATION_FORMAT`, count, seed). Views come from several traversals, round robin, so
every light and season is sampled; RGB and depth of the same view, for the student.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from dad_ros.sim.forest import Camera, Forest, camera_pose, plan_traversal

#: Bump when the frames for a given (count, seed, size) change: cached INT8 graphs then no
#: longer match and are quantised again.
CALIBRATION_FORMAT = 1
#: Traversals the frames are drawn from (each its own appearance).
TRAVERSALS = 4
#: Metres between two calibration views along one traversal.
SPACING_M = 15.0


@dataclass(frozen=True)
class ForestCalibration:
    """`count` forest views of forest `seed`, rendered at the network's input size."""

    count: int = 16
    seed: int = 0

    def meta(self) -> dict[str, int | str]:
        """The part of a cache key that names these frames."""
        return {'source': 'forest', 'format': CALIBRATION_FORMAT, 'count': self.count,
                'seed': self.seed}

    def views(self, size: tuple[int, int]) -> list[tuple[NDArray[np.uint8], NDArray[np.float32]]]:
        """(uint8 RGB [H, W, 3], depth in metres [H, W]) of the views, (H, W) = size.

        Rendered at the input size itself (a 4:3 view would be squeezed for a square input
        anyway, as the Pillow resize does for camera frames).
        """
        per = -(-self.count // TRAVERSALS)
        forest = Forest(seed=self.seed, path_length=SPACING_M * (per + 20) * 2)
        cam = Camera(width=size[1], height=size[0])
        travs = [plan_traversal(forest, i, SPACING_M * per, SPACING_M)
                 for i in range(TRAVERSALS)]
        views = []
        for k in range(self.count):
            trav = travs[k % TRAVERSALS]
            x, y, yaw = camera_pose(forest, trav, float(k // TRAVERSALS))
            views.append(forest.render(x, y, yaw, cam, trav.appearance))
        return views
