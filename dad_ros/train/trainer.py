"""The training loop: epochs of the mode's steps, validation, checkpoints, logs and resume.

What trains, with which loss and forward, and which checkpoint is written belongs to the mode
(`dad_ros.train.modes`); the run's parts are built by `dad_ros.train.state.build_state`. This
module only runs them.

Every epoch writes the mode's checkpoint, `resume.pt` (weights being trained, optimiser,
scheduler and every RNG state) and `log.jsonl` lines atomically, so `--resume` continues with
exactly the weights an uninterrupted run would have.
"""

from __future__ import annotations

import shutil
import sys
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray
from tqdm import tqdm

from dad_ros.depth.settings import RECORD_KEY
from dad_ros.eval.retrieval.wildcross import Protocol, inter_sequence
from dad_ros.train import distributed
from dad_ros.train.config import TrainConfig
from dad_ros.train.curves import plot_curves
from dad_ros.train.modes import Batch
from dad_ros.train.resume import read_resume, restore, write_resume
from dad_ros.train.rundir import RunDir, RunLog
from dad_ros.train.state import TrainState, build_state
from dad_ros.util import atomic_path
from dad_ros.util.jsontypes import JsonObject


class Trainer:
    """One training run in `run_dir` (created, or continued with `resume=True`)."""

    def __init__(self, config: TrainConfig, run_dir: str | Path, resume: bool = False,
                 progress: bool = True) -> None:
        self.cfg = config
        self.run_dir = RunDir(Path(run_dir))
        self.resume = resume
        self.progress = progress
        self.cfg.validate()

    def run(self) -> Path:
        """Train and return the checkpoint path; every input problem raises before step 1."""
        dist, device = distributed.init(self.cfg.device)
        try:
            return self._run(dist, device)
        finally:
            distributed.shutdown(dist)

    def _run(self, dist: distributed.Dist, device: torch.device) -> Path:
        cfg, run = self.cfg, self.run_dir
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        saved = read_resume(run, cfg) if self.resume else None
        run.root.mkdir(parents=True, exist_ok=True)
        state = build_state(cfg, run, dist, device, self.progress,
                            None if saved is None else saved['base_fingerprint'])
        self.log = RunLog(run.log, enabled=dist.main)
        start_epoch = 0
        if saved is not None:
            start_epoch = restore(state, saved)
            self.log.truncate(state.step, start_epoch)
        else:
            self.log.start()
        if dist.main:
            cfg.write_yaml(run.config)
        self._log_header(state, start_epoch)
        emb = state.retrieval_descriptors()
        if saved is None:
            self._log_epoch(state, 0, emb, {}, 0.0, 0.0)
        for epoch in range(start_epoch, cfg.epochs):
            t0 = time.perf_counter()
            means = self._train_epoch(state, epoch, emb)
            train_s = time.perf_counter() - t0
            emb = state.retrieval_descriptors()
            val_r1 = self._log_epoch(state, epoch + 1, emb, means, train_s,
                                     time.perf_counter() - t0)
            self._save(state, epoch + 1, val_r1)
        distributed.barrier(dist)
        return run.root / state.mode.checkpoint_name

    # ----------------------------------------------------------------------- training

    def _train_epoch(self, state: TrainState, epoch: int, emb: NDArray[np.float32]
                     ) -> dict[str, float]:
        cfg, main = state.cfg, state.dist.main
        state.model.train(state.mode.train_dropout)
        batches: Iterable[Batch] = state.mode.batches(state, emb)
        bar = None
        if self.progress and main:
            batches = bar = tqdm(batches, total=state.steps_per_epoch,
                                 desc=f'epoch {epoch + 1}/{cfg.epochs}', unit='step',
                                 leave=False)
        sums: dict[str, float] = {}
        count = 0
        for batch in batches:
            parts = self._step(state, batch)
            state.step += 1
            count += 1
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + v
            if bar is not None:
                bar.set_postfix({k: f'{v:.4f}' for k, v in parts.items() if k != 'lr'})
            if state.step % cfg.log_every == 0:
                self.log.append({'type': 'step', 'epoch': epoch + 1, 'step': state.step,
                                 **parts})
        state.model.eval()
        return {k: v / max(count, 1) for k, v in sums.items()}

    def _step(self, state: TrainState, batch: Batch) -> dict[str, float]:
        state.optimizer.zero_grad(set_to_none=True)
        loss, parts = state.mode.loss(state, batch)
        state.scaler.scale(loss).backward()
        state.scaler.step(state.optimizer)
        state.scaler.update()
        parts['lr'] = state.optimizer.param_groups[0]['lr']
        state.scheduler.step()
        parts['alpha'] = float(state.model.alpha.detach())
        return parts

    # ----------------------------------------------------------------------- outputs

    def _validate(self, state: TrainState, emb: NDArray[np.float32]
                  ) -> dict[str, float | int | None]:
        if len(state.val_idx) == 0:
            return {}
        s, val, train = state.store, state.val_idx, state.train_idx
        res = inter_sequence(s.positions[val], emb[val], s.positions[train], emb[train],
                             Protocol(threshold=state.cfg.val_threshold))
        return {'val_R@1': res.at(1), 'val_R@5': res.at(5), 'val_queries': res.queries}

    def _log_header(self, state: TrainState, start_epoch: int) -> None:
        if state.dist.main:  # once every input was accepted
            print(f'dad_ros train: precision {state.precision.name} on {state.device} '
                  f'({state.precision.reason})', file=sys.stderr)
        s = state.store
        names = [t.name for t in s.traversals]
        n_val = len({int(q) for q in s.sequence[state.val_idx]})
        self.log.append({'type': 'start', 'mode': state.cfg.mode, 'start_epoch': start_epoch,
                         'frames': len(s), 'train_frames': len(state.train_idx),
                         'val_frames': len(state.val_idx), 'anchors': len(state.tuples),
                         'traversals': names, 'val_traversals': names[len(names) - n_val:]
                         if n_val else [], 'steps_per_epoch': state.steps_per_epoch,
                         'base_fingerprint': state.base_fingerprint,
                         'preprocess': state.pre.to_config(), 'device': str(state.device),
                         'precision': state.precision.name,
                         'precision_reason': state.precision.reason,
                         'world_size': state.dist.world, RECORD_KEY: state.depth_record})

    def _log_epoch(self, state: TrainState, epoch: int, emb: NDArray[np.float32],
                   means: dict[str, float], train_s: float, epoch_s: float) -> float | None:
        """Log the epoch's record (main process only); returns its validation R@1, if any."""
        if not state.dist.main:
            return None
        val = self._validate(state, emb)
        record: JsonObject = {'type': 'epoch', 'epoch': epoch, 'step': state.step, **means}
        record['alpha'] = float(state.model.alpha.detach())
        record['lr'] = state.optimizer.param_groups[0]['lr']
        record.update(val)
        if epoch == 0 and state.teacher_z is not None:
            teacher = self._validate(state, state.teacher_z.numpy())
            record.update({f'teacher_{k}': v for k, v in teacher.items()})
        record['train_s'] = round(train_s, 3)
        record['epoch_s'] = round(epoch_s, 3)
        self.log.append(record)
        return val.get('val_R@1')

    def _save(self, state: TrainState, epoch: int, val_r1: float | None = None) -> None:
        if not state.dist.main:
            distributed.barrier(state.dist)
            return
        mode, root = state.mode, state.run.root
        target = root / mode.checkpoint_name
        config = {**state.cfg.to_dict(), 'preprocess': state.pre.to_config(), 'epoch': epoch,
                  'steps': state.step}
        if state.depth_record is not None:
            config[RECORD_KEY] = state.depth_record  # read by the node, embed and eval
        mode.save(state.model, target, config)
        if val_r1 is not None and (state.best_val is None or val_r1 > state.best_val):
            # The epoch with the best validation R@1 so far (the first one on ties).
            state.best_val = val_r1
            with atomic_path(root / mode.best_name) as tmp:
                shutil.copyfile(target, tmp)
        write_resume(state, epoch)
        try:
            plot_curves(state.run.log, state.run.curves)
        finally:
            distributed.barrier(state.dist)


def train(config: TrainConfig, run_dir: str | Path, resume: bool = False,
          progress: bool = True) -> Path:
    """Run (or resume) training; returns the path of the mode's checkpoint."""
    return Trainer(config, run_dir, resume, progress).run()
