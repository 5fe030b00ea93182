"""Reading and writing weights: official SALAD / DINOv2 files, DAD and RGB-finetune results.

Every file is read with `torch.load(weights_only=True)`. The architecture is inferred from
tensor shapes, so every released SALAD variant (8448-d, 2048+64, 512+32, any DINOv2 size)
loads into a matching model; then keys are checked strictly and any missing, unexpected or
mis-shaped key is reported by name.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, TypedDict

import torch
from torch import Tensor

from dad_ros.errors import CheckpointError, ModelConfigError
from dad_ros.model.config import ModelConfig
from dad_ros.model.dad import DadModel, assemble, make_depth_embed
from dad_ros.util import atomic_path
from dad_ros.util.jsontypes import JsonDict, JsonObject

if TYPE_CHECKING:
    from dad_ros.model.preprocess import Preprocessor

BACKBONE = 'backbone.model.'
AGGREGATOR = 'aggregator.'
DAD_FORMAT = 'dad_ros.dad/1'
RGBFT_FORMAT = 'dad_ros.rgbft/1'
#: Key prefixes DDP and torch.compile add to every weight name.
WRAPPER_PREFIXES = ('module.', '_orig_mod.')
_MAX_LISTED = 12
PathLike = str | os.PathLike[str]


class VitFields(TypedDict):
    """The ViT fields of a `ModelConfig` that a backbone's tensor shapes decide."""

    embed_dim: int
    depth: int
    mlp_hidden: int
    ffn: str
    patch_size: int
    img_size: int


class _HeadFields(TypedDict, total=False):
    """SALAD's widths, inferred when the file has an aggregator."""

    num_clusters: int
    cluster_dim: int
    token_dim: int
    hidden: int


# ----------------------------------------------------------------------------- helpers


def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f'{type(err).__name__}: {text[0]}' if text else type(err).__name__


def _listing(names: list[str]) -> str:
    shown = ', '.join(names[:_MAX_LISTED])
    more = len(names) - _MAX_LISTED
    return shown + (f' ... and {more} more' if more > 0 else '')


def read_file(path: PathLike, device: str | torch.device = 'cpu') -> object:
    """torch.load with weights_only=True; any failure becomes a one-line CheckpointError.

    The result is `object`: what a file holds is only known once the caller has checked it.
    """
    path = Path(path)
    if not path.is_file():
        msg = f'checkpoint {path} does not exist or is not a file'
        raise CheckpointError(msg)
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except Exception as err:  # noqa: BLE001 - torch raises many types for a bad file
        msg = f'{path} is not a readable PyTorch checkpoint ({_first_line(err)})'
        raise CheckpointError(msg) from None


def atomic_save(obj: object, path: PathLike) -> Path:
    """torch.save into a temporary sibling, then rename: a reader never sees half a file."""
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            torch.save(obj, tmp)
    except OSError as err:
        msg = f'cannot write {path}: {_first_line(err)}'
        raise CheckpointError(msg) from None
    return path


def base_state_dict(model: DadModel) -> OrderedDict[str, Tensor]:
    """Return the base weights under the official flat SALAD key names."""
    out: OrderedDict[str, Tensor] = OrderedDict()
    for key, value in model.backbone.state_dict().items():
        out[BACKBONE + key] = value
    for key, value in model.aggregator.state_dict().items():
        out[AGGREGATOR + key] = value
    return out


