"""vpr_node speed and input path: what the node adds to the encoder, on a quiet and a busy CPU,
with and without geometric verification, and how many RGB-D pairs survive DDS.

One run, same weights (a randomly initialised model saved as a SALAD + DAD checkpoint pair,
since no real weights can be downloaded here). The bench sets the node's thread policy
(`apply_thread_policy`, passive OpenMP wait) before it imports torch, as `vpr_node` does. Parts
(`--part`, repeatable; default all):

* `runtime`: the encoder alone (preprocess + `Encoder.student` on a worker thread, as the
  node's worker runs it; median before and after each stream) against the node under a 30 Hz
  RGB-D stream from a camera in its own process (640x480 rgb8 + 16UC1 by default, the two
  published at the same instant), per keyframe (dequeue -> decode -> encode -> map query ->
  publish -> insert, median) and the encode inside it; at the default precision (`auto`) and
  at fp32, each with 0 and 1 competing busy processes (a Python busy loop). Targets: the node
  per keyframe within 1.1x the encoder alone at the default; the default loses at most 1.7x
  with one of two cores busy.
* `verify`: the node with `verify: off` and `on` under a 30 Hz stream of rendered forest
  frames with texture (320x240, publisher in this process; every place passed twice, every
  older keyframe outside 1 s a candidate), per keyframe latency, feature extraction and
  verification p50/p95 (issue 10's target: verify p95 <= 0.5x the encoder), RSS growth.
* `yield`: RGB-D pairs the node forms (its /diagnostics: messages received per input, pairs,
  unpaired by input) against the messages a bare listener receives in the same run, camera,
  node and listener each in its own process: 640x480 RGB + depth at 30 Hz published at the
  same instant by a reliable publisher, for `qos_reliability` best_effort and reliable, with
  Fast DDS's defaults and with the shipped profile `params/fastdds_large_images.xml`.

Example: .venv/bin/python bench/node.py --part runtime --preset vitb14 --image-size 322
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'test'))

PARTS = ('runtime', 'verify', 'yield')
RGB_TOPIC = '/camera/color/image_raw'
DEPTH_TOPIC = '/camera/depth/image_raw'
#: The Fast DDS profile docs/node.md recommends for camera images (bigger shared memory).
PROFILE = ROOT / 'params' / 'fastdds_large_images.xml'


# Encoder alone ------------------------------------------------------------------------------

def encoder_alone(encoder: Any, pre: Any, frames: list[Any], repeats: int) -> list[float]:
    """Time preprocess + student on a fresh thread, as the node's worker runs it.

    (On a loaded machine torch in the main thread can be several times slower than in a
    worker thread, so timing it in the main thread would flatter the node.)
    """
    out: list[float] = []
    thread = threading.Thread(target=lambda: out.extend(_encode(encoder, pre, frames, repeats)))
    thread.start()
    thread.join()
    return out


def _encode(encoder: Any, pre: Any, frames: list[Any], repeats: int) -> list[float]:
    import torch

    times = []
    with torch.inference_mode():
        for i in range(repeats):
            f = frames[i % len(frames)]
            t0 = time.perf_counter()
            encoder.student(pre.rgb(f.rgb)[None], pre.depth(f.depth)[None])
            times.append(time.perf_counter() - t0)
    return times


@contextmanager
def busy_processes(count: int) -> Iterator[None]:
    """`count` Python busy loops at this process's priority, stopped afterwards."""
    procs = [subprocess.Popen([sys.executable, '-c', 'while True: pass'])
             for _ in range(count)]
    try:
        time.sleep(0.5 if procs else 0.0)
        yield
    finally:
        for proc in procs:
            proc.kill()
            proc.wait()


# Child processes: camera and bare listener ---------------------------------------------------

#: ROS_AUTOMATIC_DISCOVERY_RANGE of the child processes (`--discovery-range`).
DISCOVERY = {'range': 'LOCALHOST'}


def child_env(domain: int, profile: Path | None = None) -> dict[str, str]:
    """A child's environment: the run's ROS domain and discovery range, optional DDS profile."""
    from node_support import ros_env

    env = ros_env(domain)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = DISCOVERY['range']
    env.pop('OMP_NUM_THREADS', None)  # the node's thread policy decides in the node child
    env.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)
    if profile is not None:
        env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(profile)
    return env


