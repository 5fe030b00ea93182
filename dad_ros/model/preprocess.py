"""Image and depth preprocessing shared by every caller (node, training, embed, eval).

Two RGB modes reproduce the two published evaluation transforms:

* 'pil' (SALAD's eval.py): Pillow bilinear resize of the uint8 image (aspect ratio not kept;
  Pillow's filter widens when shrinking and rounds to uint8), then ToTensor and ImageNet
  normalisation. Pillow itself is used: OpenCV's and torch's resizes give other pixels.
* 'tensor' (WildCross): uint8 -> float [0, 1], ImageNet normalisation, then a bilinear
  antialiased `F.interpolate` (align_corners False) of the float tensor.

Depth (metres; NaN, inf and <= 0 invalid) is resized to the same grid with a validity-aware
bilinear-antialiased average (invalid pixels do not bleed into valid ones; an output pixel is
valid when at least half of its filter weight fell on valid input), then 'metric': clipped to
max_depth and divided by it, 'inverted': 1 - that (near structure large, the far range and
invalid pixels near 0, so the closest trunks no longer look like missing depth), or 'relative':
min-max scaled over the image's valid pixels (for relative depth from monocular networks).
Invalid pixels become 0.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import SupportsFloat, SupportsIndex, TypeAlias, TypedDict

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from PIL import Image
from torch import Tensor

from dad_ros import defaults
from dad_ros.data.images import check_rgb
from dad_ros.defaults import DEPTH_NORMS, RESIZE_MODES
from dad_ros.errors import CheckpointError, ConfigError, ImageFormatError, ModelConfigError
from dad_ros.util.jsontypes import JsonObject

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
#: RGB and depth may differ in resolution but must show the same field of view.
ASPECT_TOLERANCE = 0.02
#: Fraction of valid filter weight an output depth pixel needs to count as valid.
VALID_FRACTION = 0.5



#: Depth as callers hold it: metres (or relative inverse depth), float32 or float64.
DepthArray: TypeAlias = NDArray[np.float32] | NDArray[np.float64]


class _Settings(TypedDict, total=False):
    """Some of `Preprocessor`'s settings, typed for its constructor."""

    image_size: int | Sequence[int]
    resize: str
    max_depth: float
    depth_norm: str


def _settings(values: Mapping[str, object]) -> _Settings:
    """`values` (CONFIG_KEYS only) as constructor arguments; a wrong kind is refused by name.

    Only the kind is checked here: the ranges and choices are the constructor's to refuse.
    """
    out: _Settings = {}
    for key, value in values.items():
        if key == 'image_size':
            if isinstance(value, np.integer):
                value = int(value)
            if not isinstance(value, int | Sequence):
                msg = f'image_size must be one size or (height, width), got {value!r}'
                raise ModelConfigError(msg)
            out['image_size'] = value
        elif key == 'max_depth':
            if not isinstance(value, str | SupportsFloat | SupportsIndex):
                msg = f'max_depth must be a positive number of metres, got {value!r}'
                raise ConfigError(msg)
            out['max_depth'] = float(value)
        elif key in ('resize', 'depth_norm'):
            if not isinstance(value, str):
                choices = RESIZE_MODES if key == 'resize' else DEPTH_NORMS
                msg = f'{key} must be one of {choices}, got {value!r}'
                raise ConfigError(msg)
            out['resize' if key == 'resize' else 'depth_norm'] = value
    return out


def _size_pair(image_size: int | Sequence[int]) -> tuple[int, int]:
    if isinstance(image_size, int | np.integer):
        return int(image_size), int(image_size)
    values = [int(v) for v in image_size]
    if len(values) == 1:
        return values[0], values[0]
    if len(values) != 2:
        msg = f'image_size must be one size or (height, width), got {list(image_size)}'
        raise ModelConfigError(msg)
    return values[0], values[1]


