"""Evaluation runs: build the compared models, embed each sequence once, run the protocol.

Descriptors are cached on disk per model (keyed by the weights' fingerprints and the
preprocessing) and per sequence (keyed by its files, topics and stride), so re-running an
evaluation, or adding a model to it, embeds only what is new.
"""

from __future__ import annotations

import hashlib
import typing
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from dad_ros import defaults
from dad_ros.data.frame import Frame
from dad_ros.depth.settings import DepthSettings
from dad_ros.errors import BagDataError, ConfigError
from dad_ros.eval.retrieval.wildcross import (
    Protocol,
    RecallResult,
    Recalls,
    average_inter,
    average_intra,
    inter_pairs,
    inter_sequence,
    intra_sequence,
)
from dad_ros.frames.cache import (
    SENSOR_DEPTH,
    CachedDepth,
    DepthSource,
    cache_key,
    check_frame,
    open_traversal,
    source_name,
    source_signature,
)
from dad_ros.util import atomic_path

if TYPE_CHECKING:
    from torch import Tensor

    from dad_ros.model.dad import DadModel
    from dad_ros.model.preprocess import Preprocessor

#: Model names used in results.json, in table order, with their display names.
MODEL_NAMES = {'baseline': 'Baseline', 'rgb_finetuned': 'Baseline fine-tuned', 'dad': 'DAD'}
THUMB_SIDE = 96
CACHE_VERSION = 1


# typing.Protocol: `Protocol` in this module is WildCross's thresholds.
class Embedder(typing.Protocol):
    """What evaluation runs: a `DadModel`, or a `dad_ros.model.runtime.Encoder` around one."""

    def teacher(self, rgb: Tensor) -> Tensor:
        """[B, 3, H, W] -> [B, D] RGB-only descriptors."""
        ...

    def student(self, rgb: Tensor, depth: Tensor) -> Tensor:
        """[B, 3, H, W] + [B, 1, H, W] -> [B, D] depth-aware descriptors."""
        ...


class TaggedEmbedder(Embedder, typing.Protocol):
    """An `Embedder` whose `tag` (precision, backend) joins the descriptor cache key."""

    @property
    def tag(self) -> str:
        """Short name of how it computes (e.g. 'openvino-bf16')."""
        ...


@dataclass
class ModelSpec:
    """One compared model and how its inputs are prepared."""

    name: str
    model: Embedder
    preprocess: Preprocessor
    uses_depth: bool
    key: str
    #: Where the student's depth comes from (models that use depth).
    depth: DepthSource = SENSOR_DEPTH

    def embed(self, rgb: Tensor, depth: Tensor | None) -> Tensor:
        """[B, 3, H, W] (+ [B, 1, H, W]) -> [B, D] descriptors."""
        if self.uses_depth:
            assert depth is not None  # load_sequence gives depth to every model that uses it
            return self.model.student(rgb, depth)
        return self.model.teacher(rgb)


@dataclass
class SequenceData:
    """The subsampled frames of one sequence: what the protocol and the figures need."""

    name: str
    path: str
    positions: NDArray[np.float64]
    stamps: NDArray[np.float64]
    thumbs: NDArray[np.uint8]  # [N, h, w, 3] (memory-mapped)
    descriptors: dict[str, NDArray[np.float32]] = field(default_factory=dict)


def file_digest(path: str | Path) -> str:
    """sha256 of a file's bytes (identifies a DAD / fine-tuned checkpoint)."""
    h = hashlib.sha256()
    with open(path, 'rb') as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b''):
            h.update(chunk)
    return h.hexdigest()


