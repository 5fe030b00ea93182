"""A training run's state, built in one place: model, data, tuples, teacher cache, optimiser.

`build_state` makes every part in a fixed order (the RNG is seeded after the data and the
trainable parameters are set, before the teacher cache and the first batch), so a run is
reproducible from its config, and every input problem raises before the first step.
"""

from __future__ import annotations

import random
import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn
from tqdm import tqdm

from dad_ros.data.frame import Frame
from dad_ros.depth.settings import DepthRecord, relative_norm_note
from dad_ros.errors import BagDataError, CheckpointError, ConfigError
from dad_ros.frames.cache import (
    SENSOR_DEPTH,
    CachedDepth,
    DepthSource,
    FrameStore,
    cache_key,
    load_traversal,
)
from dad_ros.model import (
    DadModel,
    Preprocessor,
    load_base,
    make_depth_embed,
    resolve_preprocessing,
)
from dad_ros.train import distributed
from dad_ros.train.augment import augment, step_generator
from dad_ros.train.config import TrainConfig
from dad_ros.train.distributed import Dist
from dad_ros.train.modes import Embed, TrainingMode, get_mode
from dad_ros.train.pairs import Indices, TupleRule, Tuples, mine_tuples
from dad_ros.train.precision import (
    StepPrecision,
    from_storage,
    resolve_step_precision,
    to_storage,
)
from dad_ros.train.rundir import RunDir
from dad_ros.util import atomic_path
from dad_ros.util.jsontypes import JsonObject


@dataclass(eq=False)
class FrameEmbedder:
    """Runs the model over stored frames: batches for steps, every frame for mining."""

    model: DadModel
    store: FrameStore
    dist: Dist
    device: torch.device
    batch_size: int
    uses_depth: bool
    progress: bool
    precision: StepPrecision

    def inputs(self, idx: Indices) -> tuple[Tensor, Tensor | None]:
        """RGB (and, where the mode uses it, depth) of global frame indices, on the device."""
        rgb, depth = self.store.gather(idx)
        rgb_t = torch.from_numpy(rgb).to(self.device)
        depth_t = None
        if self.uses_depth and depth is not None:
            depth_t = torch.from_numpy(depth).to(self.device)
        return rgb_t, depth_t

    def __call__(self, fn: Embed, what: str) -> NDArray[np.float32]:
        """Descriptors of every frame (train and validation), sharded over processes."""
        n = len(self.store)
        mine = distributed.shard(n, self.dist)
        bs = self.batch_size
        parts = []
        chunks: Iterable[int] = range(0, len(mine), bs)
        if self.progress and self.dist.main:
            chunks = tqdm(chunks, desc=what, unit='batch', leave=False)
        was_training = self.model.training
        self.model.eval()
        with torch.no_grad(), self.precision.autocast():
            for s in chunks:
                rgb, depth = self.inputs(mine[s:s + bs])
                parts.append(fn(rgb, depth).float())
        self.model.train(was_training)
        d = self.model.descriptor_dim
        local = torch.cat(parts) if parts else torch.zeros(0, d, device=self.device)
        return distributed.gather_rows(local, n, self.dist).cpu().numpy()