class Preprocessor:
    """Turns uint8 RGB and metric depth arrays into model inputs.

    The defaults (`dad_ros.defaults`) are how an official SALAD checkpoint is evaluated; which
    preprocessing a given checkpoint runs with is `resolve_preprocessing`'s decision.

    Args:
        image_size: Output (height, width) or one side for a square; multiples of the patch.
        resize: 'pil' or 'tensor' (see the module docstring).
        max_depth: Range in metres that depth is clipped to and divided by ('metric').
        depth_norm: 'metric', 'inverted' or 'relative'.
        patch_size: ViT patch size the output sizes must be multiples of.
        num_clusters: If given, the patch grid must have more patches than this (SALAD).

    """

    CONFIG_KEYS = ('image_size', 'resize', 'max_depth', 'depth_norm')

    def __init__(self, image_size: int | Sequence[int] = defaults.IMAGE_SIZE,
                 resize: str = defaults.BASE_RESIZE, max_depth: float = defaults.MAX_DEPTH_M,
                 depth_norm: str = defaults.DEPTH_NORM, patch_size: int = 14,
                 num_clusters: int | None = None) -> None:
        self.image_size = _size_pair(image_size)
        self.resize = resize
        self.max_depth = float(max_depth)
        self.depth_norm = depth_norm
        self.patch_size = patch_size
        if resize not in RESIZE_MODES:
            msg = f'resize must be one of {RESIZE_MODES}, got {resize!r}'
            raise ConfigError(msg)
        if depth_norm not in DEPTH_NORMS:
            msg = f'depth_norm must be one of {DEPTH_NORMS}, got {depth_norm!r}'
            raise ConfigError(msg)
        if not np.isfinite(self.max_depth) or self.max_depth <= 0:
            msg = f'max_depth must be a positive number of metres, got {max_depth}'
            raise ConfigError(msg)
        h, w = self.image_size
        if h <= 0 or w <= 0 or h % patch_size or w % patch_size:
            msg = (f'image size {h}x{w} must be positive multiples of the patch size '
                   f'{patch_size} (e.g. 322)')
            raise ModelConfigError(msg)
        if num_clusters is not None:
            self.check_clusters(num_clusters)
        self._mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32)[:, None, None]
        self._std = torch.tensor(IMAGENET_STD, dtype=torch.float32)[:, None, None]

    def __repr__(self) -> str:
        return (f'Preprocessor(image_size={self.image_size}, resize={self.resize!r}, '
                f'max_depth={self.max_depth}, depth_norm={self.depth_norm!r})')

    @property
    def grid(self) -> tuple[int, int]:
        """Patch grid (rows, columns) of the output size."""
        return self.image_size[0] // self.patch_size, self.image_size[1] // self.patch_size

    def check_clusters(self, num_clusters: int) -> None:
        """Refuse sizes whose patch count does not exceed SALAD's cluster count."""
        n = self.grid[0] * self.grid[1]
        if n <= num_clusters:
            h, w = self.image_size
            msg = (f'image size {h}x{w} gives {n} patches, but SALAD needs more than '
                   f'{num_clusters} (its cluster count); use a larger size')
            raise ModelConfigError(msg)

    # ------------------------------------------------------------------ config round trip

    def to_config(self) -> JsonObject:
        """Return the settings a checkpoint or map records so consumers preprocess alike."""
        return {'image_size': list(self.image_size), 'resize': self.resize,
                'max_depth': self.max_depth, 'depth_norm': self.depth_norm}

    @classmethod
    def from_config(cls, config: Mapping[str, object], **overrides: object) -> Preprocessor:
        """Inverse of `to_config`; missing keys take the defaults, unknown keys are refused."""
        unknown = sorted(set(config) - set(cls.CONFIG_KEYS))
        if unknown:
            msg = f'unknown preprocessing keys: {", ".join(unknown)}'
            raise ConfigError(msg)
        merged = {**config, **{k: v for k, v in overrides.items() if v is not None}}
        return cls(**_settings(merged))

    # ------------------------------------------------------------------------------ RGB

    def rgb(self, image: NDArray[np.uint8]) -> Tensor:
        """Preprocess one image.

        Args:
            image: uint8 [H, W, 3] RGB.

        Returns:
            float32 [3, h, w], ImageNet-normalised, at image_size.

        """
        check_rgb(image)
        h, w = self.image_size
        if self.resize == 'pil':
            if image.shape[:2] != (h, w):
                pil = Image.fromarray(np.ascontiguousarray(image))
                image = np.asarray(pil.resize((w, h), Image.Resampling.BILINEAR))
            x = torch.from_numpy(np.array(image, copy=True)).permute(2, 0, 1)
            return x.float().div(255).sub(self._mean).div(self._std)
        x = torch.from_numpy(np.array(image, copy=True)).permute(2, 0, 1)
        x = x.float().div(255).sub(self._mean).div(self._std)
        if x.shape[-2:] != (h, w):
            x = F.interpolate(x[None], size=(h, w), mode='bilinear', align_corners=False,
                              antialias=True)[0]
        return x.contiguous()

    # ---------------------------------------------------------------------------- depth

    def depth(self, depth: DepthArray) -> Tensor:
        """Preprocess one depth map.

        Args:
            depth: float [H, W] (or [H, W, 1]) metres; NaN, inf and <= 0 mean no return.

        Returns:
            float32 [1, h, w] in [0, 1], 0 where invalid.

        """
        if not isinstance(depth, np.ndarray) or depth.dtype.kind not in 'fiu':
            got = getattr(depth, 'dtype', type(depth).__name__)
            msg = f'depth must be a numeric numpy array in metres, got {got}'
            raise ImageFormatError(msg)
        if depth.ndim == 3 and depth.shape[2] == 1:
            depth = depth[..., 0]
        if depth.ndim != 2 or 0 in depth.shape:
            msg = f'depth must have shape [H, W], got {list(depth.shape)}'
            raise ImageFormatError(msg)
        d = torch.from_numpy(np.array(depth, dtype=np.float32, copy=True))
        valid = torch.isfinite(d) & (d > 0)
        d = torch.where(valid, d, torch.zeros(()))
        h, w = self.image_size
        if d.shape != (h, w):
            stack = torch.stack([d, valid.float()])[None]
            num, den = F.interpolate(stack, size=(h, w), mode='bilinear', align_corners=False,
                                     antialias=True)[0]
            valid = den >= VALID_FRACTION
            d = torch.where(valid, num / den.clamp_min(1e-6), torch.zeros(()))
        if self.depth_norm == 'metric':
            d = d.clamp(max=self.max_depth) / self.max_depth
        elif self.depth_norm == 'inverted':
            d = 1.0 - d.clamp(max=self.max_depth) / self.max_depth
        elif valid.any():
            lo, hi = d[valid].min(), d[valid].max()
            d = (d - lo) / (hi - lo) if hi > lo else torch.ones_like(d)
        return torch.where(valid, d, torch.zeros(()))[None].contiguous()

    # ---------------------------------------------------------------------------- batch

    def batch(self, rgbs: Sequence[NDArray[np.uint8]], depths: Sequence[DepthArray] | None = None
              ) -> tuple[Tensor, Tensor | None]:
        """Preprocess a list of frames.

        Args:
            rgbs: uint8 [H, W, 3] images.
            depths: Optional depth maps, one per image, same field of view (aspect ratio).

        Returns:
            (rgb [B, 3, h, w], depth [B, 1, h, w] or None).

        """
        if len(rgbs) == 0:
            msg = 'cannot preprocess an empty batch'
            raise ImageFormatError(msg)
        rgb = torch.stack([self.rgb(image) for image in rgbs])
        if depths is None:
            return rgb, None
        if len(depths) != len(rgbs):
            msg = f'got {len(depths)} depth maps for {len(rgbs)} images'
            raise ImageFormatError(msg)
        out = []
        for i, (image, depth) in enumerate(zip(rgbs, depths, strict=True)):
            out.append(self.depth(depth))
            check_pair(image, depth, i)
        return rgb, torch.stack(out)


