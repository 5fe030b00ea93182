"""vpr_node as a process: one-line start-up errors, kill -9 / SIGTERM keep the map."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from node_support import (
    IMAGE_SIZE,
    new_domain_id,
    revisit_frames,
    ros_env,
    tiny_checkpoints,
    write_bag,
)

pytestmark = pytest.mark.ros


@pytest.fixture(scope='module')
def checkpoints(tmp_path_factory):
    return tiny_checkpoints(tmp_path_factory.mktemp('ckpt'))


def _params(checkpoints, tmp_path: Path, **extra) -> Path:
    base, dad = checkpoints
    values = dict(rgb_topic='/camera/color/image_raw', depth_topic='/camera/depth/image_raw',
                  base_checkpoint=str(base), dad_checkpoint=str(dad),
                  map_path=str(tmp_path / 'map'), device='cpu', image_size=IMAGE_SIZE,
                  keyframe_min_interval_s=0.0, buffer_size=50, num_threads=1,
                  min_score=0.997, exclude_recent_s=2.5,
                  # the player publishes reliably: a reliable subscription gets every frame,
                  # where best effort may drop a large image on a loaded machine
                  qos_reliability='reliable', qos_depth=50)
    values.update(extra)
    lines = ['vpr_node:', '  ros__parameters:']
    for key, value in values.items():
        text = ('true' if value else 'false') if isinstance(value, bool) else (
            f"'{value}'" if isinstance(value, str) else repr(value))
        lines.append(f'    {key}: {text}')
    path = tmp_path / 'params.yaml'
    path.write_text('\n'.join(lines) + '\n')
    return path


class _Output:
    """A child's output, read line by line on a thread.

    `select` on the pipe plus a buffered `readline` misses lines that arrive in one chunk (the
    second stays in Python's buffer while select sees an empty pipe), e.g. a start-up warning
    printed just before the 'ready:' line.
    """

    def __init__(self, stream) -> None:
        self.lines: list[str] = []
        self.seen = 0
        self.done = False
        self.cond = threading.Condition()
        self.thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self.thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            with self.cond:
                self.lines.append(line)
                self.cond.notify_all()
        with self.cond:
            self.done = True
            self.cond.notify_all()


def _start(params: Path, domain: int, *extra: str) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, '-m', 'dad_ros.ros.vpr_node', '--ros-args', '--params-file',
         str(params), *extra],
        env=ros_env(domain), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    proc.output = _Output(proc.stdout)  # type: ignore[attr-defined]
    return proc


def _wait_line(proc: subprocess.Popen, needle: str, timeout: float = 60.0) -> list[str]:
    """Wait until a new output line contains `needle`; returns the new lines up to it."""
    out: _Output = proc.output  # type: ignore[attr-defined]
    deadline = time.monotonic() + timeout
    with out.cond:
        while True:
            for i in range(out.seen, len(out.lines)):
                if needle in out.lines[i]:
                    lines, out.seen = out.lines[out.seen:i + 1], i + 1
                    return lines
            left = deadline - time.monotonic()
            if out.done or left <= 0:
                break
            out.cond.wait(min(left, 0.5))
        text = ''.join(out.lines)
    raise AssertionError(f'no {needle!r} in output:\n' + text)


def _finish(proc: subprocess.Popen, timeout: float = 30.0) -> str:
    """Wait for the child to exit; its whole output."""
    proc.wait(timeout=timeout)
    out: _Output = proc.output  # type: ignore[attr-defined]
    out.thread.join(timeout=timeout)
    return ''.join(out.lines)


def _play(bag: Path, domain: int) -> None:
    result = subprocess.run([sys.executable, '-m', 'dad_ros', 'play', '--bag', str(bag),
                             '--rate', '4', '--wait-subscribers', '15', '--delay', '0.5',
                             '--no-progress'], env=ros_env(domain), capture_output=True,
                            text=True, timeout=120, check=False)
    assert result.returncode == 0, result.stderr


def _map_size(path: Path) -> int:
    from dad_ros.mapping import DescriptorMap

    with DescriptorMap.open_readonly(path) as m:
        return len(m)


def _with_camera(frames: list) -> list:
    """The frames with intrinsics, so their bag carries CameraInfo and features are stored."""
    import dataclasses

    from dad_ros.data import Intrinsics

    h, w = frames[0].rgb.shape[:2]
    camera = Intrinsics(100.0, 100.0, (w - 1) / 2, (h - 1) / 2, w, h)
    return [dataclasses.replace(f, intrinsics=camera) for f in frames]


def _feature_keyframes(path: Path) -> int:
    """Keyframes of the map whose stored features decode."""
    from dad_ros.mapping import DescriptorMap
    from dad_ros.verify import Features

    with DescriptorMap.open_readonly(path) as m:
        blobs = [m.attachment(i, 'features') for i in m.ids()]
    return sum(b is not None and Features.from_bytes(b) is not None for b in blobs)


def test_kill_9_then_restart_keeps_every_keyframe(checkpoints, tmp_path) -> None:
    domain = new_domain_id()
    params = _params(checkpoints, tmp_path)
    frames = _with_camera(revisit_frames(n_new=5, n_revisit=0, period=1.0))
    bag = write_bag(tmp_path / 'bag', frames)
    proc = _start(params, domain, '--log-level', 'vpr_node:=debug')
    try:
        _wait_line(proc, 'ready:')
        _play(bag, domain)
        # let the worker finish the last keyframes (a loaded machine may need a while)
        deadline = time.monotonic() + 20.0
        while _map_size(tmp_path / 'map') < 5 and time.monotonic() < deadline:
            time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert _map_size(tmp_path / 'map') == 5
    # each keyframe's features were written in its own transaction: they survived with it
    assert _feature_keyframes(tmp_path / 'map') == 5
    # Restart: the map is reopened and extended by one more keyframe (whether that revisit is
    # recognised is test_node_ros's business: nothing here listens to the candidates).
    proc = _start(params, domain)
    try:
        lines = _wait_line(proc, 'ready:')
        assert 'with 5 keyframes' in lines[-1]
        revisit = _with_camera(revisit_frames(n_new=5, n_revisit=1, period=1.0))[-1]
        _play(write_bag(tmp_path / 'bag2', [revisit]), domain)
        time.sleep(1.0)
    finally:
        proc.send_signal(signal.SIGTERM)
        out = _finish(proc)
    assert proc.returncode == 0, out
    assert 'stopped; map closed (1 keyframes this run)' in out
    assert _map_size(tmp_path / 'map') == 6 and _feature_keyframes(tmp_path / 'map') == 6


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_signals_stop_cleanly_and_release_the_map(checkpoints, tmp_path, sig) -> None:
    domain = new_domain_id()
    proc = _start(_params(checkpoints, tmp_path), domain)
    try:
        _wait_line(proc, 'ready:')
    finally:
        proc.send_signal(sig)
        out = _finish(proc)
    assert proc.returncode == 0, out
    assert 'Traceback' not in out
    # The lock is released: another writer can open the map right away.
    from dad_ros.mapping import DescriptorMap

    with DescriptorMap.open(tmp_path / 'map') as m:
        assert len(m) == 0


def _run_once(params: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'dad_ros.ros.vpr_node', '--ros-args',
                           '--params-file', str(params), *extra],
                          env=ros_env(new_domain_id()), capture_output=True, text=True,
                          timeout=120, check=False)


@pytest.mark.parametrize(('extra', 'needle'), [
    (('-p', 'min_score:=2.0'), 'min_score'),
    (('-p', 'base_checkpoint:=/nonexistent/salad.ckpt'), '/nonexistent/salad.ckpt'),
])
def test_bad_setup_fails_with_one_line_and_exit_2(checkpoints, tmp_path, extra, needle) -> None:
    result = _run_once(_params(checkpoints, tmp_path), *extra)
    assert result.returncode == 2, result.stdout + result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith('vpr_node: error:'), result.stderr
    assert needle in lines[0]
    assert not (tmp_path / 'map').exists()


def test_map_of_another_model_stops_start_up(checkpoints, tmp_path) -> None:
    from dad_ros.model import build_model, save_salad
    from dad_ros.pipeline.node_config import NodeConfig
    from dad_ros.pipeline.recognizer import PlaceRecognizer

    other = save_salad(build_model('tiny', seed=3), tmp_path / 'other.ckpt')
    params = _params(checkpoints, tmp_path, dad_checkpoint='')
    PlaceRecognizer.from_config(NodeConfig.from_yaml(params)).close()  # a teacher map
    before = sorted(os.listdir(tmp_path / 'map'))
    result = _run_once(params, '-p', f'base_checkpoint:={other}')
    assert result.returncode == 2
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and 'fingerprint' in lines[0], result.stderr
    assert sorted(os.listdir(tmp_path / 'map')) == before


def _committed(path: Path) -> dict[int, float]:
    """Keyframe id -> stamp of every keyframe a reader sees committed (none before creation)."""
    from dad_ros.mapping import DescriptorMap, MapError

    try:
        with DescriptorMap.open_readonly(path) as m:
            return {r.id: r.stamp for r in m}
    except MapError:  # the node has not created the map yet
        return {}


def test_kill_9_in_the_middle_of_keyframe_writes_keeps_every_acknowledged_one(
        checkpoints, tmp_path) -> None:
    """SIGKILL while frames still stream in and keyframes are being written.

    'Acknowledged' is what a concurrent reader saw committed before the kill: each of those
    must be there afterwards with its stamp and decodable features, and no keyframe may be
    left without its features (they share one transaction).
    """
    domain = new_domain_id()
    params = _params(checkpoints, tmp_path)
    frames = _with_camera(revisit_frames(n_new=40, n_revisit=0, period=0.25))
    bag = write_bag(tmp_path / 'bag', frames)
    path = tmp_path / 'map'
    proc = _start(params, domain)
    player = None
    acked: dict[int, float] = {}
    try:
        _wait_line(proc, 'ready:')
        # the player paces itself and waits for the node's subscriptions (DDS discovery)
        player = subprocess.Popen(
            [sys.executable, '-m', 'dad_ros', 'play', '--bag', str(bag), '--rate', '4',
             '--wait-subscribers', '15', '--delay', '0.5', '--no-progress'],
            env=ros_env(domain), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60.0
        while len(acked) < 6 and time.monotonic() < deadline and player.poll() is None:
            acked.update(_committed(path))
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)  # frames keep arriving: the worker is mid-keyframe
        proc.wait(timeout=30)
        if player is not None:
            player.terminate()
            player.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert len(acked) >= 6, f'only {len(acked)} keyframes committed before the kill'
    after = _committed(path)
    assert all(after.get(key) == stamp for key, stamp in acked.items()), (acked, after)
    assert len(after) < len(frames)  # it was killed mid-stream, not after the last frame
    assert _feature_keyframes(path) == len(after)
