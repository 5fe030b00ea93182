"""A run directory's layout and its log: where each output of `dad_ros train` lives.

The trainer writes these files, the curve figure and `--resume` read them; keeping the names and
the log format here lets each of them depend on this module instead of on one another.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dad_ros.util import atomic_write

CONFIG_NAME = 'config.yaml'
LOG_NAME = 'log.jsonl'
RESUME_NAME = 'resume.pt'
CURVES_NAME = 'curves.png'
CACHE_NAME = 'cache'


@dataclass(frozen=True)
class RunDir:
    """The files of one training run."""

    root: Path

    @property
    def config(self) -> Path:
        """The resolved TrainConfig as YAML (what `--resume` reads back)."""
        return self.root / CONFIG_NAME

    @property
    def log(self) -> Path:
        """One JSON record per line: the run's start, steps and epochs."""
        return self.root / LOG_NAME

    @property
    def resume(self) -> Path:
        """Everything `--resume` needs to continue exactly (weights, optimiser, RNG states)."""
        return self.root / RESUME_NAME

    @property
    def curves(self) -> Path:
        """The training-curve figure."""
        return self.root / CURVES_NAME

    @property
    def cache(self) -> Path:
        """Preprocessed frames and the teacher's descriptors, reused on resume."""
        return self.root / CACHE_NAME


def read_log(path: str | Path) -> list[dict[str, Any]]:
    """Return the records of a run's log.jsonl."""
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


class RunLog:
    """Appends records to log.jsonl, each flushed and fsynced so a crash loses at most one line.

    Only the main process of a distributed run writes (`enabled`); the others' calls do
    nothing, so callers need not check their rank.
    """

    def __init__(self, path: Path, enabled: bool = True) -> None:
        self.path = path
        self.enabled = enabled

    def start(self) -> None:
        """Begin an empty log (a new run)."""
        if self.enabled:
            atomic_write(self.path, '')

    def append(self, record: dict[str, Any]) -> None:
        """Add one record as a JSON line."""
        if not self.enabled:
            return
        with open(self.path, 'a') as fh:
            fh.write(json.dumps(record) + '\n')
            fh.flush()
            os.fsync(fh.fileno())

    def truncate(self, step: int, epoch: int) -> None:
        """Drop lines written after the checkpoint being resumed (an interrupted epoch)."""
        if not self.enabled or not self.path.is_file():
            return
        keep = []
        for line in self.path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if rec.get('type') == 'step' and rec.get('step', 0) > step:
                continue
            if rec.get('type') == 'epoch' and rec.get('epoch', 0) > epoch:
                continue
            keep.append(line)
        atomic_write(self.path, ''.join(k + '\n' for k in keep))
