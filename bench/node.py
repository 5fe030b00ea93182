"""vpr_node speed: per-keyframe end-to-end latency against the encoder alone, with and without
geometric verification, drops and memory.

One run, same process, same weights (a randomly initialised model saved as a SALAD + DAD
checkpoint pair, since no real weights can be downloaded here):

1. encoder alone: Preprocessor + DadModel.student on the same frames, median ms (measured
   before and after the streams; the machine may be shared);
2. the node under a 30 Hz RGB-D stream of rendered forest frames with texture (rclpy publisher
   in this process, loopback graph), twice: `verify: off`, then `verify: on` (intrinsics from
   `camera_intrinsics`). The stream passes every place twice, 0.5 m apart, and every older
   keyframe outside 1 s is a candidate (`min_score: -1`, `top_k` 5), so verification works on
   every keyframe: true revisits and false candidates. Per keyframe, dequeue -> decode ->
   encode -> map query -> [features + verification] -> publish -> insert, median ms, and its
   ratio to (1) (target <= 1.1 without verification); frames offered/dropped; RSS sampled each
   second, with the growth between the first and last third of each stream (target: flat);
3. verification: feature extraction per keyframe and verification of one candidate with
   stored features (read + match + RANSAC + checks), p50/p95, and verify p95 / encoder
   (issue 10's target: <= 0.5).

Example: .venv/bin/python bench/node.py --preset vitb14 --image-size 322 --seconds 30
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'test'))


def encoder_alone(model, pre, frames, repeats: int) -> list[float]:
    """Time preprocess + forward on a fresh thread, as the node's worker runs it.

    (On a loaded machine torch in the main thread can be several times slower than in a
    worker thread, so timing it in the main thread would flatter the node.)
    """
    out: list[float] = []
    thread = threading.Thread(target=lambda: out.extend(_encode(model, pre, frames, repeats)))
    thread.start()
    thread.join()
    return out


def _encode(model, pre, frames, repeats: int) -> list[float]:
    import torch

    times = []
    with torch.inference_mode():
        for i in range(repeats):
            f = frames[i % len(frames)]
            t0 = time.perf_counter()
            model.student(pre.rgb(f.rgb)[None], pre.depth(f.depth)[None])
            times.append(time.perf_counter() - t0)
    return times


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--preset', default='tiny', help='model preset (random weights)')
    parser.add_argument('--image-size', type=int, default=126, help='encoder input side (px)')
    parser.add_argument('--frame-size', type=int, nargs=2, default=(320, 240),
                        metavar=('W', 'H'), help='camera image size')
    parser.add_argument('--rate', type=float, default=30.0, help='input rate (Hz)')
    parser.add_argument('--seconds', type=float, default=20.0, help='stream duration')
    parser.add_argument('--keyframe-interval', type=float, default=0.0,
                        help='keyframe_min_interval_s (0: every frame is offered)')
    parser.add_argument('--threads', type=int, default=0, help='torch threads (0: default)')
    args = parser.parse_args()

    import torch
    from node_support import textured_frames

    from dad_ros.model import Preprocessor, build_model, save_dad, save_salad

    if args.threads:
        torch.set_num_threads(args.threads)
    w, h = args.frame_size
    # twelve places 4 m apart, then each again 0.5 m further on: every second pass keyframe
    # has a true revisit among its candidates, the rest are false ones
    places = tuple(4.0 * i for i in range(12))
    frames = textured_frames(places=places, revisits=tuple((i, 0.5, 0.1) for i in range(12)),
                             size=(w, h))
    tmp = Path(tempfile.mkdtemp(prefix='bench_node_'))
    model = build_model(args.preset, seed=0)
    base = save_salad(model, tmp / 'salad.ckpt')
    size = [args.image_size, args.image_size]
    dad = save_dad(model, tmp / 'dad.pt', {'preprocess': {'image_size': size}})
    pre = Preprocessor(args.image_size, num_clusters=model.config.num_clusters,
                       patch_size=model.config.patch_size)
    encoder_alone(model, pre, frames, 3)  # warm-up
    enc = encoder_alone(model, pre, frames, 30)  # measured again after the streams
    k = frames[0].intrinsics
    runs = {}
    for verify in ('off', 'on'):
        params = dict(base_checkpoint=str(base), dad_checkpoint=str(dad),
                      map_path=str(tmp / f'map-{verify}'), device='cpu',
                      image_size=args.image_size, odom_topic='',
                      keyframe_min_interval_s=args.keyframe_interval, min_score=-1.0, top_k=5,
                      exclude_recent_s=1.0, duplicate_window_s=0.0, num_threads=args.threads,
                      verify=verify, camera_intrinsics=[k.fx, k.fy, k.cx, k.cy])
        runs[verify] = stream(params, frames, args.rate, args.seconds)
    enc += encoder_alone(model, pre, frames, 30)
    enc_ms = statistics.median(enc) * 1000
    print(f'model {args.preset} random weights, input {args.image_size}px, camera {w}x{h}, '
          f'{args.rate:g} Hz for {args.seconds:g} s per stream, torch threads '
          f'{torch.get_num_threads()}')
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
    return 0


def stream(params: dict[str, Any], frames: list[Any], rate: float, seconds: float,
           ) -> dict[str, Any]:
    """One node under a `rate` Hz RGB-D stream of `frames` (cycled) for `seconds`."""
    import psutil
    from node_support import ros_context, spinning
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image

    from dad_ros.data.images import depth_to_pixels, fill_image
    from dad_ros.ros.vpr_node import VprNode

    process = psutil.Process(os.getpid())
    rss: list[tuple[float, float]] = []
    messages = []
    for f in frames:  # converted once: the stream measures the node, not this loop
        rgb, depth = Image(), Image()
        fill_image(rgb, f.rgb, 'rgb8')
        fill_image(depth, depth_to_pixels(f.depth, '32FC1'), '32FC1')
        messages.append((rgb, depth))
    with ros_context() as context:
        node = VprNode(context=context,
                       parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
        cam = Node('camera', context=context)
        pub_rgb = cam.create_publisher(Image, '/camera/color/image_raw', qos_profile_sensor_data)
        pub_d = cam.create_publisher(Image, '/camera/depth/image_raw', qos_profile_sensor_data)
        published = 0
        with spinning(context, node, cam):
            deadline = time.monotonic() + 10
            while (pub_rgb.get_subscription_count() == 0 or pub_d.get_subscription_count() == 0
                   ) and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.5)
            start = time.monotonic()
            next_sample = start
            period = 1.0 / rate
            while time.monotonic() - start < seconds:
                rgb, depth = messages[published % len(messages)]
                stamp = 1000.0 + published * period
                sec, nsec = int(stamp), int(round((stamp % 1) * 1e9)) % 1_000_000_000
                for msg in (rgb, depth):
                    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nsec
                    msg.header.frame_id = 'camera'
                pub_rgb.publish(rgb)
                pub_d.publish(depth)
                published += 1
                now = time.monotonic()
                if now >= next_sample:
                    rss.append((now - start, process.memory_info().rss / 2**20))
                    next_sample += 1.0
                time.sleep(max(0.0, start + published * period - time.monotonic()))
            time.sleep(1.0)
        verifier = node.recognizer.verifier if node.recognizer is not None else None
        node.close()
        node.destroy_node()
    stats = node.stats.snapshot()
    third = max(1, len(rss) // 3)
    return {'stats': stats, 'published': published,
            'latency': np.array(stats['latency']) * 1000,
            'encode': np.array(stats['encode']) * 1000, 'wait': np.array(stats['wait']) * 1000,
            'rss': (statistics.mean(m for _, m in rss[:third]),
                    statistics.mean(m for _, m in rss[-third:])),
            'verify': verifier.stats.snapshot() if verifier is not None else None}


if __name__ == '__main__':
    sys.exit(main())
