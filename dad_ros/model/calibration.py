"""Calibration frames for post-training quantisation: what the quantiser reads, not who renders.

INT8 needs the activation ranges of frames like the ones the robot will see. The model layer
only defines what a source of such frames provides (`CalibrationSource`); the project's own
source is the simulated forest, `dad_ros.sim.quantise_frames.ForestCalibration` (seeded views
in several lights and seasons, RGB and depth, no dataset to download). A source names its
frames in `meta()`, which goes into the INT8 cache key, so other frames never reuse a graph.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from numpy.typing import NDArray
from torch import Tensor

from dad_ros.model.preprocess import Preprocessor


class CalibrationSource(Protocol):
    """Frames to calibrate on, and what names them (for the cache key)."""

    def meta(self) -> dict[str, int | str]:
        """Everything that fixes the frames (format, count, seed...)."""

    def views(self, size: tuple[int, int]) -> list[tuple[NDArray[np.uint8], NDArray[np.float32]]]:
        """(uint8 RGB [H, W, 3], depth in metres [H, W]) frames of about (H, W) = size."""


def calibration_batches(source: CalibrationSource, pre: Preprocessor, batch: int = 1
                        ) -> list[tuple[Tensor, Tensor]]:
    """Preprocessed (rgb [b, 3, h, w], depth [b, 1, h, w]) batches of the source's frames."""
    views = source.views(pre.image_size)
    out = []
    for i in range(0, len(views), batch):
        chunk = views[i:i + batch]
        rgb, depth = pre.batch([v[0] for v in chunk], [v[1] for v in chunk])
        assert depth is not None  # depths were given
        out.append((rgb, depth))
    return out