def camera_frames(size: tuple[int, int]) -> list[Any]:
    """Sixteen distinct places at `size` (W, H), as the camera child publishes them."""
    from node_support import revisit_frames

    w, h = size
    return revisit_frames(n_new=16, n_revisit=0, size=(h, w))


def run_camera(args: argparse.Namespace) -> int:
    """Child: publish RGB + depth at the same instant, `rate` Hz, once enough readers match."""
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    messages = image_pairs(camera_frames(tuple(args.frame_size)), args.depth_encoding)
    rclpy.init()
    node = rclpy.create_node('bench_camera')
    reliability = (ReliabilityPolicy.RELIABLE if args.camera_qos == 'reliable'
                   else ReliabilityPolicy.BEST_EFFORT)
    qos = QoSProfile(depth=5, reliability=reliability)
    pub_rgb = node.create_publisher(Image, RGB_TOPIC, qos)
    pub_d = node.create_publisher(Image, DEPTH_TOPIC, qos)
    deadline = time.monotonic() + 30
    while (min(pub_rgb.get_subscription_count(), pub_d.get_subscription_count())
           < args.readers and time.monotonic() < deadline):
        time.sleep(0.05)
    time.sleep(1.0)
    published = publish_paced(pub_rgb, pub_d, messages, args.rate, args.seconds)
    time.sleep(0.5)
    print(json.dumps({'published': published,
                      'bytes': [len(messages[0][0].data), len(messages[0][1].data)]}),
          flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def run_listener(args: argparse.Namespace) -> int:
    """Child: count RGB and depth stamps with the node's QoS, keep the node's last diagnostics.

    Ends 2 s after the last image, once a /diagnostics message newer than that arrived.
    """
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image

    from dad_ros.pipeline.node_config import NodeConfig
    from dad_ros.ros.vpr_node import input_qos

    rclpy.init()
    node = rclpy.create_node('bench_listener')
    qos = input_qos(NodeConfig(qos_reliability=args.qos))
    stamps: dict[str, set[int]] = {'rgb': set(), 'depth': set()}
    state: dict[str, Any] = {'last_image': None, 'diagnostics': None, 'diag_time': 0.0}

    def keep(kind: str) -> Callable[[Image], None]:
        def callback(msg: Image) -> None:
            stamps[kind].add(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
            state['last_image'] = time.monotonic()
        return callback

    def diagnostics(msg: DiagnosticArray) -> None:
        for status in msg.status:
            if 'place recognition' in status.name:
                state['diagnostics'] = {v.key: v.value for v in status.values}
                state['diag_time'] = time.monotonic()

    node.create_subscription(Image, RGB_TOPIC, keep('rgb'), qos)
    node.create_subscription(Image, DEPTH_TOPIC, keep('depth'), qos)
    node.create_subscription(DiagnosticArray, '/diagnostics', diagnostics, 10)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    print('listening', flush=True)
    deadline = time.monotonic() + args.seconds + 90
    while time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
        last = state['last_image']
        if last is not None and time.monotonic() - last > 2.0 and state['diag_time'] > last + 1.0:
            break
    both = stamps['rgb'] & stamps['depth']
    print(json.dumps({'rgb': len(stamps['rgb']), 'depth': len(stamps['depth']),
                      'pairs': len(both), 'diagnostics': state['diagnostics']}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


class Child:
    """A child process whose output a thread collects (so its pipe never fills)."""

    def __init__(self, argv: list[str], env: dict[str, str]) -> None:
        self.proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cond:
                self.lines.append(line)
                self._cond.notify_all()

    def wait_line(self, needle: str, timeout: float) -> str:
        """The first output line containing `needle`; RuntimeError with the output if none."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for line in self.lines:
                    if needle in line:
                        return line
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    break
                self._cond.wait(min(left, 0.5))
        msg = f'no {needle!r} from {self.proc.args}:\n' + ''.join(self.lines[-30:])
        raise RuntimeError(msg)

    def result(self, timeout: float) -> dict[str, Any]:
        """The JSON object the child printed last, after it exits."""
        self.proc.wait(timeout=timeout)
        self._thread.join(timeout=5)
        for line in reversed(self.lines):
            if line.startswith('{'):
                return dict(json.loads(line))
        raise RuntimeError(f'{self.proc.args} printed no result:\n' + ''.join(self.lines[-30:]))

    def stop(self) -> None:
        """SIGINT, then kill if it does not exit."""
        import signal

        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def camera_child(domain: int, args: argparse.Namespace, readers: int, seconds: float,
                 profile: Path | None = None) -> Child:
    w, h = args.camera_size
    return Child([sys.executable, __file__, '--role', 'camera', '--frame-size', str(w), str(h),
                  '--rate', str(args.rate), '--seconds', str(seconds), '--readers', str(readers),
                  '--depth-encoding', args.depth_encoding, '--camera-qos', args.camera_qos],
                 child_env(domain, profile))


# Checkpoints ---------------------------------------------------------------------------------

def checkpoints(tmp: Path, preset: str, image_size: int) -> tuple[Any, Path, Path]:
    """A seeded random model and its SALAD + DAD checkpoints (DAD records the image size)."""
    from dad_ros.model import build_model, save_dad, save_salad

    model = build_model(preset, seed=0)
    base = save_salad(model, tmp / f'{preset}_salad.ckpt')
    dad = save_dad(model, tmp / f'{preset}_dad.pt',
                   {'preprocess': {'image_size': [image_size, image_size]}})
    return model, base, dad


def node_stats(params: dict[str, Any], run: Callable[[Any, Any, int], int]) -> dict[str, Any]:
    """An in-process node on its own domain while `run(context, node, domain)` streams to it."""
    import psutil
    from node_support import new_domain_id, ros_context
    from rclpy.parameter import Parameter

    from dad_ros.ros.vpr_node import VprNode

    params = {'rgb_topic': RGB_TOPIC, 'depth_topic': DEPTH_TOPIC, **params}
    domain = new_domain_id()
    process = psutil.Process(os.getpid())
    rss: list[float] = []
    with ros_context(domain) as context:
        node = VprNode(context=context,
                       parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
        sampler_stop = threading.Event()

        def sample() -> None:
            while not sampler_stop.wait(1.0):
                rss.append(process.memory_info().rss / 2**20)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        try:
            published = run(context, node, domain)
        finally:
            sampler_stop.set()
            verifier = node.recognizer.verifier if node.recognizer is not None else None
            runtime = dict(node.runtime)
            node.close()
            node.destroy_node()
    stats = node.stats.snapshot()
    third = max(1, len(rss) // 3)
    return {'stats': stats, 'published': published, 'runtime': runtime,
            'latency': np.array(stats['latency']) * 1000,
            'encode': np.array(stats['encode']) * 1000, 'wait': np.array(stats['wait']) * 1000,
            'rss': (statistics.mean(rss[:third]) if rss else float('nan'),
                    statistics.mean(rss[-third:]) if rss else float('nan')),
            'verify': verifier.stats.snapshot() if verifier is not None else None}


# Part: runtime -------------------------------------------------------------------------------

def part_runtime(args: argparse.Namespace, tmp: Path) -> None:
    from rclpy.executors import MultiThreadedExecutor

    from dad_ros.model import Preprocessor
    from dad_ros.model.runtime import Encoder
    from dad_ros.util.threads import apply_thread_policy

    model, base, dad = checkpoints(tmp, args.preset, args.image_size)
    pre = Preprocessor(args.image_size, num_clusters=model.config.num_clusters,
                       patch_size=model.config.patch_size)
    frames = camera_frames(tuple(args.camera_size))
    variants = [tuple(v.split(':')) for v in args.variants]  # (precision, threads)
    encoders = {p: Encoder(model, precision=p, backend='torch', log=lambda _: None)
                for p in dict.fromkeys(p for p, _ in variants)}
    runs: dict[tuple[str, str, int], list[dict[str, Any]]] = {}
    for _ in range(args.rounds):  # interleaved: the other jobs on the machine come and go
        for busy in args.busy:
            for precision, threads in variants:
                encoder = encoders[precision]
                with busy_processes(busy):
                    apply_thread_policy(int(threads))  # as the node will, torch imported
                    encoder_alone(encoder, pre, frames, 2)  # warm-up at this thread count
                    load = [os.getloadavg()[0]]
                    before = encoder_alone(encoder, pre, frames, args.repeats)
                    params = dict(base_checkpoint=str(base), dad_checkpoint=str(dad),
                                  map_path=str(tmp / f'map-runtime-{len(runs)}-{time.time()}'),
                                  device='cpu', image_size=args.image_size, odom_topic='',
                                  keyframe_min_interval_s=args.keyframe_interval,
                                  min_score=0.99, exclude_recent_s=5.0,
                                  num_threads=int(threads), precision=precision,
                                  verify='off')

                    def run(context: Any, node: Any, domain: int) -> int:
                        executor = MultiThreadedExecutor(num_threads=3, context=context)
                        executor.add_node(node)
                        spin = threading.Thread(target=executor.spin, daemon=True)
                        spin.start()
                        try:
                            camera = camera_child(domain, args, 1, args.seconds)
                            published = int(camera.result(args.seconds + 90)['published'])
                            time.sleep(1.0)
                        finally:
                            executor.shutdown(timeout_sec=5)
                            spin.join(timeout=5)
                        return published

                    result = node_stats(params, run)
                    after = encoder_alone(encoder, pre, frames, args.repeats)
                    load.append(os.getloadavg()[0])
                result['alone'] = np.array(before + after) * 1000
                result['load'] = load
                runs.setdefault((precision, threads, busy), []).append(result)
                print(f'  {encoder.tag} {threads} threads, {busy} busy: alone '
                      f'{np.median(result["alone"]):.1f} ms, node per keyframe '
                      f'{np.median(result["latency"]):.1f} ms, load {load[0]:.1f}-{load[1]:.1f}',
                      file=sys.stderr)
    rows = {key: _merge(results) for key, results in runs.items()}
    first = rows[(*variants[0], args.busy[0])]['runtime']
    print(f'\nruntime: model {args.preset} random weights, input {args.image_size} px, camera '
          f'{args.camera_size[0]}x{args.camera_size[1]} rgb8 + {args.depth_encoding} at '
          f'{args.rate:g} Hz in its own process, {args.seconds:g} s per stream, keyframes every '
          f'{args.keyframe_interval:g} s, {args.rounds} interleaved rounds; '
          f'OMP_WAIT_POLICY={first.get("omp_wait_policy")}')

    def name(precision: str, threads: str) -> str:
        tag = encoders[precision].tag
        count = int(threads) or rows[(precision, threads, args.busy[0])]['runtime'].get(
            'torch_threads')
        return f'{tag}, {count} threads' + (' (num_threads 0)' if threads == '0' else '')

    print('| setting | busy processes | encoder alone, median | encode inside the node, median '
          '| node per keyframe (decode..insert), median | node / encoder alone (target <= 1.1 '
          'at the default) | node / encode inside it | keyframes / pairs received | load '
          'average |')
    print('| --- |' + ' --- |' * 8)
    for p, t in variants:
        for b in args.busy:
            r = rows[(p, t, b)]
            alone, enc, lat = (float(np.median(r[k])) for k in ('alone', 'encode', 'latency'))
            print(f'| {name(p, t)} | {b} | {alone:.1f} ms | {enc:.1f} ms | {lat:.1f} ms | '
                  f'{lat / alone:.3f} | {lat / enc:.3f} | {r["stats"]["keyframes"]} / '
                  f'{r["stats"]["frames"]} | {min(r["load"]):.1f}-{max(r["load"]):.1f} |')
    print()

    def ratio(a: dict[str, Any], b: dict[str, Any]) -> str:
        return (f'alone {np.median(a["alone"]) / np.median(b["alone"]):.2f}, node per keyframe '
                f'{np.median(a["latency"]) / np.median(b["latency"]):.2f}')

    b0 = args.busy[0]
    for b in args.busy[1:]:
        print(f'| {b} busy / {b0} busy (target <= 1.7 at the default) | ' + ' | '.join(
            f'{name(p, t)}: {ratio(rows[(p, t, b)], rows[(p, t, b0)])}' for p, t in variants)
            + ' |')
    base = variants[0]
    for precision, threads in variants[1:]:
        for b in args.busy:
            other, ref = rows[(precision, threads, b)], rows[(*base, b)]
            print(f'| {name(precision, threads)} / {name(*base)}, {b} busy | '
                  f'{ratio(other, ref)} |')


def _merge(results: list[dict[str, Any]]) -> dict[str, Any]:
    """One row from the rounds of one setting: samples pooled, counts summed."""
    merged = dict(results[0])
    for key in ('alone', 'latency', 'encode', 'wait'):
        merged[key] = np.concatenate([r[key] for r in results])
    merged['load'] = [x for r in results for x in r['load']]
    merged['stats'] = {k: sum(r['stats'][k] for r in results) for k in ('keyframes', 'frames')}
    return merged


# Part: verify ---------------------------------------------------------------------------------

def part_verify(args: argparse.Namespace, tmp: Path) -> None:
    from node_support import textured_frames

    from dad_ros.model import Preprocessor
    from dad_ros.model.runtime import Encoder

    w, h = args.frame_size
    # twelve places 4 m apart, then each again 0.5 m further on: every second pass keyframe
    # has a true revisit among its candidates, the rest are false ones
    places = tuple(4.0 * i for i in range(12))
    frames = textured_frames(places=places, revisits=tuple((i, 0.5, 0.1) for i in range(12)),
                             size=(w, h))
    model, base, dad = checkpoints(tmp, args.preset, args.image_size)
    pre = Preprocessor(args.image_size, num_clusters=model.config.num_clusters,
                       patch_size=model.config.patch_size)
    encoder = Encoder(model, precision='auto', backend='torch', log=lambda _: None)
    encoder_alone(encoder, pre, frames, 3)  # warm-up
    enc = encoder_alone(encoder, pre, frames, 30)  # measured again after the streams
    k = frames[0].intrinsics
    runs = {}
    for verify in ('off', 'on'):
        params = dict(base_checkpoint=str(base), dad_checkpoint=str(dad),
                      map_path=str(tmp / f'map-{verify}'), device='cpu',
                      image_size=args.image_size, odom_topic='',
                      keyframe_min_interval_s=0.0, min_score=-1.0, top_k=5,
                      exclude_recent_s=1.0, duplicate_window_s=0.0, num_threads=args.threads,
                      verify=verify, camera_intrinsics=[k.fx, k.fy, k.cx, k.cy])
        runs[verify] = node_stats(params, lambda context, node, _, f=frames: stream_in_process(
            context, node, f, args.rate, args.seconds))
    enc += encoder_alone(encoder, pre, frames, 30)
    enc_ms = statistics.median(enc) * 1000
    print(f'\nverify: model {args.preset} random weights ({encoder.tag}), input '
          f'{args.image_size}px, camera {w}x{h}, {args.rate:g} Hz for {args.seconds:g} s per '
          f'stream (publisher in this process), torch threads '
          f'{runs["off"]["runtime"].get("torch_threads")}')
    print('| figure | verify: off | verify: on |')
    print('| --- | --- | --- |')
    print(f'| encoder alone (preprocess + student forward), median | {enc_ms:.1f} ms | |')
    off, on = runs['off'], runs['on']

    def row(name: str, key: Callable[[dict[str, Any]], str]) -> None:
        print(f'| {name} | {key(off)} | {key(on)} |')

    row('node per keyframe (decode..insert), median',
        lambda r: f'{np.median(r["latency"]):.1f} ms')
    row('node per keyframe, p90', lambda r: f'{np.percentile(r["latency"], 90):.1f} ms')
    row('encoder inside the node, median', lambda r: f'{np.median(r["encode"]):.1f} ms')
    row('end-to-end / encoder alone (target <= 1.1 without verification)',
        lambda r: f'{np.median(r["latency"]) / enc_ms:.3f}')
    row('end-to-end / encoder inside the node',
        lambda r: f'{np.median(r["latency"]) / np.median(r["encode"]):.3f}')
    row('time waiting in the buffer, median', lambda r: f'{np.median(r["wait"]):.1f} ms')
    row('frames published / received by the node',
        lambda r: f'{r["published"]} / {r["stats"]["frames"]}')
    row('keyframes processed / dropped (latest wins)',
        lambda r: f'{r["stats"]["keyframes"]} / {r["stats"]["dropped"]}')
    row('bad messages / errors', lambda r: f'{r["stats"]["bad"]} / {r["stats"]["errors"]}')
    row('RSS first third -> last third of the stream',
        lambda r: f'{r["rss"][0]:.0f} -> {r["rss"][1]:.0f} MiB ({r["rss"][1] - r["rss"][0]:+.1f})')
    v = on['verify']
    print(f'| features per keyframe (SIFT + lift), p50 / p95 | | {v["features_ms_p50"]:.1f} / '
          f'{v["features_ms_p95"]:.1f} ms |')
    print(f'| verification of one candidate with stored features, p50 / p95 | | '
          f'{v["verify_ms_p50"]:.1f} / {v["verify_ms_p95"]:.1f} ms |')
    print(f'| verify p95 / encoder alone (target <= 0.5) | | '
          f'{v["verify_ms_p95"] / enc_ms:.3f} |')
    tried = v['verified'] + v['rejected'] + v['held']
    print(f'| candidates verified / keyframes; accepted | | {tried} / '
          f'{on["stats"]["keyframes"]}; {v["verified"]} |')


def image_pairs(frames: Iterable[Any], depth_encoding: str) -> list[tuple[Any, Any]]:
    """sensor_msgs/Image (RGB, depth) pairs of rendered frames, converted once up front."""
    from sensor_msgs.msg import Image

    from dad_ros.data.images import depth_to_pixels, fill_image

    pairs = []
    for f in frames:
        rgb, depth = Image(), Image()
        fill_image(rgb, f.rgb, 'rgb8')
        fill_image(depth, depth_to_pixels(f.depth, depth_encoding), depth_encoding)
        pairs.append((rgb, depth))
    return pairs


def publish_paced(pub_rgb: Any, pub_depth: Any, messages: list[tuple[Any, Any]], rate: float,
                  seconds: float) -> int:
    """Publish the pairs (cycled) at `rate` Hz for `seconds`; returns how many were published.

    Both images of a pair go out at one instant with one stamp, as a camera sends them.
    """
    published = 0
    period = 1.0 / rate
    start = time.monotonic()
    while time.monotonic() - start < seconds:
        rgb, depth = messages[published % len(messages)]
        stamp = 1000.0 + published * period
        sec, nsec = int(stamp), int(round((stamp % 1) * 1e9)) % 1_000_000_000
        for msg in (rgb, depth):
            msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
            msg.header.frame_id = 'camera'
        pub_rgb.publish(rgb)
        pub_depth.publish(depth)
        published += 1
        time.sleep(max(0.0, start + published * period - time.monotonic()))
    return published


def stream_in_process(context: Any, node: Any, frames: list[Any], rate: float,
                      seconds: float) -> int:
    """Publish `frames` (cycled) at `rate` Hz from this process to `node`; returns the count."""
    from node_support import spinning
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image

    messages = image_pairs(frames, '32FC1')  # converted once: the stream measures the node
    cam = Node('camera', context=context)
    pub_rgb = cam.create_publisher(Image, RGB_TOPIC, qos_profile_sensor_data)
    pub_d = cam.create_publisher(Image, DEPTH_TOPIC, qos_profile_sensor_data)
    published = 0
    with spinning(context, node, cam):
        deadline = time.monotonic() + 10
        while (pub_rgb.get_subscription_count() == 0 or pub_d.get_subscription_count() == 0
               ) and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        published = publish_paced(pub_rgb, pub_d, messages, rate, seconds)
        time.sleep(1.0)
    cam.destroy_node()
    return published


# Part: yield ----------------------------------------------------------------------------------

def yield_once(args: argparse.Namespace, tmp: Path, base: Path, dad: Path, qos: str,
               profile: Path | None) -> dict[str, Any]:
    """Camera, node and bare listener in three processes; the counts each one saw."""
    from node_support import new_domain_id

    domain = new_domain_id()
    params = tmp / f'yield-{qos}-{domain}.yaml'
    values = dict(base_checkpoint=str(base), dad_checkpoint=str(dad),
                  map_path=str(tmp / f'map-yield-{domain}'), device='cpu', image_size=126,
                  odom_topic='', keyframe_min_interval_s=0.5, verify='off', min_score=0.99,
                  qos_reliability=qos, diagnostics_period_s=0.5, num_threads=1)
    params.write_text('vpr_node:\n  ros__parameters:\n' + ''.join(
        f'    {k}: {json.dumps(v)}\n' for k, v in values.items()))
    env = child_env(domain, profile)
    node = Child([sys.executable, '-m', 'dad_ros.ros.vpr_node', '--ros-args', '--params-file',
                  str(params)], env)
    listener = camera = None
    try:
        node.wait_line('ready:', 120)
        listener = Child([sys.executable, __file__, '--role', 'listener', '--qos', qos,
                          '--seconds', str(args.yield_seconds)], env)
        listener.wait_line('listening', 60)
        camera = camera_child(domain, args, 2, args.yield_seconds, profile)
        published = camera.result(args.yield_seconds + 90)
        heard = listener.result(120)
    finally:
        for child in (camera, listener, node):
            if child is not None:
                child.stop()
    diag = heard.get('diagnostics') or {}
    return {'published': int(published['published']), 'bytes': published['bytes'],
            'listener': heard, 'node': {k: int(diag.get(k, -1)) for k in (
                'rgb_received', 'depth_received', 'pairs', 'rgb_unpaired', 'depth_unpaired')}}


def part_yield(args: argparse.Namespace, tmp: Path) -> None:
    _, base, dad = checkpoints(tmp, 'tiny', 126)
    configs = [(qos, profile) for profile in (None, *args.profile)
               for qos in ('best_effort', 'reliable')]
    results: dict[tuple[str, Path | None], list[dict[str, Any]]] = {c: [] for c in configs}
    for _ in range(args.yield_repeats):  # interleaved: the machine's load moves
        for qos, profile in configs:
            result = yield_once(args, tmp, base, dad, qos, profile)
            results[(qos, profile)].append(result)
            print(f'  {qos}, {"profile" if profile else "defaults"}: published '
                  f'{result["published"]}, listener pairs {result["listener"]["pairs"]}, node '
                  f'pairs {result["node"]["pairs"]}', file=sys.stderr)
    first = results[configs[0]][0]
    w, h = args.camera_size
    print(f'\nyield: camera {w}x{h} rgb8 + {args.depth_encoding} ({first["bytes"][0]} + '
          f'{first["bytes"][1]} B) at {args.rate:g} Hz, the two published at the same instant by '
          f'a {args.camera_qos} publisher, {args.yield_seconds:g} s per run, '
          f'{args.yield_repeats} runs per setting; node, listener and camera in three processes; '
          f'ROS_AUTOMATIC_DISCOVERY_RANGE={DISCOVERY["range"]}')
    print('| qos_reliability | DDS settings | published pairs | listener rgb / depth / pairs | '
          'node rgb / depth received | node pairs | node unpaired rgb / depth | node pairs / '
          'published |')
    print('| --- | --- | --- | --- | --- | --- | --- | --- |')
    for qos, profile in configs:
        runs = results[(qos, profile)]

        def cell(get: Callable[[dict[str, Any]], int], runs: list[dict[str, Any]] = runs) -> str:
            return ', '.join(str(get(r)) for r in runs)

        yields = [r['node']['pairs'] / max(1, r['published']) for r in runs]
        print(f'| {qos} | {profile.name if profile else "Fast DDS defaults"} | '
              f'{cell(lambda r: r["published"])} | '
              f'{cell(lambda r: r["listener"]["rgb"])} / {cell(lambda r: r["listener"]["depth"])}'
              f' / {cell(lambda r: r["listener"]["pairs"])} | '
              f'{cell(lambda r: r["node"]["rgb_received"])} / '
              f'{cell(lambda r: r["node"]["depth_received"])} | '
              f'{cell(lambda r: r["node"]["pairs"])} | '
              f'{cell(lambda r: r["node"]["rgb_unpaired"])} / '
              f'{cell(lambda r: r["node"]["depth_unpaired"])} | '
              f'{", ".join(f"{y:.1%}" for y in yields)} |')


# Main -----------------------------------------------------------------------------------------

def parse(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--part', action='append', choices=PARTS,
                        help='what to measure (repeatable; default: all)')
    parser.add_argument('--preset', default='tiny', help='model preset (random weights)')
    parser.add_argument('--image-size', type=int, default=126, help='encoder input side (px)')
    parser.add_argument('--frame-size', type=int, nargs=2, default=(320, 240),
                        metavar=('W', 'H'), help='camera image size of the verify part')
    parser.add_argument('--camera-size', type=int, nargs=2, default=(640, 480),
                        metavar=('W', 'H'), help='camera image size of the runtime and yield '
                        'parts (a RealSense D435 colour default)')
    parser.add_argument('--depth-encoding', default='16UC1', choices=('16UC1', '32FC1'),
                        help='depth encoding the camera process publishes')
    parser.add_argument('--camera-qos', default='reliable', choices=('reliable', 'best_effort'),
                        help="the camera's publisher reliability (camera drivers default to "
                        'reliable)')
    parser.add_argument('--rate', type=float, default=30.0, help='input rate (Hz)')
    parser.add_argument('--seconds', type=float, default=20.0,
                        help='stream duration of the runtime and verify parts')
    parser.add_argument('--yield-seconds', type=float, default=10.0,
                        help='stream duration of one yield run')
    parser.add_argument('--yield-repeats', type=int, default=2, help='yield runs per setting')
    parser.add_argument('--profile', type=Path, nargs='+', default=[PROFILE],
                        help='Fast DDS XML profiles the yield part compares with the defaults '
                        f'(default: {PROFILE.relative_to(ROOT)})')
    parser.add_argument('--keyframe-interval', type=float, default=0.5,
                        help='keyframe_min_interval_s of the runtime part')
    parser.add_argument('--variants', nargs='+', default=('auto:0', 'auto:1', 'fp32:0'),
                        metavar='PRECISION:THREADS',
                        help="the runtime part's node settings (precision, num_threads); the "
                        'first is the baseline of the ratios')
    parser.add_argument('--rounds', type=int, default=1,
                        help='interleaved rounds of the runtime part')
    parser.add_argument('--busy', type=int, nargs='+', default=(0, 1),
                        help='competing busy processes of the runtime part (the first is the '
                        'baseline)')
    parser.add_argument('--repeats', type=int, default=10,
                        help='encoder-alone timings before and after each runtime stream')
    parser.add_argument('--threads', type=int, default=0,
                        help="the node's num_threads (0: its default)")
    parser.add_argument('--discovery-range', default='LOCALHOST',
                        choices=('LOCALHOST', 'SUBNET'),
                        help='ROS_AUTOMATIC_DISCOVERY_RANGE of the child processes')
    # internal: the child processes of the runtime and yield parts
    parser.add_argument('--role', choices=('camera', 'listener'), help=argparse.SUPPRESS)
    parser.add_argument('--readers', type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument('--qos', default='best_effort', help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def main() -> int:
    args = parse()
    if args.role == 'camera':
        return run_camera(args)
    if args.role == 'listener':
        return run_listener(args)
    # As vpr_node does: the thread policy before torch starts its OpenMP pool.
    from dad_ros.util.threads import apply_thread_policy

    policy = apply_thread_policy(args.threads)
    DISCOVERY['range'] = args.discovery_range
    print(f'thread policy: {policy.reason}', file=sys.stderr)
    tmp = Path(tempfile.mkdtemp(prefix='bench_node_'))
    for part in args.part or PARTS:
        {'runtime': part_runtime, 'verify': part_verify, 'yield': part_yield}[part](args, tmp)
    return 0


if __name__ == '__main__':
    sys.exit(main())
