"""The three training modes as objects: what trains, which loss and forward, which checkpoint.

* `dad`: only F_d and alpha learn (each with its own learning rate),
  L = triplet(z_s) + lambda (1 - cos(z_s, z_t)); z_t comes from a cache filled once per frame
  before the first step; the student (RGB + depth) is the retrieval path.
* `rgb-finetune`: only the RGB patch embedding learns, triplet loss on the RGB descriptor.
* `salad`: WildCross's SALAD recipe (last blocks + aggregator, places x views batches,
  multi-similarity loss and miner with the 50 m negative rule); a preset base trains everything.

The trainer holds no mode names: it asks its mode. A new mode is a subclass registered in
`TRAINING_MODES` (plus its name in `config.MODES` and `config.CHECKPOINT_NAMES`, which the CLI
needs without importing torch).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar, Protocol

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn

from dad_ros.errors import BagDataError, ConfigError
from dad_ros.model import PRESETS, DadModel, save_dad, save_rgb_finetune, save_salad, set_trainable
from dad_ros.train.config import CHECKPOINT_NAMES, TrainConfig
from dad_ros.train.losses import dad_loss, triplet_loss, wildcross_ms_loss
from dad_ros.train.pairs import Indices, Tuples, hard_negatives, make_places, place_batches

if TYPE_CHECKING:
    from dad_ros.frames.cache import FrameStore
    from dad_ros.train.precision import StepPrecision

#: Global frame indices of one batch (anchors, positives, negatives ...).
Batch = tuple[Indices, ...]
#: A loss and the numbers the step log records for it.
StepLoss = tuple[Tensor, dict[str, float]]
#: (RGB [B, 3, H, W], depth [B, 1, H, W] or None) -> descriptors [B, D].
Embed = Callable[[Tensor, Tensor | None], Tensor]


class TeacherRows(Protocol):
    """The cached teacher descriptors a distillation step reads (`state.TeacherCache`)."""

    def rows(self, frames: Indices, device: torch.device) -> Tensor:
        """z_t of global frame indices on `device`."""
        ...


class StepState(Protocol):
    """What a mode's steps read of the run; `train.state.TrainState` satisfies it.

    The modes' own view (read-only), so this module never imports the state that imports it.
    """

    @property
    def cfg(self) -> TrainConfig:
        """The run's settings."""
        ...
    @property
    def device(self) -> torch.device:
        """Where the step runs."""
        ...
    @property
    def model(self) -> DadModel:
        """The DAD model (unwrapped)."""
        ...
    @property
    def forward(self) -> nn.Module:
        """What steps call: the model, DDP-wrapped under torchrun."""
        ...
    @property
    def store(self) -> FrameStore:
        """The preprocessed frames."""
        ...
    @property
    def train_idx(self) -> Indices:
        """Global indices of the training frames."""
        ...
    @property
    def tuples(self) -> Tuples:
        """Positives and negatives per anchor."""
        ...
    @property
    def rng(self) -> np.random.Generator:
        """The run's generator (batches)."""
        ...
    @property
    def teacher_z(self) -> TeacherRows | None:
        """Cached z_t, or None."""
        ...
    @property
    def precision(self) -> StepPrecision:
        """Autocast and scaling of the step."""
        ...

    def inputs(self, idx: Indices) -> tuple[Tensor, Tensor | None]:
        """RGB (and depth where the mode uses it) of global frame indices, on the device."""
        ...

    def local(self, n: int) -> slice[int, int, int]:
        """This process's rows of an n-row batch."""
        ...


