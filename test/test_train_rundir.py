"""The run log: records survive a torn last line, damage elsewhere is named, resume trims."""

from __future__ import annotations

from pathlib import Path

import pytest

from dad_ros.train.rundir import RunLog, read_log
from dad_ros.util.jsonl import JsonLineError


def _log(tmp_path: Path) -> RunLog:
    log = RunLog(tmp_path / 'log.jsonl')
    log.start()
    log.append({'type': 'start'})
    for step in (1, 2):
        log.append({'type': 'step', 'step': step, 'loss': 0.5 / step, 'alpha': 0.01 * step})
    log.append({'type': 'epoch', 'epoch': 1, 'step': 2})
    return log


def test_a_torn_last_line_is_dropped(tmp_path: Path) -> None:
    log = _log(tmp_path)
    whole = read_log(log.path)
    assert [r['type'] for r in whole] == ['start', 'step', 'step', 'epoch']
    with open(log.path, 'a', encoding='utf-8') as fh:
        fh.write('{"type": "step", "step": 3, "lo')  # the write a crash interrupted
    assert read_log(log.path) == whole


def test_a_bad_line_before_the_last_is_refused_with_file_and_line(tmp_path: Path) -> None:
    log = _log(tmp_path)
    lines = log.path.read_text().splitlines()
    lines[1] = lines[1][:10]
    log.path.write_text('\n'.join(lines) + '\n')
    with pytest.raises(JsonLineError, match=r'log\.jsonl:2: not a JSON line'):
        read_log(log.path)
    with pytest.raises(JsonLineError, match='cannot read training log'):
        read_log(tmp_path / 'missing.jsonl')


def test_truncate_keeps_what_the_resumed_checkpoint_saw(tmp_path: Path) -> None:
    log = _log(tmp_path)
    log.append({'type': 'step', 'step': 3, 'loss': 0.1})
    with open(log.path, 'a', encoding='utf-8') as fh:
        fh.write('[1, 2]\n{"torn": ')
    log.truncate(step=2, epoch=1)
    assert [r.get('step') for r in read_log(log.path)] == [None, 1, 2, 2]
    log.append({'type': 'step', 'step': 3, 'loss': 0.2})
    assert read_log(log.path)[-1] == {'type': 'step', 'step': 3, 'loss': 0.2}


def test_curves_are_drawn_from_a_log_with_a_torn_line(tmp_path: Path) -> None:
    from PIL import Image

    from dad_ros.train.curves import plot_curves

    log = _log(tmp_path)
    log.append({'type': 'epoch', 'epoch': 2, 'step': 2, 'val_R@1': 50.0, 'val_R@5': 75.0})
    with open(log.path, 'a', encoding='utf-8') as fh:
        fh.write('{"type": "st')
    out = plot_curves(log.path, tmp_path / 'curves.png')
    with Image.open(out) as image:
        assert image.size == (1400, 380)
    assert [p.name for p in tmp_path.iterdir() if p.suffix == '.png'] == ['curves.png']