@dataclass(eq=False)
class TrainState:
    """Everything one run holds; the trainer's loop and the mode's steps read it."""

    cfg: TrainConfig
    mode: TrainingMode
    run: RunDir
    dist: Dist
    device: torch.device
    model: DadModel
    #: What training steps call: the model, wrapped in DistributedDataParallel under torchrun.
    forward: nn.Module
    pre: Preprocessor
    store: FrameStore
    train_idx: Indices
    val_idx: Indices
    tuples: Tuples
    embed: FrameEmbedder
    rng: np.random.Generator
    #: z_t of every frame (modes that cache the teacher), else None.
    teacher_z: TeacherCache | None
    steps_per_epoch: int
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    precision: StepPrecision
    scaler: torch.amp.GradScaler
    progress: bool
    step: int = 0
    best_val: float | None = None
    #: What the checkpoint records of the depth the student trains on (modes with depth).
    depth_record: JsonObject | None = None

    @property
    def base_fingerprint(self) -> str:
        """sha256 of the base weights the run trains on."""
        return _fingerprint(self.model)

    def inputs(self, idx: Indices) -> tuple[Tensor, Tensor | None]:
        """A training step's inputs of global frame indices (see `FrameEmbedder.inputs`).

        With `augment`, the RGB is augmented from a generator of the seed and the step, so a
        resumed run draws what the uninterrupted one would have; depth stays as recorded.
        """
        rgb, depth = self.embed.inputs(idx)
        if self.cfg.augment > 0:
            rgb = augment(rgb, step_generator(self.cfg.seed, self.step), self.cfg.augment)
        return rgb, depth

    def local(self, n: int) -> slice[int, int, int]:
        """This process's rows of an n-row batch (all of them in a single process)."""
        part = distributed.shard(n, self.dist)
        return slice(int(part[0]), int(part[-1]) + 1) if len(part) else slice(0, 0)

    def retrieval_descriptors(self) -> NDArray[np.float32]:
        """Every frame's descriptor from the current model in the mode's retrieval path."""
        what = 'embedding (student)' if self.mode.uses_depth else 'embedding'
        return self.embed(self.mode.retrieval(self.model), what)


def build_state(cfg: TrainConfig, run: RunDir, dist: Dist, device: torch.device,
                progress: bool = True, resumed_base: str | None = None) -> TrainState:
    """Build a run's state from its config; nothing trains yet.

    Args:
        cfg: the validated options.
        run: the run directory (caches go to `run.cache` unless --cache-dir names a folder).
        dist: this process's place in a torchrun job.
        device: this process's device.
        progress: show progress bars (main process only).
        resumed_base: base fingerprint a resumed run was trained on (None: a new run).

    Raises:
        CheckpointError: an unknown base, or not the base a resumed run was trained on.
        BagDataError: unusable frames, or no anchor with positives and negatives.
        ConfigError: a traversal given twice, or nothing to train.

    """
    mode = get_mode(cfg.mode)
    precision = resolve_step_precision(cfg.precision, device)  # refuses fp16 without it
    model = load_model(cfg, device)
    fp = _fingerprint(model)
    if resumed_base is not None and resumed_base != fp:
        msg = (f'{run.root} was trained on base {resumed_base[:16]}... but --base is '
               f'{fp[:16]}...; resume with the same base')
        raise CheckpointError(msg)
    mc = model.config
    # Training states all four settings (TrainConfig has their defaults); checkpoints record them.
    pre = resolve_preprocessing(None, overrides=cfg.preprocess(), patch_size=mc.patch_size,
                                num_clusters=mc.num_clusters)
    cache = cache_root(cfg, run)
    depth, depth_record = training_depth(cfg, cache, device, pre, dist) if mode.uses_depth \
        else (SENSOR_DEPTH, None)
    store, train_idx, val_idx = load_frames(cfg, cache, dist, pre, mode.uses_depth, progress,
                                            depth)
    tuples = mine(cfg, store, train_idx)
    trainable = mode.trainable(model, cfg)
    if mode.reduces_frozen_weights:
        precision.reduce_frozen(model)
    rng = np.random.default_rng(cfg.seed)
    random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    embed = FrameEmbedder(model, store, dist, device, cfg.embed_batch_size, mode.uses_depth,
                          progress, precision)
    teacher_z = None
    if mode.caches_teacher:
        teacher_z = teacher_cache(cache, model, pre, store, cfg.frame_every, embed, dist)
    steps = mode.steps_per_epoch(tuples, cfg)
    optimizer = torch.optim.AdamW(mode.param_groups(model, cfg, trainable), lr=cfg.lr,
                                  weight_decay=cfg.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_schedule(cfg, steps))
    model.backbone.grad_checkpointing = cfg.grad_checkpointing and device.type == 'cuda'
    return TrainState(cfg, mode, run, dist, device, model, wrap(model, dist, device), pre,
                      store, train_idx, val_idx, tuples, embed, rng, teacher_z, steps,
                      optimizer, scheduler, precision, precision.grad_scaler(), progress,
                      depth_record=depth_record)


