import os
import threading
from pathlib import Path

import pytest

from dad_ros.errors import ConfigError
from dad_ros.util import atomic_path, atomic_write, resolve_device


def test_atomic_write_replaces_whole_file_and_leaves_no_temporaries(tmp_path: Path) -> None:
    target = tmp_path / 'sub' / 'x.json'
    atomic_write(target, 'old')
    atomic_write(target, b'new')
    assert target.read_bytes() == b'new'
    assert sorted(p.name for p in target.parent.iterdir()) == ['x.json']


def test_failed_write_keeps_the_old_file(tmp_path: Path) -> None:
    target = tmp_path / 'x.bin'
    atomic_write(target, b'kept')
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_bytes(b'half')
        raise RuntimeError('writer died')
    assert target.read_bytes() == b'kept'
    assert [p.name for p in tmp_path.iterdir()] == ['x.bin']


def test_concurrent_writers_never_share_a_temporary(tmp_path: Path) -> None:
    target = tmp_path / 'x.txt'
    seen: list[Path] = []
    barrier = threading.Barrier(4)

    def write(i: int) -> None:
        with atomic_path(target) as tmp:
            seen.append(tmp)
            barrier.wait()
            tmp.write_text(str(i) * 1000)

    threads = [threading.Thread(target=write, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(set(seen)) == 4
    text = target.read_text()
    assert text in {str(i) * 1000 for i in range(4)}
    assert str(os.getpid()) in seen[0].name


def test_resolve_device(monkeypatch) -> None:
    import torch

    assert resolve_device('cpu') == torch.device('cpu')
    monkeypatch.setattr(torch.cuda, 'is_available', lambda: False)
    assert resolve_device('auto') == torch.device('cpu')
    with pytest.raises(ConfigError, match='no CUDA GPU'):
        resolve_device('cuda:0')
    monkeypatch.setattr(torch.cuda, 'is_available', lambda: True)
    monkeypatch.setattr(torch.cuda, 'device_count', lambda: 2)
    assert resolve_device('auto') == torch.device('cuda')
    assert resolve_device('cuda:1') == torch.device('cuda', 1)
    with pytest.raises(ConfigError, match='has 2 CUDA device'):
        resolve_device('cuda:2')
    for bad in ('tpu', 'cuda:', 'cuda:x', 'cuda:-1', 'CPU'):
        with pytest.raises(ConfigError, match='cpu, cuda, cuda:N or auto'):
            resolve_device(bad)


def test_device_choice_lists_take_any_gpu_index() -> None:
    import argparse

    from dad_ros.pipeline.node_config import NodeConfig, parameter_table
    from dad_ros.util.device import CHOICES

    assert list(CHOICES) == ['cpu', 'cuda', 'cuda:N', 'auto']
    parser = argparse.ArgumentParser()
    parser.add_argument('--device', choices=CHOICES)
    assert parser.parse_args(['--device', 'cuda:1']).device == 'cuda:1'
    spec = next(s for s in parameter_table(NodeConfig) if s.name == 'device')
    assert spec.check('cuda:3') == 'cuda:3' and spec.check('auto') == 'auto'
    for bad in ('cuda:N', 'gpu', 'cuda:1x'):
        with pytest.raises(ConfigError, match='is not one of cpu, cuda, cuda:N, auto'):
            spec.check(bad)


def test_writers_that_choose_the_format_by_extension(tmp_path: Path) -> None:
    import numpy as np

    target = tmp_path / 'a.npy'
    with atomic_path(target) as tmp:
        np.save(tmp, np.arange(3))
    assert np.load(target).tolist() == [0, 1, 2]
    assert [p.name for p in tmp_path.iterdir()] == ['a.npy']


def test_stamp_fields_split_and_join_exactly() -> None:
    from types import SimpleNamespace

    from dad_ros.util.stamps import header_stamp_ns, split_stamp, stamp_to_ns

    for seconds in (0.0, 1e-9, 1_700_000_000.123456789, 2_000_000_000.999999999):
        sec, nanosec = split_stamp(seconds)
        assert 0 <= nanosec < 1_000_000_000
        assert abs(stamp_to_ns(SimpleNamespace(sec=sec, nanosec=nanosec)) - seconds * 1e9) <= \
            max(1.0, seconds * 1e9 * 2 ** -52)
    assert stamp_to_ns(SimpleNamespace(sec=2, nsec=5)) == 2_000_000_005  # ROS 1 field name
    assert header_stamp_ns(SimpleNamespace()) is None


def test_save_figure_is_atomic_releases_the_figure_and_leaves_the_backend(tmp_path) -> None:
    import subprocess
    import sys
    import textwrap

    from dad_ros.util.figures import new_figure, save_figure

    fig = new_figure(figsize=(2, 2))
    fig.subplots().plot([0, 1], [1, 0])
    target = save_figure(fig, tmp_path / 'plot.png', dpi=40)
    assert target.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n' and not fig.axes  # released
    good = target.read_bytes()
    broken = new_figure()
    broken.subplots().set_title(r'$\notacommand{$')  # mathtext fails only when drawn
    with pytest.raises(ValueError):
        save_figure(broken, target)
    assert target.read_bytes() == good and [p.name for p in tmp_path.iterdir()] == ['plot.png']
    assert not broken.axes
    # The eval plots neither import pyplot nor switch the caller's backend.
    code = textwrap.dedent(f"""
        import sys, matplotlib
        matplotlib.use('svg')
        from dad_ros.eval.loops.scoring import plot_pr_curves
        plot_pr_curves([], {str(tmp_path / 'pr.png')!r})
        assert matplotlib.get_backend() == 'svg', matplotlib.get_backend()
        assert 'matplotlib.pyplot' not in sys.modules
    """)
    subprocess.run([sys.executable, '-c', code], check=True)
    assert (tmp_path / 'pr.png').stat().st_size > 0


def test_json_lines_name_the_file_and_line(tmp_path) -> None:
    from dad_ros.errors import DadRosError
    from dad_ros.util.jsonl import JsonLineError, parse_json_object, read_jsonl

    path = tmp_path / 'rows.jsonl'
    path.write_text('{"a": 1}\n\n  \n{"b": "\u00e9"}\n', encoding='utf-8')
    assert read_jsonl(path) == [{'a': 1}, {'b': '\u00e9'}]
    path.write_text('{"a": 1}\n{"a":\n', encoding='utf-8')
    with pytest.raises(JsonLineError, match=r'rows\.jsonl:2: not a JSON line \(Expecting value '
                       r'at column 6\)'):
        read_jsonl(path)
    path.write_text('[1]\n', encoding='utf-8')
    with pytest.raises(JsonLineError, match=r'rows\.jsonl:1: expected a JSON object per line, '
                       'got list'):
        read_jsonl(path)
    path.write_bytes(b'{"a": "\xff"}\n')
    with pytest.raises(DadRosError, match=r'cannot read .*rows\.jsonl'):
        read_jsonl(path)
    with pytest.raises(JsonLineError, match='got int'):
        parse_json_object('3')
