"""resume.pt: what `--resume` needs to continue with exactly the weights of an unbroken run.

The file holds the trained parameters (not the frozen base: its fingerprint is checked
instead), the optimiser, scheduler and grad-scaler states and every RNG state. Generator states
are stored as JSON text, so `torch.load(weights_only=True)` reads the file.
"""

from __future__ import annotations

import json
import random
from typing import TypedDict, cast

import torch
from torch import Tensor

from dad_ros.errors import CheckpointError, ConfigError
from dad_ros.model.checkpoint import atomic_save, read_file
from dad_ros.train.config import TrainConfig
from dad_ros.train.rundir import RunDir
from dad_ros.train.state import TrainState
from dad_ros.util.jsontypes import JsonDict

RESUME_FORMAT = 'dad_ros.resume/1'
#: Options a resumed run may change (they do not alter the maths).
RESUMABLE_CHANGES = ('epochs', 'device', 'threads', 'log_every', 'embed_batch_size',
                     'cache_dir')


class _ResumeOptional(TypedDict, total=False):
    best_val: float | None
    #: Absent in files written before the precision option existed.
    precision: str


class ResumeFile(_ResumeOptional):
    """What resume.pt holds (`write_resume` writes it, `read_resume` checks its format)."""

    format: str
    epoch: int
    step: int
    trainable: dict[str, Tensor]
    optimizer: dict[str, object]
    scheduler: dict[str, object]
    scaler: dict[str, object]
    torch_rng: Tensor
    cuda_rng: list[Tensor]
    numpy_rng: str
    python_rng: str
    base_fingerprint: str | None
    config: JsonDict


def write_resume(state: TrainState, epoch: int) -> None:
    """Save the state after `epoch` epochs to the run's resume.pt (atomically)."""
    payload = {
        'format': RESUME_FORMAT,
        'epoch': epoch,
        'step': state.step,
        'trainable': {n: p.detach().cpu().clone() for n, p in state.model.named_parameters()
                      if p.requires_grad},
        'optimizer': state.optimizer.state_dict(),
        'scheduler': state.scheduler.state_dict(),
        'scaler': state.scaler.state_dict(),
        'torch_rng': torch.get_rng_state(),
        'cuda_rng': torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        'numpy_rng': json.dumps(state.rng.bit_generator.state),
        'python_rng': json.dumps(random.getstate()),
        'base_fingerprint': state.base_fingerprint,
        'best_val': state.best_val,
        'precision': state.precision.name,
        'config': json.loads(json.dumps(state.cfg.to_dict())),
    }
    atomic_save(payload, state.run.resume)


def read_resume(run: RunDir, cfg: TrainConfig) -> ResumeFile:
    """Load a run's resume.pt and check that `cfg` changes only resumable options.

    Raises:
        CheckpointError: no resume file, or not one of ours.
        ConfigError: an option that changes the maths differs from the saved run's.

    """
    if not run.resume.is_file():
        msg = f'{run.root} has no {run.resume.name}: not a training run, or no epoch finished'
        raise CheckpointError(msg)
    saved = read_file(run.resume)
    if not isinstance(saved, dict) or saved.get('format') != RESUME_FORMAT:
        msg = f'{run.resume} is not a dad_ros resume file'
        raise CheckpointError(msg)
    before = TrainConfig.from_mapping(saved['config'], str(run.resume)).to_dict()
    changed = [k for k, v in cfg.to_dict().items()
               if v != before[k] and k not in RESUMABLE_CHANGES]
    if changed:
        msg = (f'cannot change {", ".join(changed)} when resuming {run.root}; only '
               f'{", ".join(RESUMABLE_CHANGES)} may differ')
        raise ConfigError(msg)
    # Its format names a file `write_resume` wrote: the entries are the ones it stores.
    return cast('ResumeFile', saved)


def restore(state: TrainState, saved: ResumeFile) -> int:
    """Put the saved weights, optimiser and RNG states into `state`; returns the epoch done.

    Raises:
        CheckpointError: a saved parameter the model lacks or holds in another shape.
        ConfigError: this run resolves another precision than the saved one computed in.

    """
    check_precision(state, saved)
    names = dict(state.model.named_parameters())
    with torch.no_grad():
        for n, v in saved['trainable'].items():
            if n not in names or names[n].shape != v.shape:
                msg = f'resume file does not match the model (parameter {n})'
                raise CheckpointError(msg)
            names[n].copy_(v.to(state.device))
    state.optimizer.load_state_dict(saved['optimizer'])
    state.scheduler.load_state_dict(saved['scheduler'])
    state.scaler.load_state_dict(saved['scaler'])
    torch.set_rng_state(saved['torch_rng'])
    if torch.cuda.is_available() and saved['cuda_rng']:
        torch.cuda.set_rng_state_all(saved['cuda_rng'])
    state.rng.bit_generator.state = json.loads(saved['numpy_rng'])
    random.setstate(_python_rng(saved['python_rng']))
    state.step = int(saved['step'])
    state.best_val = saved.get('best_val')
    return int(saved['epoch'])


def check_precision(state: TrainState, saved: ResumeFile) -> None:
    """Refuse a resume whose steps would compute in another number format than the saved run.

    The option alone cannot tell: `auto` (and the deprecated `amp: auto` of older files) may
    resolve differently on another device, and before `precision` existed `amp` never applied
    on a CPU, so a resume file without the record computed in fp32 there.
    """
    was = saved.get('precision')
    if was is None and state.device.type == 'cpu':
        was = 'fp32'
    now = state.precision.name
    if was is not None and was != now:
        msg = (f'the run being resumed computed in {was} and this resume resolves {now} '
               f'({state.precision.reason}); pass --precision {was}')
        raise ConfigError(msg)


def _python_rng(text: str) -> tuple[object, ...]:
    """`random.getstate()` back from its JSON text."""
    state = _tuples(json.loads(text))
    if not isinstance(state, tuple):
        msg = 'resume file has a malformed python_rng entry'
        raise CheckpointError(msg)
    return state


def _tuples(obj: object) -> object:
    """JSON lists back to the nested tuples `random.setstate` wants."""
    if isinstance(obj, list):
        return tuple(_tuples(o) for o in obj)
    return obj