def cache_root(cfg: TrainConfig, run: RunDir) -> Path:
    """Where the run's caches live: --cache-dir, else the run directory's own.

    Per run by default: a traversal's frames take gigabytes (5000 frames at 322 px are 6 GB
    of RGB), and a run directory's go when it is deleted; a shared folder would keep every
    preprocessing ever used. Runs on the same data pass one --cache-dir to decode it once.
    """
    return Path(cfg.cache_dir) if cfg.cache_dir else run.cache


def training_depth(cfg: TrainConfig, cache: Path, device: torch.device, pre: Preprocessor,
                   dist: Dist) -> tuple[DepthSource, JsonObject]:
    """The depth source of a 'dad' run and the record its checkpoint keeps of it.

    With `--depth-source dav2` the DAv2 model is loaded (its load errors stop the run before
    any data is read) and each frame's depth is computed once into `cache`, where later
    runs with other preprocessing find it again.

    Raises:
        CheckpointError: the DAv2 weights are missing, unreadable or do not fit.
        ConfigError: their kind or range cannot be known or contradicts the file.

    """
    settings = cfg.depth_settings()
    if not settings.is_dav2:
        return SENSOR_DEPTH, DepthRecord.sensor(pre.depth_norm).to_dict()
    from dad_ros.depth.source import open_dav2

    dav2 = open_dav2(settings, device)
    notes = [dav2.estimator.warning, relative_norm_note(dav2.kind, pre.depth_norm)]
    for note in notes:
        if note and dist.main:
            _note(note)
    return CachedDepth(dav2, cache), dav2.record(pre.depth_norm).to_dict()


def _fingerprint(model: DadModel) -> str:
    fp = model.base_fingerprint
    if fp is None:
        msg = 'the base model has no fingerprint (built on the meta device?)'
        raise CheckpointError(msg)
    return fp


def load_model(cfg: TrainConfig, device: torch.device) -> DadModel:
    """The base with F_d initialised as --depth-init says (seeded by --seed), in eval mode."""
    model = load_base(cfg.base, cfg.base_seed, 'cpu')
    if cfg.depth_init != 'rgb_sum':
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            model.depth_embed = make_depth_embed(model.backbone.patch_embed.proj,
                                                 cfg.depth_init)
    return model.to(device).eval()


def load_frames(cfg: TrainConfig, cache: Path, dist: Dist, pre: Preprocessor,
                need_depth: bool, progress: bool, depth: DepthSource = SENSOR_DEPTH,
                ) -> tuple[FrameStore, Indices, Indices]:
    """Every traversal through the frame cache; training frames first, then validation.

    With depth from a model (`depth` other than the sensor's) no recorded depth is read.

    Returns:
        (the store, training frame indices, validation frame indices).

    """
    recorded = depth.key == SENSOR_DEPTH.key or not need_depth
    topics = {'rgb': cfg.rgb_topic, 'depth': cfg.depth_topic if recorded else '',
              'pose': cfg.pose_topic}
    train_src = [*cfg.bags, *cfg.sequences]
    val_src = [*cfg.val_bags, *cfg.val_sequences]
    if not val_src and cfg.val_holdout == 'last' and len(train_src) > 1:
        val_src = [train_src.pop()]
    names = [Path(p).resolve() for p in train_src + val_src]
    if len(set(names)) != len(names):
        msg = 'a traversal is given twice (or is both a training and a validation input)'
        raise ConfigError(msg)
    bar = _frame_bar if progress and dist.main else None
    # Under torchrun rank 0 builds the frame caches first; the others then read them.
    if not dist.main:
        distributed.barrier(dist)
    travs = [load_traversal(p, cache, pre, topics, cfg.frame_every, need_depth, bar,
                            depth_source=depth, on_wait=_note if dist.main else None)
             for p in train_src + val_src]
    if dist.main:
        distributed.barrier(dist)
    store = FrameStore(travs)
    n_train = int(store.offsets[len(train_src)])
    return store, np.arange(n_train), np.arange(n_train, len(store))


def _note(text: str) -> None:
    print(f'dad_ros train: note: {text}', file=sys.stderr)


def _frame_bar(it: Iterable[Frame], desc: str) -> Iterable[Frame]:
    return tqdm(it, desc=desc, unit='frame', leave=False)