def check_pair(rgb: NDArray[np.uint8], depth: DepthArray, index: int = 0) -> None:
    """Refuse an RGB-D pair whose aspect ratios differ (they would not cover the same grid)."""
    hr, wr = rgb.shape[:2]
    hd, wd = depth.shape[:2]
    if hd == 0 or wd == 0 or abs((hr / wr) / (hd / wd) - 1) > ASPECT_TOLERANCE:
        msg = (f'frame {index}: RGB is {hr}x{wr} but depth is {hd}x{wd}; they must have '
               'the same aspect ratio')
        raise ImageFormatError(msg)


def resolve_preprocessing(recorded: Mapping[str, object] | None = None, *,
                          overrides: Mapping[str, object] | None = None,
                          fallback: Mapping[str, object] | None = None, patch_size: int = 14,
                          num_clusters: int | None = None) -> Preprocessor:
    """Decide which preprocessing a model runs with; the one rule node, embed, eval and train use.

    Each of the four settings (`Preprocessor.CONFIG_KEYS`: image_size, resize, max_depth,
    depth_norm) comes from the first source that gives it (None counts as not given):

    1. `overrides`: what the user asked for explicitly (`dad_ros embed --resize`, the image size
       and resize mode of `dad_ros eval`, the training options);
    2. the `preprocess` section `recorded` in a DAD / RGB-finetune checkpoint's config (the
       preprocessing the weights were trained with; a base checkpoint records none);
    3. `fallback`: the caller's settings for models that record nothing (the node's
       `image_size` and `max_depth_m`);
    4. the `Preprocessor` defaults: SALAD's evaluation (322 px, Pillow resize, 60 m, metric).

    Args:
        recorded: A checkpoint config (the dict `load_dad` returns), or None for a base model.
        overrides: Explicit settings, by `CONFIG_KEYS` name.
        fallback: Settings for what the checkpoint does not record.
        patch_size: The model's ViT patch size (output sizes must be multiples of it).
        num_clusters: The model's SALAD cluster count (the patch grid must exceed it).

    Raises:
        CheckpointError: `recorded` has a malformed preprocess section.
        ConfigError: an unknown key or an invalid value.
        ModelConfigError: a size that does not fit the model.

    """
    section = {} if recorded is None else recorded.get('preprocess', {})
    if not isinstance(section, Mapping):
        msg = 'checkpoint config has a malformed preprocess section'
        raise CheckpointError(msg)
    merged: dict[str, object] = {}
    sources: tuple[Mapping[str, object], ...] = (fallback or {}, section, overrides or {})
    for source in sources:
        unknown = sorted(set(source) - set(Preprocessor.CONFIG_KEYS))
        if unknown:
            msg = f'unknown preprocessing keys: {", ".join(unknown)}'
            raise ConfigError(msg)
        merged.update({k: v for k, v in source.items() if v is not None})
    return Preprocessor(**_settings(merged), patch_size=patch_size, num_clusters=num_clusters)