def fingerprint(weights: DadModel | Mapping[str, Tensor]) -> str:
    """sha256 hex over sorted (key, dtype, shape, bytes) of the base weights.

    Stable across processes and save/load round trips; a model is hashed through its
    official-layout base state dict (depth embedding and alpha are not part of it).
    """
    state = base_state_dict(weights) if isinstance(weights, DadModel) else weights
    digest = hashlib.sha256()
    for key in sorted(state):
        tensor = state[key].detach().cpu().contiguous()
        digest.update(f'{key}|{tensor.dtype}|{tuple(tensor.shape)}|'.encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


# ------------------------------------------------------------------ state-dict shapes


def tensor_dict(obj: object, path: PathLike, container: str = 'state_dict') -> dict[str, Tensor]:
    """The state dict in a loaded file: `obj[container]` when that is a mapping, else `obj`.

    Lightning checkpoints keep weights under 'state_dict', the DAv2 authors' training script
    under 'model'. Every entry must be a tensor under a string key.

    Raises:
        CheckpointError: no (or an empty) mapping, or entries that are not tensors (named).

    """
    if isinstance(obj, Mapping) and isinstance(obj.get(container), Mapping):
        obj = obj[container]
    if not isinstance(obj, Mapping) or not obj:
        msg = f'{path} holds no state dict (got {type(obj).__name__})'
        raise CheckpointError(msg)
    bad = [str(k) for k, v in obj.items() if not isinstance(k, str) or not torch.is_tensor(v)]
    if bad:
        msg = f'{path} is not a state dict of tensors (non-tensor entries: {_listing(bad)})'
        raise CheckpointError(msg)
    return dict(obj)


def strip_wrappers(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Keys without the prefixes DDP ('module.') and torch.compile ('_orig_mod.') add."""
    out: dict[str, Tensor] = {}
    for key, value in state.items():
        changed = True
        while changed:
            changed = False
            for prefix in WRAPPER_PREFIXES:
                if key.startswith(prefix):
                    key, changed = key[len(prefix):], True
        out[key] = value
    return out


def canonical_keys(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Strip DDP/compile wrappers and a common prefix above `backbone.model.`; map `pos_emb`.

    Keys that do not carry the found prefix are kept as they are (and later reported as
    unexpected), so nothing is dropped silently.
    """
    out = strip_wrappers(state)
    anchors = [k for k in out if re.search(r'backbone\.model\.pos_emb(ed)?$', k)]
    if anchors:
        top = anchors[0][: anchors[0].index(BACKBONE)]
        if top:
            out = {k[len(top):] if k.startswith(top) else k: v for k, v in out.items()}
    for alias in (BACKBONE + 'pos_emb', 'pos_emb'):
        if alias in out and alias + 'ed' not in out:
            out[alias + 'ed'] = out.pop(alias)
    return out


def tensor_shape(state: Mapping[str, Tensor], key: str, path: PathLike) -> torch.Size:
    """The shape of `state[key]`, or a CheckpointError saying the key is needed."""
    if key not in state:
        msg = f'{path} lacks {key}, needed to infer the architecture'
        raise CheckpointError(msg)
    return state[key].shape


def infer_vit_config(state: Mapping[str, Tensor], prefix: str,
                     path: PathLike = '<state dict>') -> VitFields:
    """The ViT fields of a ModelConfig implied by DINOv2 weights under `prefix`.

    Width and patch size from `patch_embed.proj.weight`, the position grid from `pos_embed`
    ([1, 1 + grid^2, D]), depth from the block indices, FFN kind from `mlp.w12` (SwiGLU) vs
    `mlp.fc1`; heads follow from the width (DINOv2's 64-wide heads). SALAD's and Depth Anything
    V2's loaders both read their backbone through here.

    Raises:
        CheckpointError: a needed key is missing or its shape is not a ViT's.

    """
    pw = tensor_shape(state, prefix + 'patch_embed.proj.weight', path)
    pe = tensor_shape(state, prefix + 'pos_embed', path)
    grid = math.isqrt(pe[1] - 1) if len(pe) == 3 and pe[1] > 1 else 0
    if grid < 1 or grid * grid != pe[1] - 1:
        msg = f'{path}: pos_embed {list(pe)} does not hold a square patch grid'
        raise CheckpointError(msg)
    if len(pw) != 4:
        msg = f'{path}: patch_embed.proj.weight {list(pw)} is not a convolution kernel'
        raise CheckpointError(msg)
    pattern = re.compile(re.escape(prefix) + r'blocks\.(\d+)\.')
    blocks = {int(m.group(1)) for k in state if (m := pattern.match(k))}
    if not blocks:
        msg = f'{path} has no {prefix}blocks.* keys'
        raise CheckpointError(msg)
    swiglu = prefix + 'blocks.0.mlp.w12.weight' in state
    if swiglu:
        hidden = tensor_shape(state, prefix + 'blocks.0.mlp.w3.weight', path)[1]
    else:
        hidden = tensor_shape(state, prefix + 'blocks.0.mlp.fc1.weight', path)[0]
    return {'embed_dim': int(pw[0]), 'depth': max(blocks) + 1, 'mlp_hidden': int(hidden),
            'ffn': 'swiglu' if swiglu else 'mlp', 'patch_size': int(pw[-1]),
            'img_size': grid * int(pw[-1])}


def infer_config(state: Mapping[str, Tensor], path: PathLike = '<state dict>',
                 with_aggregator: bool = True) -> ModelConfig:
    """Architecture implied by an official-layout state dict's tensor shapes.

    The ViT as `infer_vit_config` reads it under `backbone.model.`; SALAD's m, l, g and hidden
    width from `score.3`, `cluster_features.3` and `token_features.{0,2}`.
    """
    vit = infer_vit_config(state, BACKBONE, path)
    head: _HeadFields = {}
    if with_aggregator:
        def width(key: str) -> int:
            return int(tensor_shape(state, AGGREGATOR + key, path)[0])

        head = {'num_clusters': width('score.3.weight'),
                'cluster_dim': width('cluster_features.3.weight'),
                'token_dim': width('token_features.2.weight'),
                'hidden': width('token_features.0.weight')}
    try:
        return ModelConfig(**vit, **head)
    except ModelConfigError as err:
        msg = f'{path}: inferred architecture is invalid ({err})'
        raise CheckpointError(msg) from None


def check_keys(expected: Mapping[str, Tensor], given: Mapping[str, Tensor],
               path: PathLike) -> None:
    """Strict comparison of names and shapes; one CheckpointError listing every problem."""
    missing = [k for k in expected if k not in given]
    unexpected = [k for k in given if k not in expected]
    shaped = [f'{k} (file {list(given[k].shape)}, model {list(expected[k].shape)})'
              for k in expected if k in given and given[k].shape != expected[k].shape]
    problems = []
    if missing:
        problems.append(f'missing keys: {_listing(missing)}')
    if unexpected:
        problems.append(f'unexpected keys: {_listing(unexpected)}')
    if shaped:
        problems.append(f'mis-shaped keys: {_listing(shaped)}')
    if problems:
        msg = f'{path} does not match the model: ' + '; '.join(problems)
        raise CheckpointError(msg)


def load_base_weights(model: DadModel, state: Mapping[str, Tensor], path: PathLike) -> None:
    """Copy official-layout weights into model (strict), converting to the model's dtype."""
    check_keys(base_state_dict(model), state, path)
    target = model.alpha.dtype
    back = {k[len(BACKBONE):]: v.to(target) for k, v in state.items() if k.startswith(BACKBONE)}
    agg = {k[len(AGGREGATOR):]: v.to(target) for k, v in state.items()
           if k.startswith(AGGREGATOR)}
    model.backbone.load_state_dict(back, strict=True)
    model.aggregator.load_state_dict(agg, strict=True)


# -------------------------------------------------------------------------- SALAD I/O


def load_salad(path: PathLike, device: str | torch.device = 'cpu', *,
               aggregator: str = 'require', depth_init: str = 'rgb_sum',
               dropout: float = 0.3, seed: int = 0) -> DadModel:
    """Load an official SALAD checkpoint (or a plain DINOv2 one) into a matching DadModel.

    Accepts the flat `dino_salad.ckpt` layout (`backbone.model.*` + `aggregator.*`), a
    Lightning `{'state_dict': ...}` wrapper, DDP/compile prefixes and WildCross's `pos_emb`
    alias. A plain DINOv2 hub file (`dinov2_vitb14_pretrain.pth`, no prefix) has no SALAD
    head: it is refused unless `aggregator='random'`, which adds a seeded random 64x128+256
    head (useful only as a starting point for training).

    Args:
        path: The weight file.
        device: Where the model lives.
        aggregator: 'require' or 'random' (see above).
        depth_init: F_d initialisation (see `make_depth_embed`).
        dropout: SALAD dropout for training (not stored in checkpoints).
        seed: Seed for the parts the file does not hold (F_d if random, a random head).

    Returns:
        The model in eval mode, `base_fingerprint` set.

    """
    path = Path(path)
    state = canonical_keys(tensor_dict(read_file(path), path))
    if not any(k.startswith(BACKBONE) for k in state):
        if 'pos_embed' in state and 'patch_embed.proj.weight' in state:
            if aggregator != 'random':
                msg = (f'{path} is a plain DINOv2 backbone without SALAD aggregator weights; '
                       "load it with aggregator='random' to train a new head")
                raise CheckpointError(msg)
            state = {BACKBONE + k: v for k, v in state.items()}
        else:
            first = ', '.join(list(state)[:4])
            msg = f'{path} holds neither SALAD nor DINOv2 weights (first keys: {first})'
            raise CheckpointError(msg)
        head = False
    else:
        head = True
    config = infer_config(state, path, with_aggregator=head)
    if dropout != config.dropout:
        config = dataclasses.replace(config, dropout=dropout)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        with torch.device('cpu'):
            model = assemble(config, 'zero')
    if not head:
        state = {**state, **{AGGREGATOR + k: v for k, v in model.aggregator.state_dict().items()}}
    load_base_weights(model, state, path)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model.depth_embed = make_depth_embed(model.backbone.patch_embed.proj, depth_init)
    model.base_fingerprint = fingerprint(model)
    return model.to(device).eval()


def save_salad(model: DadModel, path: PathLike) -> Path:
    """Write the base weights in the official flat layout (loadable by the authors' code)."""
    state = OrderedDict((k, v.detach().cpu().clone()) for k, v in base_state_dict(model).items())
    return atomic_save(state, path)


# ---------------------------------------------------------------- DAD / RGB-finetune I/O


def _plain(config: Mapping[str, object]) -> JsonDict:
    """Copy config as JSON-clean data that weights_only loading accepts (paths -> str)."""
    return json.loads(json.dumps(dict(config), default=str))


def with_preprocess(config: Mapping[str, object]) -> JsonObject:
    """Config copy that is sure to carry a 'preprocess' section.

    Taken from config['preprocess'], else from top-level image_size / resize / max_depth /
    depth_norm keys, else the defaults; validated through Preprocessor.
    """
    from dad_ros.model.preprocess import Preprocessor

    out: JsonObject = dict(_plain(config))
    recorded = out.get('preprocess')
    section = (recorded if isinstance(recorded, Mapping)
               else {k: out[k] for k in Preprocessor.CONFIG_KEYS if k in out})
    out['preprocess'] = Preprocessor.from_config(section).to_config()
    return out


def preprocessor_from_config(config: Mapping[str, object]) -> Preprocessor:
    """Return the Preprocessor a DAD/RGB-finetune checkpoint was trained with.

    Kept for callers of the public name; the rule itself is `resolve_preprocessing`.
    """
    from dad_ros.model.preprocess import resolve_preprocessing

    return resolve_preprocessing(config)


def _payload(path: PathLike, fmt: str, part: str) -> dict[str, object]:
    path = Path(path)
    obj = read_file(path)
    if not isinstance(obj, Mapping) or obj.get('format') != fmt:
        got = obj.get('format') if isinstance(obj, Mapping) else type(obj).__name__
        msg = f'{path} is not a {fmt} checkpoint (format {got!r})'
        raise CheckpointError(msg)
    needed = [part, 'config', 'base_fingerprint']
    absent = [k for k in needed if k not in obj]
    if absent:
        msg = f'{path} lacks {", ".join(absent)}'
        raise CheckpointError(msg)
    return dict(obj)


def _config_of(obj: Mapping[str, object], path: PathLike) -> JsonDict:
    """The training config a checkpoint recorded (JSON-clean data, see `_plain`)."""
    config = obj['config']
    if not isinstance(config, Mapping):
        msg = f'{path} has a malformed config entry (got {type(config).__name__})'
        raise CheckpointError(msg)
    return dict(config)


def _check_base(model: DadModel, obj: Mapping[str, object], path: PathLike,
                allow_base_mismatch: bool) -> None:
    mine = model.base_fingerprint or fingerprint(model)
    theirs = obj['base_fingerprint']
    if theirs != mine and not allow_base_mismatch:
        msg = (f'{path} was trained on base weights {str(theirs)[:16]}... but the loaded model '
               f'is {mine[:16]}...; load the matching SALAD checkpoint or allow the mismatch '
               'explicitly')
        raise CheckpointError(msg)


def save_dad(model: DadModel, path: PathLike, config: Mapping[str, object]) -> Path:
    """Write F_d, alpha, the training config (with preprocessing) and the base fingerprint."""
    payload = {
        'format': DAD_FORMAT,
        'depth_embed': {k: v.detach().cpu().clone() for k, v in
                        model.depth_embed.state_dict().items()},
        'alpha': model.alpha.detach().cpu().clone(),
        'config': {**with_preprocess(config), 'architecture': model.config.to_dict()},
        'base_fingerprint': model.base_fingerprint or fingerprint(model),
    }
    return atomic_save(payload, path)


def load_dad(model: DadModel, path: PathLike, allow_base_mismatch: bool = False
             ) -> JsonDict:
    """Put a DAD checkpoint's F_d and alpha into model; returns its config.

    Raises:
        CheckpointError: not a DAD file, shapes differ, or it was trained on other base
            weights (both fingerprints named) and `allow_base_mismatch` is False.

    """
    obj = _payload(path, DAD_FORMAT, 'depth_embed')
    _check_base(model, obj, path, allow_base_mismatch)
    state, alpha = obj['depth_embed'], obj.get('alpha')
    if not isinstance(state, Mapping) or not torch.is_tensor(alpha) or alpha.numel() != 1:
        msg = f'{path} has a malformed depth_embed or alpha entry'
        raise CheckpointError(msg)
    check_keys(model.depth_embed.state_dict(), state, path)
    dtype = model.alpha.dtype
    model.depth_embed.load_state_dict({k: v.to(dtype) for k, v in state.items()})
    with torch.no_grad():
        model.alpha.copy_(alpha.reshape(()).to(dtype))
    return _config_of(obj, path)


def save_rgb_finetune(model: DadModel, path: PathLike, config: Mapping[str, object]) -> Path:
    """Write only the fine-tuned RGB patch embedding (plus config and base fingerprint)."""
    payload = {
        'format': RGBFT_FORMAT,
        'patch_embed': {k: v.detach().cpu().clone() for k, v in
                        model.backbone.patch_embed.state_dict().items()},
        'config': {**with_preprocess(config), 'architecture': model.config.to_dict()},
        'base_fingerprint': model.base_fingerprint or fingerprint(model),
    }
    return atomic_save(payload, path)


def load_rgb_finetune(model: DadModel, path: PathLike, allow_base_mismatch: bool = False
                      ) -> JsonDict:
    """Replace the RGB patch embedding with a fine-tuned one; returns its config.

    `model.base_fingerprint` keeps naming the original base weights.
    """
    obj = _payload(path, RGBFT_FORMAT, 'patch_embed')
    _check_base(model, obj, path, allow_base_mismatch)
    state = obj['patch_embed']
    if not isinstance(state, Mapping):
        msg = f'{path} has a malformed patch_embed entry'
        raise CheckpointError(msg)
    pe = model.backbone.patch_embed
    check_keys(pe.state_dict(), state, path)
    pe.load_state_dict({k: v.to(model.alpha.dtype) for k, v in state.items()})
    return _config_of(obj, path)