def mine(cfg: TrainConfig, store: FrameStore, train_idx: Indices) -> Tuples:
    """Anchors of the training frames with their positives (poses only, no descriptors).

    Raises:
        BagDataError: no anchor has enough positives and a negative (with the data's span).

    """
    rule = TupleRule(cfg.positive_radius, cfg.positive_heading_deg, cfg.negative_radius,
                     cfg.exclude_radius, cfg.exclude_adjacent_s)
    tuples = mine_tuples(store.positions, store.stamps, store.sequence, rule, cfg.anchor_every,
                         candidates=train_idx, min_positives=cfg.resolved_min_positives())
    if len(tuples) == 0:
        span = np.ptp(store.positions[train_idx], axis=0).max()
        msg = (f'no training anchor has {cfg.resolved_min_positives()} positive(s) within '
               f'{cfg.positive_radius} m and {cfg.positive_heading_deg} deg plus a negative '
               f'beyond {cfg.negative_radius} m ({len(train_idx)} frames spanning '
               f'{span:.1f} m); record revisits, or loosen --positive-radius / '
               '--negative-radius')
        raise BagDataError(msg)
    return tuples


@dataclass(eq=False)
class TeacherCache:
    """z_t of every frame, held in the run's storage dtype (bf16 in a bf16 run: half of fp32)."""

    z: Tensor  # [N, D] on the CPU, float32 or bfloat16

    def rows(self, frames: Indices, device: torch.device) -> Tensor:
        """z_t of global frame indices as float32 on `device` (the loss's dtype)."""
        return self.z[torch.from_numpy(np.asarray(frames, dtype=np.int64))].to(device).float()

    def numpy(self) -> NDArray[np.float32]:
        """Every row as float32 (validation of the teacher)."""
        return self.z.float().numpy()


def teacher_cache(cache: Path, model: DadModel, pre: Preprocessor, store: FrameStore,
                  frame_every: int, embed: FrameEmbedder, dist: Dist) -> TeacherCache:
    """z_t for every frame, computed once (and kept on disk for resume).

    The key names what z_t depends on: the base, the preprocessing, the precision it is
    computed and stored in, and each traversal's frame cache key (its content signature and
    how it was read), so a regenerated bag never gets the descriptors of the bag it replaced.
    """
    precision = embed.precision
    key = cache_key([_fingerprint(model), pre.to_config(), [t.key for t in store.traversals],
                     frame_every, precision.name])
    path = cache / f'teacher-{key}.npy'
    shape = (len(store), model.descriptor_dim)
    cached = None
    if path.is_file():
        try:
            cached = from_storage(np.load(path, allow_pickle=False), precision)
        except (OSError, ValueError):
            cached = None  # damaged or foreign: computed again and replaced
    usable = cached is not None and tuple(cached.shape) == shape
    # every rank embeds (a collective) or none does
    if distributed.all_agree(usable, dist) and cached is not None:
        return TeacherCache(cached)
    z = embed(lambda rgb, _d: model.teacher(rgb), 'teacher cache')
    stored = to_storage(torch.from_numpy(z), precision)
    if dist.main:
        with atomic_path(path) as tmp:
            np.save(tmp, stored)
    return TeacherCache(from_storage(stored, precision))


def lr_schedule(cfg: TrainConfig, steps_per_epoch: int) -> Callable[[int], float]:
    """Learning-rate factor per step: linear warm-up, then x gamma after each milestone."""
    warm = cfg.warmup_epochs * steps_per_epoch

    def factor(step: int) -> float:
        ramp = min(1.0, (step + 1) / warm) if warm > 0 else 1.0
        epoch = step // steps_per_epoch
        return ramp * cfg.gamma ** sum(epoch >= m for m in cfg.milestones)

    return factor


def wrap(model: DadModel, dist: Dist, device: torch.device) -> nn.Module:
    """The module training steps call: the model, in DistributedDataParallel under torchrun."""
    if not dist.enabled:
        return model
    from torch.nn.parallel import DistributedDataParallel

    ids = [device.index] if device.type == 'cuda' else None
    return DistributedDataParallel(model, device_ids=ids)
