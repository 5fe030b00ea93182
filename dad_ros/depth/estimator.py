"""`DepthEstimator`: RGB images in, Depth Anything V2 depth maps out, as the authors compute them.

One object holds the network and every setting that changes its output (kind, max_depth,
input size, precision), so callers (the CLI today; the node and the training cache later)
cannot mix them up, and `fingerprint` names that combination for cache keys.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from functools import cached_property

import numpy as np
import torch
from numpy.typing import NDArray

from dad_ros.depth.checkpoint import load_dav2_file, weights_fingerprint
from dad_ros.depth.model import DepthAnythingV2
from dad_ros.depth.preprocess import as_batch, network_size, prepare, to_image_size
from dad_ros.model.checkpoint import PathLike
from dad_ros.model.precision import resolve_precision
from dad_ros.util.jsontypes import JsonObject

FINGERPRINT_FORMAT = 'dad_ros.dav2-depth/1'


class DepthEstimator:
    """Depth for uint8 RGB images with a loaded Depth Anything V2 network.

    Args:
        model: The network (its kind and max_depth decide what the output means).
        input_size: Short-side size the image is resized to before the network (518 in the
            authors' code; smaller is faster and coarser).
        device: A torch device or a name for `dad_ros.util.resolve_device`.
        precision: 'fp32', 'bf16', 'fp16' or 'auto', resolved for the device by the
            package-wide `dad_ros.model.precision.resolve_precision` (bf16 and fp16 run
            under autocast; fp16 is refused where the device has no fast fp16).
        source: Where the weights came from, for messages and `describe`.

    """

    def __init__(self, model: DepthAnythingV2, input_size: int = 518,
                 device: str | torch.device = 'cpu', precision: str = 'fp32',
                 source: str = '<in memory>') -> None:
        from dad_ros.util import resolve_device

        self.device = resolve_device(device) if isinstance(device, str) else device
        choice = resolve_precision(precision, self.device)
        #: The resolved name ('fp32', 'bf16' or 'fp16'), never 'auto'.
        self.precision = choice.name
        self._dtype = choice.dtype
        network_size(1, 1, input_size)  # refuses sizes that give no patch
        self.input_size = int(input_size)
        self.source = source
        #: A note for the user from loading (a max_depth unlike the file's), or None.
        self.warning: str | None = None
        self.model = model.to(self.device).eval()

    @classmethod
    def load(cls, checkpoint: PathLike, kind: str | None = None,
             max_depth: float | None = None, input_size: int = 518,
             device: str | torch.device = 'cpu', precision: str = 'fp32') -> DepthEstimator:
        """Build from a weight file (see `dad_ros.depth.checkpoint.load_dav2_file`).

        A note about a max_depth that differs from the file's is in `warning`.
        """
        from dad_ros.util import resolve_device

        target = resolve_device(device) if isinstance(device, str) else device
        resolve_precision(precision, target)
        network_size(1, 1, input_size)
        loaded = load_dav2_file(checkpoint, kind, max_depth)
        estimator = cls(loaded.model, input_size, target, precision, source=str(checkpoint))
        estimator.warning = loaded.warning
        return estimator

    # -------------------------------------------------------------------------- identity

    @property
    def kind(self) -> str:
        """'relative' (affine-invariant inverse depth) or 'metric' (metres)."""
        return self.model.kind

    @property
    def max_depth(self) -> float | None:
        """Top of a metric model's output range in metres (None for relative)."""
        return self.model.max_depth

    @cached_property
    def weights_fingerprint(self) -> str:
        """sha256 of the network's weights (keys, dtypes, shapes, bytes)."""
        return weights_fingerprint(self.model)

    @property
    def fingerprint(self) -> str:
        """sha256 naming everything that decides the output: weights, kind, range, size.

        The precision is part of it too when it is not fp32: bf16 (or fp16) depth differs
        from fp32 depth by about 2e-2, so a cache must not hand one out for the other.
        """
        return self._fingerprint(with_precision=self.precision != 'fp32')

    @property
    def model_fingerprint(self) -> str:
        """sha256 of weights, kind, range and input size, whatever the precision.

        Equal to `fingerprint` in fp32. What a descriptor map names as its depth: like the
        encoder's precision, DAv2's moves the depth (about 2e-2 relative) far less than another
        model or input size would, so a map built on fp32 depth stays usable with bf16 depth.
        """
        return self._fingerprint(with_precision=False)

    def _fingerprint(self, with_precision: bool) -> str:
        record = {'format': FINGERPRINT_FORMAT, 'weights': self.weights_fingerprint,
                  'kind': self.kind, 'max_depth': self.max_depth,
                  'input_size': self.input_size}
        if with_precision:
            record['precision'] = self.precision
        return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()

    def describe(self) -> JsonObject:
        """JSON-clean record of the settings (for sidecar files and checkpoint records)."""
        return {'model': 'depth_anything_v2', 'encoder': self.model.config.encoder,
                'kind': self.kind, 'max_depth': self.max_depth, 'input_size': self.input_size,
                'precision': self.precision, 'checkpoint': self.source,
                'weights_fingerprint': self.weights_fingerprint,
                'fingerprint': self.fingerprint}

    # ------------------------------------------------------------------------- inference

    def network_size(self, height: int, width: int) -> tuple[int, int]:
        """The (height, width) an image of this size is resized to."""
        return network_size(height, width, self.input_size)

    def prepare(self, rgb: NDArray[np.uint8]) -> NDArray[np.float32]:
        """Network input for one uint8 RGB image: float32 [3, H', W'], normalised."""
        return prepare(rgb, self.input_size)

    def _autocast(self) -> contextlib.AbstractContextManager[object]:
        if self._dtype != torch.float32:
            return torch.autocast(self.device.type, dtype=self._dtype)
        return contextlib.nullcontext()

    def _run(self, inputs: list[NDArray[np.float32]], size: tuple[int, int]
             ) -> NDArray[np.float32]:
        with torch.inference_mode(), self._autocast():
            pred = self.model(as_batch(inputs).to(self.device))
        with torch.inference_mode():
            out = to_image_size(pred.float(), size)
        return out.cpu().numpy().astype(np.float32, copy=False)

    def infer(self, rgb: NDArray[np.uint8]) -> NDArray[np.float32]:
        """Depth of one uint8 [H, W, 3] RGB image: float32 [H, W].

        Relative models give affine-invariant inverse depth (>= 0, larger is nearer);
        metric models give metres in (0, max_depth). One image per forward pass, as the
        authors' ``infer_image`` runs: batched convolutions differ in the last bits.
        """
        inputs = [self.prepare(rgb)]  # checks the image first
        return self._run(inputs, (rgb.shape[0], rgb.shape[1]))[0]