class TrainingMode(ABC):
    """One way to train: the parameters, their groups, the batches, the loss, the output."""

    #: The `--mode` value.
    name: ClassVar[str]
    #: Whether frames carry depth (cached, fed to the model, required of every frame).
    uses_depth: ClassVar[bool] = False
    #: Whether the frozen teacher's descriptors are cached per frame before the first step.
    caches_teacher: ClassVar[bool] = False
    #: Whether steps run the model in train() mode (SALAD's dropout); else eval().
    train_dropout: ClassVar[bool] = False
    #: Whether a bf16 run may keep the frozen matrix weights in bf16 (the checkpoint holds
    #: only trained weights, so nothing rounded is ever saved).
    reduces_frozen_weights: ClassVar[bool] = True

    @property
    def checkpoint_name(self) -> str:
        """File the mode writes into the run directory every epoch."""
        return CHECKPOINT_NAMES[self.name]

    @property
    def best_name(self) -> str:
        """File name of the best-validation copy of the checkpoint (e.g. dad_best.pt)."""
        stem, _, suffix = self.checkpoint_name.partition('.')
        return f'{stem}_best.{suffix}'

    def trainable(self, model: DadModel, cfg: TrainConfig) -> list[nn.Parameter]:
        """Unfreeze what the mode trains (requires_grad only) and return those parameters.

        Raises:
            ConfigError: nothing would train.

        """
        self._unfreeze(model, cfg)
        params = [p for p in model.parameters() if p.requires_grad]
        if not params:
            msg = f'mode {self.name!r} leaves no trainable parameter'
            raise ConfigError(msg)
        return params

    def _unfreeze(self, model: DadModel, cfg: TrainConfig) -> None:
        set_trainable(model, self.name, cfg.salad_blocks)

    def param_groups(self, model: DadModel, cfg: TrainConfig, params: list[nn.Parameter]
                     ) -> list[dict[str, object]]:
        """AdamW parameter groups (one, at --lr, unless the mode needs more)."""
        del model, cfg
        return [{'params': params}]

    def retrieval(self, model: DadModel) -> Embed:
        """Descriptors the mode is judged by (hard-negative mining, validation)."""
        return lambda rgb, _depth: model.teacher(rgb)

    @abstractmethod
    def steps_per_epoch(self, tuples: Tuples, cfg: TrainConfig) -> int:
        """Optimiser steps in one epoch over `tuples`."""

    @abstractmethod
    def batches(self, state: StepState, emb: NDArray[np.float32]) -> Iterator[Batch]:
        """One epoch of batches (global frame indices), drawn with `state.rng`.

        Args:
            state: the run.
            emb: every frame's descriptor from the current model (`retrieval`).

        """

    @abstractmethod
    def loss(self, state: StepState, batch: Batch) -> StepLoss:
        """This process's share of a batch through the training forward, and its loss."""

    @abstractmethod
    def save(self, model: DadModel, path: Path, config: Mapping[str, object]) -> None:
        """Write the mode's checkpoint (`config`: the run's options and preprocessing)."""


class TripletMode(TrainingMode):
    """Anchor, positive and hard negatives per row; hard negatives re-mined every epoch."""

    def steps_per_epoch(self, tuples: Tuples, cfg: TrainConfig) -> int:
        """One step per `batch_size` anchors."""
        return math.ceil(len(tuples) / cfg.batch_size)

    def batches(self, state: StepState, emb: NDArray[np.float32]) -> Iterator[Batch]:
        """Every anchor once, shuffled, with one random positive and fresh hard negatives."""
        cfg, t, rng = state.cfg, state.tuples, state.rng
        negs = hard_negatives(emb, t, cfg.negatives, cfg.negative_pool, rng,
                              candidates=state.train_idx)
        pos = np.array([rng.choice(t.positives(i)) for i in range(len(t))])
        order = rng.permutation(len(t))
        for s in range(0, len(order), cfg.batch_size):
            rows = order[s:s + cfg.batch_size]
            yield t.anchors[rows], pos[rows], negs[rows]

    def loss(self, state: StepState, batch: Batch) -> StepLoss:
        """Each distinct frame of the rows runs once; the objective sees them per role."""
        anchors, pos, negs = batch
        sl = state.local(len(anchors))
        anchors, pos, negs = anchors[sl], pos[sl], negs[sl]
        uniq, inv = np.unique(np.concatenate([anchors, pos, negs.reshape(-1)]),
                              return_inverse=True)
        rgb, depth = state.inputs(uniq)
        with state.precision.autocast():
            z = state.forward(rgb, depth).float()
        b = len(anchors)
        za = z[inv[:b]]
        zp = z[inv[b:2 * b]]
        zn = z[inv[2 * b:]].reshape(b, negs.shape[1], -1)
        return self.objective(state, za, zp, zn, z, rgb, uniq)

    @abstractmethod
    def objective(self, state: StepState, za: Tensor, zp: Tensor, zn: Tensor, z: Tensor,
                  rgb: Tensor, frames: Indices) -> StepLoss:
        """The loss of anchor / positive / negative descriptors ([b, D], [b, D], [b, K, D]).

        `z` holds the descriptor of every frame in `frames` (the batch's distinct frames) and
        `rgb` their images, for terms over the whole batch.
        """


class DadMode(TripletMode):
    """DAD: F_d and alpha learn; triplet on the student plus alignment to the teacher."""

    name = 'dad'
    uses_depth = True
    caches_teacher = True

    def param_groups(self, model: DadModel, cfg: TrainConfig, params: list[nn.Parameter]
                     ) -> list[dict[str, object]]:
        """F_d and alpha in their own groups (--depth-lr, --alpha-lr; alpha without decay).

        alpha scales every depth token, so a step on F_d moves the tokens alpha times less than
        the same step on alpha does; with one learning rate F_d hardly learns while alpha is
        small. Separate rates let F_d learn at a useful speed and keep alpha from running off.
        """
        del params
        alpha = [model.alpha] if model.alpha.requires_grad else []
        depth = [p for p in model.depth_embed.parameters() if p.requires_grad]
        groups = [{'params': depth, 'lr': cfg.depth_lr or cfg.lr},
                  {'params': alpha, 'lr': cfg.alpha_lr or cfg.lr, 'weight_decay': 0.0}]
        return [g for g in groups if g['params']]

    def retrieval(self, model: DadModel) -> Embed:
        """The student: RGB plus depth tokens."""
        def student(rgb: Tensor, depth: Tensor | None) -> Tensor:
            if depth is None:
                msg = 'the DAD student needs depth'
                raise BagDataError(msg)
            return model.student(rgb, depth)

        return student

    def objective(self, state: StepState, za: Tensor, zp: Tensor, zn: Tensor, z: Tensor,
                  rgb: Tensor, frames: Indices) -> StepLoss:
        """Triplet(z_s) + lambda (1 - cos(z_s, z_t)), z_t from the cache when it is on."""
        cfg = state.cfg
        if state.teacher_z is not None and cfg.teacher_cache:
            zt = state.teacher_z.rows(frames, state.device)
        else:
            with state.precision.autocast():
                zt = state.model.teacher_target(rgb).float()
        out = dad_loss(za, zp, zn, z, zt, cfg.margin, cfg.lambda_align, cfg.distance)
        return out.total, {'loss': out.total.item(), 'triplet': out.triplet.item(),
                           'alignment': out.alignment.item()}

    def save(self, model: DadModel, path: Path, config: Mapping[str, object]) -> None:
        """F_d and alpha with the base fingerprint and the run's options (DAD format)."""
        save_dad(model, path, config)


