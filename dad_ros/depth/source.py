"""Depth Anything V2 as a frame's depth source: for the node, the training cache and evaluation.

`Dav2Depth` is a `dad_ros.frames.cache.DepthSource`: its `key` is the estimator's fingerprint
(weights, kind, range, input size, precision), so a frame cache built from one model's depth is
never handed out for another's, and calling it on a frame computes the depth of the frame's RGB
image (whatever depth the frame carries is ignored).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from dad_ros.depth.settings import DepthRecord, DepthSettings

if TYPE_CHECKING:
    import torch

    from dad_ros.data.frame import Frame
    from dad_ros.depth.estimator import DepthEstimator


class Dav2Depth:
    """Depth of a frame's RGB image from a loaded `DepthEstimator`.

    Args:
        estimator: The network with every setting that changes its output.

    """

    def __init__(self, estimator: DepthEstimator) -> None:
        self.estimator = estimator
        #: Part of every cache key built from this depth.
        self.key = f'dav2:{estimator.fingerprint}'
        #: What a descriptor map records as its depth: `key` without the precision (equal to
        #: it in fp32), so a map serves the node at every precision.
        self.map_key = f'dav2:{estimator.model_fingerprint}'

    def __call__(self, frame: Frame) -> NDArray[np.float32]:
        """Depth [H, W] float32 of the frame's RGB: metres, or relative inverse depth."""
        return self.estimator.infer(frame.rgb)

    def infer(self, rgb: NDArray[np.uint8]) -> NDArray[np.float32]:
        """Depth of one uint8 RGB image (see `DepthEstimator.infer`)."""
        return self.estimator.infer(rgb)

    @property
    def kind(self) -> str:
        """'relative' or 'metric'."""
        return self.estimator.kind

    def record(self, depth_norm: str | None) -> DepthRecord:
        """The record a DAD checkpoint trained (or run) on this depth keeps."""
        return DepthRecord.of_dav2(self.estimator.describe(), depth_norm)


def open_dav2(settings: DepthSettings, device: str | torch.device = 'cpu',
              trained: DepthRecord | None = None) -> Dav2Depth:
    """Load the DAv2 model `settings` name, unset values filled from a DAD record.

    A note from loading (a max depth unlike the released file's) is in
    `result.estimator.warning`.

    Raises:
        CheckpointError: the weights are missing, unreadable or do not fit.
        ConfigError: kind or range cannot be known, or contradict the file.

    """
    from dad_ros.depth.estimator import DepthEstimator

    s = settings.resolved(trained)
    assert s.input_size is not None  # resolved() always fills it
    estimator = DepthEstimator.load(s.checkpoint, s.kind, s.max_depth, s.input_size, device,
                                    s.precision)
    return Dav2Depth(estimator)
