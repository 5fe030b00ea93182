"""A run directory's layout and its log: where each output of `dad_ros train` lives.

The trainer writes these files, the curve figure and `--resume` read them; keeping the names and
the log format here lets each of them depend on this module instead of on one another.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from dad_ros.util import atomic_write
from dad_ros.util.jsonl import JsonLineError, parse_json_object, read_text_lines
from dad_ros.util.jsontypes import JsonDict, JsonObject, as_float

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


def read_log(path: str | Path) -> list[JsonDict]:
    """Return the records of a run's log.jsonl, without a torn last line.

    `RunLog` fsyncs every record, so a crash (or a copy taken while a run writes) can leave
    only the last line incomplete; that line is dropped, as `RunLog.truncate` drops it on
    resume. A bad line anywhere else is damage the log cannot explain, and is refused.

    Raises:
        JsonLineError: the file is missing or unreadable, or a line before the last is not
            a JSON object (`PATH:LINE: why`).

    """
    lines = read_text_lines(path, 'training log')
    last = max((i for i, line in enumerate(lines) if line.strip()), default=-1)
    records = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            records.append(parse_json_object(line))
        except JsonLineError as err:
            if i == last:
                break  # torn by an interrupted write
            raise JsonLineError(f'{path}:{i + 1}: {err}') from None
    return records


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

    def append(self, record: JsonObject) -> None:
        """Add one record as a JSON line."""
        if not self.enabled:
            return
        with open(self.path, 'a', encoding='utf-8') as fh:
            fh.write(json.dumps(record) + '\n')
            fh.flush()
            os.fsync(fh.fileno())

    def truncate(self, step: int, epoch: int) -> None:
        """Drop lines written after the checkpoint being resumed (an interrupted epoch)."""
        if not self.enabled or not self.path.is_file():
            return
        keep = []
        for line in read_text_lines(self.path, 'training log'):
            try:
                rec = parse_json_object(line)
            except JsonLineError:
                continue
            where = f'{self.path}: a {rec.get("type")} record'
            if rec.get('type') == 'step' and as_float(rec.get('step', 0), where) > step:
                continue
            if rec.get('type') == 'epoch' and as_float(rec.get('epoch', 0), where) > epoch:
                continue
            keep.append(line)
        atomic_write(self.path, ''.join(k + '\n' for k in keep))