class RgbFinetuneMode(TripletMode):
    """The paper's "Baseline fine-tuned": only the RGB patch embedding learns, no depth."""

    name = 'rgb-finetune'

    def objective(self, state: StepState, za: Tensor, zp: Tensor, zn: Tensor, z: Tensor,
                  rgb: Tensor, frames: Indices) -> StepLoss:
        """Triplet on the RGB descriptor."""
        cfg = state.cfg
        loss = triplet_loss(za, zp, zn, cfg.margin, cfg.distance)
        return loss, {'loss': loss.item(), 'triplet': loss.item()}

    def save(self, model: DadModel, path: Path, config: Mapping[str, object]) -> None:
        """The patch embedding with the base fingerprint (RGB-finetune format)."""
        save_rgb_finetune(model, path, config)


class SaladMode(TrainingMode):
    """WildCross's SALAD fine-tuning: places x views batches, multi-similarity loss."""

    name = 'salad'
    train_dropout = True
    #: Its checkpoint is the whole base, frozen blocks included: they stay fp32 (autocast only).
    reduces_frozen_weights = False

    def _unfreeze(self, model: DadModel, cfg: TrainConfig) -> None:
        if cfg.base in PRESETS and not Path(cfg.base).exists():
            model.requires_grad_(True)  # a random base learns everything
        else:
            super()._unfreeze(model, cfg)

    def steps_per_epoch(self, tuples: Tuples, cfg: TrainConfig) -> int:
        """One step per chunk of `places_per_batch` places; a chunk of one place is dropped.

        Raises:
            BagDataError: fewer than two places.

        """
        n = len(tuples)
        chunks = [min(cfg.places_per_batch, n - s) for s in range(0, n, cfg.places_per_batch)]
        steps = sum(c >= 2 for c in chunks)
        if steps == 0:
            msg = (f'salad mode needs at least 2 places, found {n}; record more revisits '
                   'or lower --min-positives')
            raise BagDataError(msg)
        return steps

    def batches(self, state: StepState, emb: NDArray[np.float32]) -> Iterator[Batch]:
        """Shuffled places, `views` frames each (the descriptors are not needed)."""
        del emb
        cfg = state.cfg
        yield from place_batches(make_places(state.tuples), cfg.places_per_batch, cfg.views,
                                 state.rng)

    def loss(self, state: StepState, batch: Batch) -> StepLoss:
        """MS loss with the MS miner; pairs farther than --negative-radius are negatives."""
        cfg = state.cfg
        frames, labels = batch
        sl = state.local(len(frames))
        frames, labels = frames[sl], labels[sl]
        rgb, _ = state.inputs(frames)
        with state.precision.autocast():
            z = state.forward(rgb)
        pos = torch.from_numpy(state.store.positions[frames]).to(state.device)
        loss, active = wildcross_ms_loss(z.float(), torch.from_numpy(labels).to(state.device),
                                         pos, cfg.negative_radius, cfg.miner_epsilon,
                                         cfg.ms_alpha, cfg.ms_beta, cfg.ms_base)
        return loss, {'loss': loss.item(), 'ms_loss': loss.item(), 'mined': active}

    def save(self, model: DadModel, path: Path, config: Mapping[str, object]) -> None:
        """The base weights in the official flat SALAD layout (the options are not stored)."""
        del config
        save_salad(model, path)


TRAINING_MODES: dict[str, TrainingMode] = {
    m.name: m for m in (DadMode(), RgbFinetuneMode(), SaladMode())}


def get_mode(name: str) -> TrainingMode:
    """The mode object of a `--mode` value.

    Raises:
        ConfigError: an unknown mode.

    """
    try:
        return TRAINING_MODES[name]
    except KeyError:
        msg = f'mode must be one of {", ".join(TRAINING_MODES)}, got {name!r}'
        raise ConfigError(msg) from None
