"""The training loop for all three modes, with teacher cache, mining, checkpoints and resume.

* `dad`: only F_d and alpha learn, L = triplet(z_s) + lambda (1 - cos(z_s, z_t)); z_t comes from
  a cache filled once per frame before the first step.
* `rgb-finetune`: only the RGB patch embedding learns, triplet loss on the RGB descriptor.
* `salad`: WildCross's SALAD recipe (last blocks + aggregator, places x views batches,
  multi-similarity loss and miner with the 50 m negative rule); a preset base trains everything.

Every epoch writes the mode's checkpoint, `resume.pt` (weights being trained, optimiser,
scheduler and every RNG state) and `log.jsonl` lines atomically, so `--resume` continues with
exactly the weights an uninterrupted run would have.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from dad_ros.data.cache import FrameStore, cache_key, load_traversal
from dad_ros.errors import BagDataError, CheckpointError, ConfigError
from dad_ros.eval.wildcross import Protocol, inter_sequence
from dad_ros.train import distributed
from dad_ros.train.config import CHECKPOINT_NAMES, TrainConfig
from dad_ros.train.curves import plot_curves
from dad_ros.train.losses import dad_loss, triplet_loss, wildcross_ms_loss
from dad_ros.train.pairs import (
    TupleRule,
    Tuples,
    hard_negatives,
    make_places,
    mine_tuples,
    place_batches,
)
from dad_ros.train.rundir import CONFIG_NAME, CURVES_NAME, LOG_NAME, RESUME_NAME, RunLog

RESUME_FORMAT = 'dad_ros.resume/1'
#: Options a resumed run may change (they do not alter the maths).
RESUMABLE_CHANGES = ('epochs', 'device', 'threads', 'log_every', 'embed_batch_size')


class _Forward(nn.Module):
    """What one training step runs: the mode's descriptor, optionally block-checkpointed.

    Wrapped in DistributedDataParallel under torchrun, so the checkpointing lives inside
    `forward` where DDP expects the computation.
    """

    def __init__(self, model: nn.Module, checkpointing: bool) -> None:
        super().__init__()
        self.model = model
        self.checkpointing = checkpointing

    def forward(self, rgb: Tensor, depth: Tensor | None = None) -> Tensor:
        """([B, 3, H, W], optional [B, 1, H, W]) -> [B, D] descriptors."""
        if not self.checkpointing:
            return self.model(rgb, depth)
        from torch.utils.checkpoint import checkpoint

        m = self.model
        extra = None if depth is None else m.depth_tokens(depth, rgb.shape)
        tokens = m.backbone.prepare_tokens(rgb, extra)
        for block in m.backbone.blocks:
            tokens = checkpoint(block, tokens, use_reentrant=False)
        tokens = m.backbone.norm(tokens)
        h, w = m.backbone.grid_size(*rgb.shape[-2:])
        feats = tokens[:, 1:].reshape(tokens.shape[0], h, w, -1).permute(0, 3, 1, 2)
        return m.aggregator(feats, tokens[:, 0]).float()


class Trainer:
    """One training run in `run_dir` (created, or continued with `resume=True`)."""

    def __init__(self, config: TrainConfig, run_dir: str | Path, resume: bool = False,
                 progress: bool = True) -> None:
        self.cfg = config
        self.run_dir = Path(run_dir)
        self.resume = resume
        self.progress = progress
        self.cfg.validate()

    # ----------------------------------------------------------------------- public

    def run(self) -> Path:
        """Train and return the checkpoint path; every input problem raises before step 1."""
        cfg = self.cfg
        self.dist, self.device = distributed.init(cfg.device)
        try:
            return self._run()
        finally:
            distributed.shutdown(self.dist)

    # ----------------------------------------------------------------------- set-up

    def _run(self) -> Path:
        cfg = self.cfg
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        state = self._read_resume() if self.resume else None
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.model = self._load_model()
        if state is not None and state['base_fingerprint'] != self.model.base_fingerprint:
            msg = (f'{self.run_dir} was trained on base {state["base_fingerprint"][:16]}... but '
                   f'--base is {self.model.base_fingerprint[:16]}...; resume with the same base')
            raise CheckpointError(msg)
        self.base_fingerprint = self.model.base_fingerprint
        self.pre = self._preprocessor()
        self.store, self.train_idx, self.val_idx = self._load_data()
        self.tuples = self._mine()
        self.trainable = self._set_trainable()
        self.rng = np.random.default_rng(cfg.seed)
        random.seed(cfg.seed)
        torch.manual_seed(cfg.seed)
        self.teacher_z = self._teacher_cache() if cfg.mode == 'dad' else None
        self.steps_per_epoch = self._steps_per_epoch()
        self.optimizer = torch.optim.AdamW(self._param_groups(), lr=cfg.lr,
                                           weight_decay=cfg.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, self._lr_factor)
        self.amp_dtype = self._amp_dtype()
        self.scaler = torch.amp.GradScaler('cuda', enabled=self.amp_dtype == torch.float16)
        self.forward = self._wrap()
        start_epoch, self.step = 0, 0
        self.best_val: float | None = None
        if state is not None:
            start_epoch, self.step = self._restore(state)
        elif self.dist.main:
            cfg.write_yaml(self.run_dir / CONFIG_NAME)
            (self.run_dir / LOG_NAME).write_text('')
        self._log_header(start_epoch)
        emb = self._embed_model()
        if state is None:
            self._log_epoch(0, emb, {}, 0.0, 0.0)
        for epoch in range(start_epoch, cfg.epochs):
            t0 = time.perf_counter()
            means = self._train_epoch(epoch, emb)
            train_s = time.perf_counter() - t0
            emb = self._embed_model()
            record = self._log_epoch(epoch + 1, emb, means, train_s,
                                     time.perf_counter() - t0)
            self._save(epoch + 1, record.get('val_R@1'))
        distributed.barrier(self.dist)
        return self.run_dir / CHECKPOINT_NAMES[cfg.mode]

    def _load_model(self) -> Any:
        from dad_ros.model import load_base

        cfg = self.cfg
        model = load_base(cfg.base, cfg.base_seed, 'cpu')
        if cfg.depth_init != 'rgb_sum':
            from dad_ros.model import make_depth_embed

            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(cfg.seed)
                model.depth_embed = make_depth_embed(model.backbone.patch_embed.proj,
                                                     cfg.depth_init)
        return model.to(self.device).eval()

    def _preprocessor(self) -> Any:
        from dad_ros.model import Preprocessor

        mc = self.model.config
        return Preprocessor(**self.cfg.preprocess(), patch_size=mc.patch_size,
                            num_clusters=mc.num_clusters)

    def _load_data(self) -> tuple[FrameStore, np.ndarray, np.ndarray]:
        cfg = self.cfg
        need_depth = cfg.mode == 'dad'
        topics = {'rgb': cfg.rgb_topic, 'depth': cfg.depth_topic, 'pose': cfg.pose_topic}
        train_src = [*cfg.bags, *cfg.sequences]
        val_src = [*cfg.val_bags, *cfg.val_sequences]
        if not val_src and cfg.val_holdout == 'last' and len(train_src) > 1:
            val_src = [train_src.pop()]
        names = [Path(p).resolve() for p in train_src + val_src]
        if len(set(names)) != len(names):
            msg = 'a traversal is given twice (or is both a training and a validation input)'
            raise ConfigError(msg)
        cache = self.run_dir / 'cache'
        bar = self._bar_factory()
        # Under torchrun rank 0 builds the frame caches first; the others then read them.
        if not self.dist.main:
            distributed.barrier(self.dist)
        travs = [load_traversal(p, cache, self.pre, topics, cfg.frame_every, need_depth, bar)
                 for p in train_src + val_src]
        if self.dist.main:
            distributed.barrier(self.dist)
        store = FrameStore(travs)
        n_train = int(store.offsets[len(train_src)])
        return store, np.arange(n_train), np.arange(n_train, len(store))

    def _mine(self) -> Tuples:
        cfg = self.cfg
        rule = TupleRule(cfg.positive_radius, cfg.positive_heading_deg, cfg.negative_radius,
                         cfg.exclude_radius, cfg.exclude_adjacent_s)
        s = self.store
        tuples = mine_tuples(s.positions, s.stamps, s.sequence, rule, cfg.anchor_every,
                             candidates=self.train_idx,
                             min_positives=cfg.resolved_min_positives())
        if len(tuples) == 0:
            span = np.ptp(s.positions[self.train_idx], axis=0).max()
            msg = (f'no training anchor has {cfg.resolved_min_positives()} positive(s) within '
                   f'{cfg.positive_radius} m and {cfg.positive_heading_deg} deg plus a negative '
                   f'beyond {cfg.negative_radius} m ({len(self.train_idx)} frames spanning '
                   f'{span:.1f} m); record revisits, or loosen --positive-radius / '
                   '--negative-radius')
            raise BagDataError(msg)
        return tuples

    def _set_trainable(self) -> list[nn.Parameter]:
        from dad_ros.model import PRESETS, set_trainable

        cfg = self.cfg
        if cfg.mode == 'salad' and cfg.base in PRESETS and not Path(cfg.base).exists():
            self.model.requires_grad_(True)  # a random base learns everything
        else:
            set_trainable(self.model, cfg.mode, cfg.salad_blocks)
        params = [p for p in self.model.parameters() if p.requires_grad]
        if not params:
            msg = f'mode {cfg.mode!r} leaves no trainable parameter'
            raise ConfigError(msg)
        return params

    def _param_groups(self) -> list[dict[str, Any]]:
        """AdamW groups: in 'dad' mode alpha and F_d get their own learning rates.

        alpha scales every depth token, so a step on F_d moves the tokens alpha times less than
        the same step on alpha does; with one learning rate F_d hardly learns while alpha is
        small. Separate rates let F_d learn at a useful speed and keep alpha from running off.
        """
        cfg = self.cfg
        if cfg.mode != 'dad':
            return [{'params': self.trainable}]
        alpha = [self.model.alpha] if self.model.alpha.requires_grad else []
        depth = [p for p in self.model.depth_embed.parameters() if p.requires_grad]
        groups = [{'params': depth, 'lr': cfg.depth_lr or cfg.lr},
                  {'params': alpha, 'lr': cfg.alpha_lr or cfg.lr, 'weight_decay': 0.0}]
        return [g for g in groups if g['params']]

    def _steps_per_epoch(self) -> int:
        cfg = self.cfg
        if cfg.mode == 'salad':
            n = len(self.tuples)
            chunks = [min(cfg.places_per_batch, n - s) for s in range(0, n, cfg.places_per_batch)]
            steps = sum(c >= 2 for c in chunks)
            if steps == 0:
                msg = (f'salad mode needs at least 2 places, found {n}; record more revisits '
                       'or lower --min-positives')
                raise BagDataError(msg)
            return steps
        return math.ceil(len(self.tuples) / cfg.batch_size)

    def _lr_factor(self, step: int) -> float:
        cfg = self.cfg
        warm = cfg.warmup_epochs * self.steps_per_epoch
        factor = min(1.0, (step + 1) / warm) if warm > 0 else 1.0
        epoch = step // self.steps_per_epoch
        return factor * cfg.gamma ** sum(epoch >= m for m in cfg.milestones)

    def _amp_dtype(self) -> torch.dtype | None:
        amp = self.cfg.amp
        if self.device.type != 'cuda' or amp == 'off':
            return None
        if amp == 'auto':
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        return torch.bfloat16 if amp == 'bf16' else torch.float16

    def _wrap(self) -> nn.Module:
        ckpt = self.cfg.grad_checkpointing and self.device.type == 'cuda'
        fwd: nn.Module = _Forward(self.model, ckpt)
        if self.dist.enabled:
            from torch.nn.parallel import DistributedDataParallel

            ids = [self.device.index] if self.device.type == 'cuda' else None
            fwd = DistributedDataParallel(fwd, device_ids=ids)
        return fwd

    def _bar_factory(self) -> Callable[[Any, str], Any] | None:
        if not (self.progress and self.dist.main):
            return None
        return lambda it, desc: tqdm(it, desc=desc, unit='frame', leave=False)

    # ----------------------------------------------------------------------- embedding

    def _autocast(self) -> contextlib.AbstractContextManager[Any]:
        if self.amp_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast('cuda', dtype=self.amp_dtype)

    def _inputs(self, idx: np.ndarray) -> tuple[Tensor, Tensor | None]:
        rgb, depth = self.store.gather(idx)
        rgb_t = torch.from_numpy(rgb).to(self.device)
        depth_t = None
        if self.cfg.mode == 'dad' and depth is not None:
            depth_t = torch.from_numpy(depth).to(self.device)
        return rgb_t, depth_t

    def _embed(self, fn: Callable[[Tensor, Tensor | None], Tensor], what: str) -> np.ndarray:
        """Descriptors of every frame (train and validation), sharded over processes."""
        n = len(self.store)
        mine = distributed.shard(n, self.dist)
        bs = self.cfg.embed_batch_size
        parts = []
        chunks = range(0, len(mine), bs)
        if self.progress and self.dist.main:
            chunks = tqdm(chunks, desc=what, unit='batch', leave=False)
        was_training = self.model.training
        self.model.eval()
        with torch.no_grad():
            for s in chunks:
                rgb, depth = self._inputs(mine[s:s + bs])
                parts.append(fn(rgb, depth).float())
        self.model.train(was_training)
        d = self.model.descriptor_dim
        local = torch.cat(parts) if parts else torch.zeros(0, d, device=self.device)
        return distributed.gather_rows(local, n, self.dist).cpu().numpy()

    def _teacher_cache(self) -> np.ndarray:
        """z_t for every frame, computed once (and kept on disk for resume)."""
        key = cache_key([self.base_fingerprint, self.pre.to_config(),
                         [t.path for t in self.store.traversals], len(self.store),
                         self.cfg.frame_every])
        path = self.run_dir / 'cache' / f'teacher-{key}.npy'
        if path.is_file():
            z = np.load(path)
            if z.shape == (len(self.store), self.model.descriptor_dim):
                return z
        z = self._embed(lambda rgb, _d: self.model.teacher(rgb), 'teacher cache')
        if self.dist.main:
            tmp = path.with_name(f'.{path.stem}.tmp.npy')
            np.save(tmp, z)
            os.replace(tmp, path)
        return z

    def _embed_model(self) -> np.ndarray:
        """Embed every frame with the current model in the mode's retrieval path."""
        if self.cfg.mode == 'dad':
            return self._embed(lambda rgb, d: self.model.student(rgb, d), 'embedding (student)')
        return self._embed(lambda rgb, _d: self.model.teacher(rgb), 'embedding')

    # ----------------------------------------------------------------------- training

    def _train_epoch(self, epoch: int, emb: np.ndarray) -> dict[str, float]:
        cfg = self.cfg
        if cfg.mode == 'salad':
            self.model.train()
            batches = self._salad_batches()
        else:
            self.model.eval()
            batches = self._triplet_batches(emb)
        sums: dict[str, float] = {}
        count = 0
        bar: Iterator[Any] | Any = batches
        if self.progress and self.dist.main:
            bar = tqdm(batches, total=self.steps_per_epoch, desc=f'epoch {epoch + 1}/{cfg.epochs}',
                       unit='step', leave=False)
        for batch in bar:
            parts = self._step(batch)
            self.step += 1
            count += 1
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + v
            if self.progress and self.dist.main:
                bar.set_postfix({k: f'{v:.4f}' for k, v in parts.items() if k != 'lr'})
            if self.step % cfg.log_every == 0:
                self._write_log({'type': 'step', 'epoch': epoch + 1, 'step': self.step, **parts})
        self.model.eval()
        return {k: v / max(count, 1) for k, v in sums.items()}

    def _triplet_batches(self, emb: np.ndarray) -> Iterator[tuple[np.ndarray, ...]]:
        cfg = self.cfg
        t = self.tuples
        negs = hard_negatives(emb, t, cfg.negatives, cfg.negative_pool, self.rng,
                              candidates=self.train_idx)
        pos = np.array([self.rng.choice(t.positives(i)) for i in range(len(t))])
        order = self.rng.permutation(len(t))
        for s in range(0, len(order), cfg.batch_size):
            rows = order[s:s + cfg.batch_size]
            yield t.anchors[rows], pos[rows], negs[rows]

    def _salad_batches(self) -> Iterator[tuple[np.ndarray, ...]]:
        places = make_places(self.tuples)
        cfg = self.cfg
        yield from place_batches(places, cfg.places_per_batch, cfg.views, self.rng)

    def _local(self, n: int) -> slice:
        part = distributed.shard(n, self.dist)
        return slice(int(part[0]), int(part[-1]) + 1) if len(part) else slice(0, 0)

    def _step(self, batch: tuple[np.ndarray, ...]) -> dict[str, float]:
        cfg = self.cfg
        self.optimizer.zero_grad(set_to_none=True)
        if cfg.mode == 'salad':
            frames, labels = batch
            sl = self._local(len(frames))
            frames, labels = frames[sl], labels[sl]
            rgb, _ = self._inputs(frames)
            with self._autocast():
                z = self.forward(rgb)
            pos = torch.from_numpy(self.store.positions[frames]).to(self.device)
            loss, active = wildcross_ms_loss(z.float(), torch.from_numpy(labels).to(self.device),
                                             pos, cfg.negative_radius, cfg.miner_epsilon,
                                             cfg.ms_alpha, cfg.ms_beta, cfg.ms_base)
            parts = {'loss': loss.item(), 'ms_loss': loss.item(), 'mined': active}
        else:
            anchors, pos, negs = batch
            sl = self._local(len(anchors))
            anchors, pos, negs = anchors[sl], pos[sl], negs[sl]
            uniq, inv = np.unique(np.concatenate([anchors, pos, negs.reshape(-1)]),
                                  return_inverse=True)
            rgb, depth = self._inputs(uniq)
            with self._autocast():
                z = self.forward(rgb, depth).float()
            b = len(anchors)
            za = z[inv[:b]]
            zp = z[inv[b:2 * b]]
            zn = z[inv[2 * b:]].reshape(b, negs.shape[1], -1)
            if cfg.mode == 'dad':
                if self.teacher_z is not None and cfg.teacher_cache:
                    zt = torch.from_numpy(self.teacher_z[uniq]).to(self.device)
                else:
                    zt = self.model.teacher_target(rgb).float()
                out = dad_loss(za, zp, zn, z, zt, cfg.margin, cfg.lambda_align, cfg.distance)
                loss = out.total
                parts = {'loss': loss.item(), 'triplet': out.triplet.item(),
                         'alignment': out.alignment.item()}
            else:
                loss = triplet_loss(za, zp, zn, cfg.margin, cfg.distance)
                parts = {'loss': loss.item(), 'triplet': loss.item()}
        self.scaler.scale(loss).backward()
        self.scaler.step(self.optimizer)
        self.scaler.update()
        parts['lr'] = self.optimizer.param_groups[0]['lr']
        self.scheduler.step()
        parts['alpha'] = float(self.model.alpha.detach())
        return parts

    # ----------------------------------------------------------------------- outputs

    def _validate(self, emb: np.ndarray) -> dict[str, float | int | None]:
        if len(self.val_idx) == 0:
            return {}
        s = self.store
        res = inter_sequence(s.positions[self.val_idx], emb[self.val_idx],
                             s.positions[self.train_idx], emb[self.train_idx],
                             Protocol(threshold=self.cfg.val_threshold))
        return {'val_R@1': res.at(1), 'val_R@5': res.at(5), 'val_queries': res.queries}

    def _log_header(self, start_epoch: int) -> None:
        if not self.dist.main:
            return
        s = self.store
        names = [t.name for t in s.traversals]
        n_val = len({int(q) for q in s.sequence[self.val_idx]})
        self._write_log({'type': 'start', 'mode': self.cfg.mode, 'start_epoch': start_epoch,
                         'frames': len(s), 'train_frames': len(self.train_idx),
                         'val_frames': len(self.val_idx), 'anchors': len(self.tuples),
                         'traversals': names, 'val_traversals': names[len(names) - n_val:]
                         if n_val else [], 'steps_per_epoch': self.steps_per_epoch,
                         'base_fingerprint': self.base_fingerprint,
                         'preprocess': self.pre.to_config(), 'device': str(self.device),
                         'world_size': self.dist.world})

    def _log_epoch(self, epoch: int, emb: np.ndarray, means: dict[str, float], train_s: float,
                   epoch_s: float) -> dict[str, Any]:
        if not self.dist.main:
            return {}
        record: dict[str, Any] = {'type': 'epoch', 'epoch': epoch, 'step': self.step, **means}
        record['alpha'] = float(self.model.alpha.detach())
        record['lr'] = self.optimizer.param_groups[0]['lr']
        record.update(self._validate(emb))
        if epoch == 0 and self.teacher_z is not None:
            teacher = self._validate(self.teacher_z)
            record.update({f'teacher_{k}': v for k, v in teacher.items()})
        record['train_s'] = round(train_s, 3)
        record['epoch_s'] = round(epoch_s, 3)
        self._write_log(record)
        return record

    def _write_log(self, record: dict[str, Any]) -> None:
        RunLog(self.run_dir / LOG_NAME, self.dist.main).append(record)

    def _checkpoint_config(self, epoch: int) -> dict[str, Any]:
        return {**self.cfg.to_dict(), 'preprocess': self.pre.to_config(), 'epoch': epoch,
                'steps': self.step}

    def _save(self, epoch: int, val_r1: float | None = None) -> None:
        from dad_ros.model.checkpoint import atomic_save, save_dad, save_rgb_finetune, save_salad

        if not self.dist.main:
            distributed.barrier(self.dist)
            return
        cfg = self.cfg
        target = self.run_dir / CHECKPOINT_NAMES[cfg.mode]
        if cfg.mode == 'dad':
            save_dad(self.model, target, self._checkpoint_config(epoch))
        elif cfg.mode == 'rgb-finetune':
            save_rgb_finetune(self.model, target, self._checkpoint_config(epoch))
        else:
            save_salad(self.model, target)
        if val_r1 is not None and (self.best_val is None or val_r1 > self.best_val):
            # The epoch with the best validation R@1 so far (the first one on ties).
            self.best_val = val_r1
            best = target.with_name(best_name(cfg.mode))
            tmp = best.with_name(f'.{best.name}.tmp')
            shutil.copyfile(target, tmp)
            os.replace(tmp, best)
        state = {
            'format': RESUME_FORMAT,
            'epoch': epoch,
            'step': self.step,
            'trainable': {n: p.detach().cpu().clone() for n, p in self.model.named_parameters()
                          if p.requires_grad},
            'optimizer': self.optimizer.state_dict(),
            'scheduler': self.scheduler.state_dict(),
            'scaler': self.scaler.state_dict(),
            'torch_rng': torch.get_rng_state(),
            'cuda_rng': torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
            'numpy_rng': _jsonable_rng(self.rng),
            'python_rng': json.dumps(random.getstate()),
            'base_fingerprint': self.base_fingerprint,
            'best_val': self.best_val,
            'config': json.loads(json.dumps(cfg.to_dict())),
        }
        atomic_save(state, self.run_dir / RESUME_NAME)
        try:
            plot_curves(self.run_dir / LOG_NAME, self.run_dir / CURVES_NAME)
        finally:
            distributed.barrier(self.dist)

    # ----------------------------------------------------------------------- resume

    def _read_resume(self) -> dict[str, Any]:
        from dad_ros.model.checkpoint import read_file

        path = self.run_dir / RESUME_NAME
        if not path.is_file():
            msg = f'{self.run_dir} has no {RESUME_NAME}: not a training run, or no epoch finished'
            raise CheckpointError(msg)
        state = read_file(path)
        if not isinstance(state, dict) or state.get('format') != RESUME_FORMAT:
            msg = f'{path} is not a dad_ros resume file'
            raise CheckpointError(msg)
        saved = TrainConfig.from_mapping(state['config'], str(path))
        changed = [k for k, v in self.cfg.to_dict().items()
                   if v != saved.to_dict()[k] and k not in RESUMABLE_CHANGES]
        if changed:
            msg = (f'cannot change {", ".join(changed)} when resuming {self.run_dir}; only '
                   f'{", ".join(RESUMABLE_CHANGES)} may differ')
            raise ConfigError(msg)
        return state

    def _restore(self, state: dict[str, Any]) -> tuple[int, int]:
        names = dict(self.model.named_parameters())
        with torch.no_grad():
            for n, v in state['trainable'].items():
                if n not in names or names[n].shape != v.shape:
                    msg = f'resume file does not match the model (parameter {n})'
                    raise CheckpointError(msg)
                names[n].copy_(v.to(self.device))
        self.optimizer.load_state_dict(state['optimizer'])
        self.scheduler.load_state_dict(state['scheduler'])
        self.scaler.load_state_dict(state['scaler'])
        torch.set_rng_state(state['torch_rng'])
        if torch.cuda.is_available() and state['cuda_rng']:
            torch.cuda.set_rng_state_all(state['cuda_rng'])
        self.rng.bit_generator.state = _rng_from_json(state['numpy_rng'])
        random.setstate(_tuples(json.loads(state['python_rng'])))
        epoch, step = int(state['epoch']), int(state['step'])
        self.best_val = state.get('best_val')
        if self.dist.main:
            RunLog(self.run_dir / LOG_NAME).truncate(step, epoch)
            self.cfg.write_yaml(self.run_dir / CONFIG_NAME)
        return epoch, step


def _jsonable_rng(rng: np.random.Generator) -> str:
    """Numpy generator state as JSON text (big integers survive; weights_only can load it)."""
    return json.dumps(rng.bit_generator.state)


def _rng_from_json(text: str) -> dict[str, Any]:
    return json.loads(text)


def _tuples(obj: Any) -> Any:
    """JSON lists back to the nested tuples `random.setstate` wants."""
    if isinstance(obj, list):
        return tuple(_tuples(o) for o in obj)
    return obj


def best_name(mode: str) -> str:
    """File name of the best-validation copy of a mode's checkpoint (e.g. dad_best.pt)."""
    stem, _, suffix = CHECKPOINT_NAMES[mode].partition('.')
    return f'{stem}_best.{suffix}'


def train(config: TrainConfig, run_dir: str | Path, resume: bool = False,
          progress: bool = True) -> Path:
    """Run (or resume) training; returns the path of the mode's checkpoint."""
    return Trainer(config, run_dir, resume, progress).run()
