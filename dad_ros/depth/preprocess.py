"""Depth Anything V2's input and output transforms, operation for operation.

The authors' `infer_image` takes a BGR uint8 image (`cv2.imread`), swaps it to RGB, divides by
255 in float64, resizes the *float64* image with OpenCV's INTER_CUBIC (no clipping, no
antialiasing) to the lower-bound size rule below, normalises with ImageNet statistics in
float64 and casts to float32 only at the end. The prediction is brought back to the image
size with a bilinear, align_corners=True `F.interpolate` of the float32 map.

dad_ros takes **RGB** (its convention everywhere) and skips the swap: an RGB array is what
their `cv2.cvtColor(bgr, COLOR_BGR2RGB)` returns, so the network sees the same bytes. Each
step matters at the 1e-5 level: a torch bicubic resize instead of OpenCV's float64 one moves
the input by 5e-5, resizing the uint8 image moves the output by 0.27 (see docs/depth.md).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import Tensor

from dad_ros.data.images import check_rgb
from dad_ros.errors import ModelConfigError
from dad_ros.model.preprocess import IMAGENET_MEAN, IMAGENET_STD

#: The statistics as float64 arrays: the authors normalise in float64.
MEAN = np.array(IMAGENET_MEAN)
STD = np.array(IMAGENET_STD)
PATCH = 14


def _multiple(x: float, min_val: int, multiple: int) -> int:
    """The authors' `constrain_to_multiple_of` with a lower bound (np.round: half to even)."""
    y = int(np.round(x / multiple) * multiple)
    if y < min_val:
        y = int(np.ceil(x / multiple) * multiple)
    return y


def network_size(height: int, width: int, input_size: int,
                 multiple: int = PATCH) -> tuple[int, int]:
    """(height, width) the network runs at for an image, by the authors' `Resize` rule.

    Both sides are scaled by the larger of input_size / height and input_size / width (the
    aspect ratio is kept and the short side reaches at least input_size), then rounded to a
    multiple of 14 with `np.round`, which rounds half to even (a 74 x 101 image at 518 gives
    518 x 700, not 714), and raised to the next multiple when that falls below input_size.

    Raises:
        ModelConfigError: input_size below one patch, or an empty image.

    """
    if input_size < multiple:
        msg = (f'input size {input_size} gives no {multiple}-pixel patch; use a multiple of '
               f'{multiple} such as 518 or 266')
        raise ModelConfigError(msg)
    if height <= 0 or width <= 0:
        msg = f'image of {height}x{width} pixels has nothing to resize'
        raise ModelConfigError(msg)
    scale_h = input_size / height
    scale_w = input_size / width
    if scale_w > scale_h:
        scale_h = scale_w
    else:
        scale_w = scale_h
    return (_multiple(scale_h * height, input_size, multiple),
            _multiple(scale_w * width, input_size, multiple))


def prepare(rgb: NDArray[np.uint8], input_size: int) -> NDArray[np.float32]:
    """The network input for one image, as the authors' `image2tensor` computes it.

    Args:
        rgb: uint8 [H, W, 3] **RGB** (the authors' BGR input after their colour swap).
        input_size: Short-side target (518 by default in their code).

    Returns:
        float32 [3, H', W'] ImageNet-normalised, H' x W' from `network_size`.

    """
    import cv2

    check_rgb(rgb)
    new_h, new_w = network_size(rgb.shape[0], rgb.shape[1], input_size)
    scaled = rgb / 255.0
    # float64 in, float64 out: asarray only gives the result its type (no copy).
    resized = np.asarray(cv2.resize(scaled, (new_w, new_h), interpolation=cv2.INTER_CUBIC),
                         dtype=np.float64)
    normalised = (resized - MEAN) / STD
    return np.ascontiguousarray(np.transpose(normalised, (2, 0, 1))).astype(np.float32)


def to_image_size(depth: Tensor, size: tuple[int, int]) -> Tensor:
    """[B, H', W'] float32 prediction -> [B, *size], bilinear with align_corners=True."""
    return F.interpolate(depth[:, None].float(), size=size, mode='bilinear',
                         align_corners=True)[:, 0]


def as_batch(inputs: list[NDArray[np.float32]]) -> Tensor:
    """Stack prepared inputs of one size into a [B, 3, H', W'] tensor."""
    return torch.from_numpy(np.stack(inputs))