def build_models(base: str, base_seed: int = 0, dad: str | None = None,
                 rgb_finetuned: str | None = None,
                 image_size: Sequence[int] = (defaults.IMAGE_SIZE,),
                 resize: str = defaults.WILDCROSS_RESIZE, device: str = 'cpu',
                 allow_base_mismatch: bool = False, depth: DepthSettings | None = None,
                 depth_cache: Path | None = None, allow_depth_mismatch: bool = False,
                 notes: list[str] | None = None,
                 encoder: Callable[[DadModel], TaggedEmbedder] | None = None) -> list[ModelSpec]:
    """Load the baseline (always) and the DAD / fine-tuned models given.

    `encoder` wraps each loaded model (e.g. in a `dad_ros.model.runtime.Encoder` with a
    precision and backend); its `tag` joins the descriptor cache key, so descriptors
    computed at another precision are never reused. Without it the models run as they are
    (fp32 torch).

    Every model shares the evaluation's image size and resize mode; DAD's depth scaling comes
    from its checkpoint (`resolve_preprocessing` with the size and mode as overrides). DAD's
    depth is the recorded one, or with `depth` 'dav2' computed by Depth Anything V2 (each
    frame's once, into `depth_cache`), and is checked against the checkpoint's record.

    Raises:
        CheckpointError: a checkpoint trained on other base weights, or DAD fed other depth
            than its record names (unless `allow_depth_mismatch`, then a note).

    """
    import copy

    from dad_ros.model import load_base, load_dad, load_rgb_finetune, resolve_preprocessing

    base_model = load_base(base, base_seed, 'cpu').eval()
    mc = base_model.config
    size = list(image_size) if len(image_size) == 2 else [image_size[0], image_size[0]]
    common = {'image_size': size, 'resize': resize}

    def prep(recorded: Mapping[str, object] | None = None) -> Preprocessor:
        return resolve_preprocessing(recorded, overrides=common, patch_size=mc.patch_size,
                                     num_clusters=mc.num_clusters)

    def wrap(model: DadModel) -> tuple[Embedder, list[str]]:
        if encoder is None:
            return model, []
        enc = encoder(model)
        return enc, [enc.tag]

    fp = base_model.base_fingerprint
    p0 = prep()
    run, tag = wrap(base_model.to(device))
    specs = [ModelSpec('baseline', run, p0, False,
                       cache_key([CACHE_VERSION, fp, p0.to_config(), *tag]))]
    if rgb_finetuned:
        m = copy.deepcopy(base_model).cpu()
        load_rgb_finetune(m, rgb_finetuned, allow_base_mismatch)
        p = prep()  # RGB only: its recorded depth settings do not matter
        run, tag = wrap(m.to(device).eval())
        specs.append(ModelSpec('rgb_finetuned', run, p, False,
                               cache_key([CACHE_VERSION, fp, file_digest(rgb_finetuned),
                                          p.to_config(), *tag])))
    if dad:
        m = copy.deepcopy(base_model).cpu()
        recorded = load_dad(m, dad, allow_base_mismatch)
        p = prep(recorded)
        source = dad_depth(dad, recorded, p.depth_norm, depth or DepthSettings(), device,
                           depth_cache, allow_depth_mismatch, notes if notes is not None else [])
        run, tag = wrap(m.to(device).eval())
        parts = [CACHE_VERSION, fp, file_digest(dad), p.to_config(), *tag]
        if source.key != SENSOR_DEPTH.key:
            parts.append(source.key)
        specs.append(ModelSpec('dad', run, p, True, cache_key(parts), source))
    return specs


def dad_depth(dad: str, recorded: Mapping[str, object], depth_norm: str, settings: DepthSettings,
              device: str, depth_cache: Path | None, allow_mismatch: bool,
              notes: list[str]) -> DepthSource:
    """The depth DAD is evaluated on, checked against its checkpoint's record."""
    from dad_ros.depth.settings import DepthRecord, check_depth_record, relative_norm_note

    trained = DepthRecord.from_config(recorded, dad)
    source: DepthSource = SENSOR_DEPTH
    used = DepthRecord.sensor(depth_norm)
    if settings.is_dav2:
        from dad_ros.depth.source import open_dav2

        dav2 = open_dav2(settings, device, trained)
        notes += [n for n in (dav2.estimator.warning, relative_norm_note(dav2.kind, depth_norm))
                  if n]
        used = dav2.record(depth_norm)
        source = dav2 if depth_cache is None else CachedDepth(dav2, depth_cache)
    notes += check_depth_record(trained, used, allow=allow_mismatch, checkpoint=dad,
                                override='--allow-depth-mismatch')
    return source


