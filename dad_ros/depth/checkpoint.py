"""Reading Depth Anything V2 weights: the released flat files and metric training checkpoints.

Released files (`depth_anything_v2_vit{s,b,l}.pth`, `depth_anything_v2_metric_{hypersim,
vkitti}_vit{s,b,l}.pth`) are flat state dicts with `pretrained.` (ViT) and `depth_head.` (DPT)
keys. The authors' `metric_depth/train.py` writes `{'model': <DDP state dict, 'module.'
prefixed>, 'optimizer': ..., 'epoch': ..., 'previous_best': ...}`; WildCross's fine-tuned
metric models come that way. Both are read with `torch.load(weights_only=True)`, the
architecture is inferred from the tensor shapes, and keys are checked strictly with the same
listing of missing, unexpected and mis-shaped keys as SALAD's loader.

Relative and metric files hold the same keys and no maximum depth, so `kind` and `max_depth`
come from the caller. A file name that says what the file is (the released names) supplies
defaults and catches contradictions; it never overrides what the caller said.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from dad_ros.depth.config import (
    MAX_DEPTH_HYPERSIM,
    MAX_DEPTH_VKITTI,
    Dav2Config,
    default_layers,
    encoder_name,
)
from dad_ros.depth.model import DepthAnythingV2, check_kind
from dad_ros.errors import CheckpointError, ConfigError, ModelConfigError
from dad_ros.model.checkpoint import (
    PathLike,
    atomic_save,
    check_keys,
    fingerprint,
    infer_vit_config,
    read_file,
    strip_wrappers,
    tensor_dict,
    tensor_shape,
)
from dad_ros.model.config import ModelConfig

BACKBONE = 'pretrained.'
HEAD = 'depth_head.'
#: WildCross's fine-tuned metric models were trained with this range (their training config).
MAX_DEPTH_WILDCROSS = 60.0


@dataclass(frozen=True)
class FileHint:
    """What a checkpoint's name or container says about it (None: it says nothing).

    Attributes:
        kind: 'relative' or 'metric'.
        max_depth: The released metric models' range (Hypersim 20 m, Virtual KITTI 80 m).
        reason: Why, for messages ('the file name says metric_hypersim').

    """

    kind: str | None = None
    max_depth: float | None = None
    reason: str = ''


def file_hint(path: PathLike, training_checkpoint: bool = False) -> FileHint:
    """Kind and maximum depth a file's name (or its training-checkpoint form) implies."""
    name = Path(path).name.lower()
    if 'hypersim' in name:
        return FileHint('metric', MAX_DEPTH_HYPERSIM, 'the file name says hypersim')
    if 'vkitti' in name:
        return FileHint('metric', MAX_DEPTH_VKITTI, 'the file name says vkitti')
    if 'metric' in name:
        return FileHint('metric', None, 'the file name says metric')
    if training_checkpoint:
        return FileHint('metric', None, "it is a metric_depth/train.py checkpoint ({'model': "
                        '...})')
    if re.fullmatch(r'depth_anything_v2_vit[sblg]\.pth', name):
        return FileHint('relative', None, 'the file name is a released relative model')
    return FileHint()


def resolve_kind(path: PathLike, kind: str | None, max_depth: float | None,
                 training_checkpoint: bool = False) -> tuple[str, float | None, str | None]:
    """Settle (kind, max_depth) from the caller and the file hint.

    The caller wins where they said something; the hint fills the gaps. A kind that
    contradicts the hint is an error (the head would be wrong, and nothing in the weights
    would show it); a max_depth that differs from a released model's is used, with a warning.

    Returns:
        (kind, max_depth, warning or None).

    Raises:
        ConfigError: the kind is unknown, contradicts the file, or cannot be known; a metric
            model's max_depth cannot be known; max_depth was given for a relative model.

    """
    hint = file_hint(path, training_checkpoint)
    if kind is None:
        if hint.kind is None:
            msg = (f'cannot tell whether {path} is a relative or a metric model (the files '
                   'hold the same keys); say which kind')
            raise ConfigError(msg)
        kind = hint.kind
    elif hint.kind is not None and kind != hint.kind and kind in ('relative', 'metric'):
        msg = (f'{path} is a {hint.kind} model ({hint.reason}) but kind {kind} was asked for; '
               f'rename the file if it really is a {kind} model')
        raise ConfigError(msg)
    warning = None
    if kind == 'metric':
        if max_depth is None:
            if hint.max_depth is None:
                msg = (f'the maximum depth of metric model {path} is not stored in the file; '
                       f'give it (Hypersim {MAX_DEPTH_HYPERSIM:g} m, Virtual KITTI '
                       f'{MAX_DEPTH_VKITTI:g} m, WildCross fine-tunes {MAX_DEPTH_WILDCROSS:g} m)')
                raise ConfigError(msg)
            max_depth = hint.max_depth
        elif hint.max_depth is not None and not math.isclose(max_depth, hint.max_depth):
            warning = (f'{path}: using max depth {max_depth:g} m as asked, though '
                       f'{hint.reason} (trained for {hint.max_depth:g} m)')
    return kind, check_kind(kind, max_depth), warning