def _thumb(rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
    from PIL import Image

    img = Image.fromarray(rgb)
    img = img.resize((THUMB_SIDE, THUMB_SIDE), Image.Resampling.BILINEAR)
    return np.asarray(img)


def _save(path: Path, array: NDArray[np.float32] | NDArray[np.uint8]) -> None:
    with atomic_path(path) as tmp:
        np.save(tmp, array)


def load_sequence(path: str, models: Sequence[ModelSpec], stride: int, cache_root: Path,
                  topics: Mapping[str, str | None], batch_size: int = 32, device: str = 'cpu',
                  progress: Callable[[Iterable[Frame], str], Iterable[Frame]] | None = None
                  ) -> SequenceData:
    """Every stride-th frame of a sequence with each model's descriptors (cached).

    Raises:
        BagDataError: frames without pose, or without depth while DAD is evaluated.

    """
    import torch

    # The recorded depth is paired as before even when DAD's comes from a model: the frames
    # (bags synchronise RGB with depth) stay the same whichever depth a run evaluates.
    name = source_name(path)
    key = cache_key([CACHE_VERSION, source_signature(path), dict(topics), stride])
    folder = cache_root / f'{name}-{key}'
    frames_file = folder / 'frames.npz'
    missing = [m for m in models if not (folder / f'{m.name}-{m.key}.npy').is_file()]
    if frames_file.is_file() and not missing:
        meta = np.load(frames_file)
        seq = SequenceData(name, str(path), meta['positions'], meta['stamps'],
                           np.load(folder / 'thumbs.npy', mmap_mode='r'))
        for m in models:
            seq.descriptors[m.name] = np.load(folder / f'{m.name}-{m.key}.npy')
        return seq
    folder.mkdir(parents=True, exist_ok=True)
    positions: list[NDArray[np.float64]] = []
    stamps: list[float] = []
    thumbs: list[NDArray[np.uint8]] = []
    out: dict[str, list[NDArray[np.float32]]] = {m.name: [] for m in missing}
    batch: list[Frame] = []
    need_depth = any(m.uses_depth and m.depth.key == SENSOR_DEPTH.key for m in missing)

    def flush() -> None:
        if not batch:
            return
        with torch.no_grad():
            for m in missing:
                rgb, depth = m.preprocess.batch([f.rgb for f in batch],
                                                [_depth_of(m, f, path) for f in batch]
                                                if m.uses_depth else None)
                d = None if depth is None else depth.to(device)
                out[m.name].append(m.embed(rgb.to(device), d).float().cpu().numpy())
        batch.clear()

    frames = open_traversal(path, dict(topics), stride)
    models_depth = {m.depth.key.split(':')[0] for m in missing if m.uses_depth} - {'sensor'}
    what = f'embedding {name}' + ''.join(f' + {k} depth' for k in sorted(models_depth))
    it = progress(frames, what) if progress else frames
    for frame in it:
        check_frame(frame, path, need_depth, 'evaluation')
        assert frame.pose is not None  # check_frame refused frames without one
        positions.append(np.asarray(frame.pose.position, dtype=np.float64))
        stamps.append(float(frame.stamp))
        thumbs.append(_thumb(frame.rgb))
        batch.append(frame)
        if len(batch) >= batch_size:
            flush()
    flush()
    if not positions:
        msg = f'{path} yielded no frames (check the topics)'
        raise BagDataError(msg)
    for m in missing:
        _save(folder / f'{m.name}-{m.key}.npy', np.concatenate(out[m.name]))
    _save(folder / 'thumbs.npy', np.stack(thumbs))
    with atomic_path(frames_file) as tmp:
        np.savez(tmp, positions=np.stack(positions), stamps=np.asarray(stamps))
    return load_sequence(path, models, stride, cache_root, topics, batch_size, device)


def _depth_of(model: ModelSpec, frame: Frame, path: str) -> NDArray[np.float32]:
    depth = model.depth(frame)
    if depth is None:
        msg = f'{path}: frame at t={frame.stamp:.3f} has no depth; DAD evaluation needs depth'
        raise BagDataError(msg)
    return depth


#: results.json as built: 'intra' / 'inter' -> model -> sequence, pair or average.
Results: typing.TypeAlias = dict[str, dict[str, dict[str, Recalls]]]


@dataclass
class Evaluation:
    """Results of one evaluation: the results.json content plus per-query details."""

    results: Results
    intra: dict[tuple[str, str], RecallResult]
    inter: dict[tuple[str, str, str], RecallResult]
    pair_env: dict[str, str]


def evaluate(sequences: Sequence[SequenceData], model_names: Sequence[str],
             protocol: Protocol, which: str = 'both',
             env_overrides: Mapping[str, str] | None = None) -> Evaluation:
    """Run intra and/or inter-sequence evaluation for every model.

    Args:
        sequences: embedded sequences (names must be unique).
        model_names: keys of `SequenceData.descriptors` to evaluate.
        protocol: thresholds.
        which: 'intra', 'inter' or 'both'.
        env_overrides: sequence -> environment (from `--env`).

    Returns:
        results.json content (recalls in percent) and the per-query results.

    """
    if which not in ('intra', 'inter', 'both'):
        msg = f"protocol must be intra, inter or both, got {which!r}"
        raise ConfigError(msg)
    names = [s.name for s in sequences]
    if len(set(names)) != len(names):
        msg = f'sequence names must be unique, got {names}'
        raise ConfigError(msg)
    by_name = {s.name: s for s in sequences}
    results: Results = {'intra': {}, 'inter': {}}
    intra: dict[tuple[str, str], RecallResult] = {}
    inter: dict[tuple[str, str, str], RecallResult] = {}
    pairs = inter_pairs(names, env_overrides)
    pair_env = {f'{q}/{d}': env for q, d, env in pairs}
    if which in ('inter', 'both') and not pairs:
        msg = ('inter-sequence evaluation needs two or more sequences of one environment; '
               'group them with --env NAME=SEQ,SEQ')
        raise ConfigError(msg)
    for model in model_names:
        if which in ('intra', 'both'):
            per: dict[str, Recalls] = {}
            for s in sequences:
                res = intra_sequence(s.positions, s.stamps, s.descriptors[model], protocol)
                intra[(model, s.name)] = res
                per[s.name] = res.summary()
            per['average'] = average_intra({k: v for k, v in per.items()})
            results['intra'][model] = per
        if which in ('inter', 'both'):
            per = {}
            for q, d, _env in pairs:
                qs, ds = by_name[q], by_name[d]
                res = inter_sequence(qs.positions, qs.descriptors[model], ds.positions,
                                     ds.descriptors[model], protocol)
                inter[(model, q, d)] = res
                per[f'{q}/{d}'] = res.summary()
            per.update(average_inter(per, pair_env))
            results['inter'][model] = per
    return Evaluation(results, intra, inter, pair_env)