# ------------------------------------------------------------------------ state dicts


def unwrap(obj: object, path: PathLike) -> tuple[dict[str, Tensor], bool]:
    """The flat DAv2 state dict inside a loaded file, and whether it was a training checkpoint.

    Raises:
        CheckpointError: not a dict of tensors, or another model's weights (SALAD,
            Transformers-format DAv2).

    """
    training = isinstance(obj, Mapping) and isinstance(obj.get('model'), Mapping)
    state = strip_wrappers(tensor_dict(obj, path, container='model'))
    if not any(k.startswith(BACKBONE) for k in state):
        first = ', '.join(list(state)[:4])
        if any(k.startswith('backbone.model.') for k in state):
            what = 'SALAD weights, not a Depth Anything V2 model'
        elif any(k.startswith(('backbone.embeddings.', 'neck.')) for k in state):
            what = ('Transformers-format (*-hf) weights; use the original .pth release '
                    '(see models/README.md)')
        else:
            what = f'not Depth Anything V2 weights (first keys: {first})'
        msg = f'{path} holds {what}'
        raise CheckpointError(msg)
    return state, training


def infer_config(state: Mapping[str, Tensor], path: PathLike = '<state dict>') -> Dav2Config:
    """Architecture implied by a DAv2 state dict's shapes.

    The ViT as SALAD's loader reads it (`dad_ros.model.checkpoint.infer_vit_config` under
    `pretrained.`); head widths from `projects.{i}.weight` and `scratch.layer1_rn.weight`, the
    last-conv width from `scratch.output_conv2.0.weight`; the blocks read from the depth
    (`default_layers`).
    """
    fields = infer_vit_config(state, BACKBONE, path)

    def width(key: str) -> int:
        return int(tensor_shape(state, HEAD + key, path)[0])

    oc = (width('projects.0.weight'), width('projects.1.weight'), width('projects.2.weight'),
          width('projects.3.weight'))
    features = width('scratch.layer1_rn.weight')
    try:
        vit = ModelConfig(**fields)
        return Dav2Config(vit=vit, features=features, out_channels=oc,
                          layers=default_layers(vit.depth),
                          head_features_2=width('scratch.output_conv2.0.weight'),
                          encoder=encoder_name(vit, features, oc))
    except ModelConfigError as err:
        msg = f'{path}: inferred architecture is invalid ({err})'
        raise CheckpointError(msg) from None


def weights_fingerprint(model: DepthAnythingV2) -> str:
    """sha256 over the sorted official-layout keys, dtypes, shapes and bytes of the weights."""
    return fingerprint(model.state_dict())


# ----------------------------------------------------------------------------- loading


@dataclass(frozen=True)
class LoadedDav2:
    """A loaded model and what was settled while loading it.

    Attributes:
        model: The network in eval mode.
        training_checkpoint: The file was a `{'model': ...}` training checkpoint.
        warning: A note for the user (a max_depth that differs from the file's), or None.

    """

    model: DepthAnythingV2
    training_checkpoint: bool
    warning: str | None


def load_dav2_file(path: PathLike, kind: str | None = None, max_depth: float | None = None,
                   device: str | torch.device = 'cpu') -> LoadedDav2:
    """Load a Depth Anything V2 file into a matching model (see the module docstring).

    Args:
        path: A released `.pth` file or a metric training checkpoint.
        kind: 'relative' or 'metric'; None takes it from the file name when that is clear.
        max_depth: Metric models: metres (default from the released file names).
        device: Where the model lives.

    Raises:
        CheckpointError: missing, unreadable or foreign file; keys or shapes that do not
            match the inferred architecture (all of them listed).
        ConfigError: kind / max_depth unknown or contradicting the file.

    """
    path = Path(path)
    state, training = unwrap(read_file(path), path)
    kind, max_depth, warning = resolve_kind(path, kind, max_depth, training)
    config = infer_config(state, path)
    with torch.device('meta'):
        model = DepthAnythingV2(config, kind, max_depth)
    check_keys(model.state_dict(), state, path)
    state = {k: v.float() if v.is_floating_point() else v for k, v in state.items()}
    model.load_state_dict(state, strict=True, assign=True)
    return LoadedDav2(model.to(device).eval(), training, warning)


def load_dav2(path: PathLike, kind: str | None = None, max_depth: float | None = None,
              device: str | torch.device = 'cpu') -> DepthAnythingV2:
    """`load_dav2_file(...).model`: the model alone."""
    return load_dav2_file(path, kind, max_depth, device).model


def save_dav2(model: DepthAnythingV2, path: PathLike) -> Path:
    """Write the weights in the released flat layout (loadable by the authors' code)."""
    return atomic_save({k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
                       path)
