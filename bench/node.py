"""vpr_node speed: per-keyframe end-to-end latency against the encoder alone, drops and memory.

One run, same process, same weights (a randomly initialised model saved as a SALAD + DAD
checkpoint pair, since no real weights can be downloaded here):

1. encoder alone: Preprocessor + DadModel.student on the same frames, median ms (measured
   before and after the stream; the machine may be shared);
2. the node under a 30 Hz RGB-D stream (rclpy publisher in this process, loopback graph):
   per keyframe, dequeue -> decode -> encode -> map query -> publish -> insert, median ms, and
   its ratio to (1) (target <= 1.1); frames offered/dropped; RSS sampled each second, with the
   growth between the first and last third of the run (target: flat).

Example: .venv/bin/python bench/node.py --preset vits14 --image-size 224 --seconds 30
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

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

    import psutil
    import torch
    from node_support import revisit_frames, ros_context, spinning
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image

    from dad_ros.data.images import depth_to_pixels, fill_image
    from dad_ros.model import Preprocessor, build_model, save_dad, save_salad
    from dad_ros.ros.vpr_node import VprNode

    if args.threads:
        torch.set_num_threads(args.threads)
    w, h = args.frame_size
    frames = revisit_frames(n_new=16, n_revisit=0, size=(h, w))
    tmp = Path(tempfile.mkdtemp(prefix='bench_node_'))
    model = build_model(args.preset, seed=0)
    base = save_salad(model, tmp / 'salad.ckpt')
    size = [args.image_size, args.image_size]
    dad = save_dad(model, tmp / 'dad.pt', {'preprocess': {'image_size': size}})
    pre = Preprocessor(args.image_size, num_clusters=model.config.num_clusters,
                       patch_size=model.config.patch_size)
    encoder_alone(model, pre, frames, 3)  # warm-up
    enc = encoder_alone(model, pre, frames, 30)  # measured again after the stream

    params = dict(base_checkpoint=str(base), dad_checkpoint=str(dad), map_path=str(tmp / 'map'),
                  device='cpu', image_size=args.image_size, odom_topic='',
                  keyframe_min_interval_s=args.keyframe_interval, min_score=0.99,
                  exclude_recent_s=5.0, num_threads=args.threads)
    process = psutil.Process(os.getpid())
    rss: list[tuple[float, float]] = []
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
            period = 1.0 / args.rate
            while time.monotonic() - start < args.seconds:
                f = frames[published % len(frames)]
                stamp = 1000.0 + published * period
                sec, nsec = int(stamp), int(round((stamp % 1) * 1e9)) % 1_000_000_000
                rgb, depth = Image(), Image()
                fill_image(rgb, f.rgb, 'rgb8')
                fill_image(depth, depth_to_pixels(f.depth, '32FC1'), '32FC1')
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
        node.close()
        node.destroy_node()
    enc += encoder_alone(model, pre, frames, 30)
    enc_ms = statistics.median(enc) * 1000
    stats = node.stats.snapshot()
    lat = np.array(stats['latency']) * 1000
    enc_node = np.array(stats['encode']) * 1000
    wait = np.array(stats['wait']) * 1000
    third = max(1, len(rss) // 3)
    first_mb = statistics.mean(m for _, m in rss[:third])
    last_mb = statistics.mean(m for _, m in rss[-third:])
    print(f'model {args.preset} random weights, input {args.image_size}px, camera {w}x{h}, '
          f'{args.rate:g} Hz for {args.seconds:g} s, torch threads {torch.get_num_threads()}')
    print('| figure | value |')
    print('| --- | --- |')
    print(f'| encoder alone (preprocess + student forward), median | {enc_ms:.1f} ms |')
    print(f'| node per keyframe (decode..insert), median | {np.median(lat):.1f} ms |')
    print(f'| node per keyframe, p90 | {np.percentile(lat, 90):.1f} ms |')
    print(f'| encoder inside the node, median | {np.median(enc_node):.1f} ms |')
    print(f'| end-to-end / encoder alone (target <= 1.1) | {np.median(lat) / enc_ms:.3f} |')
    print(f'| end-to-end / encoder inside the node | '
          f'{np.median(lat) / np.median(enc_node):.3f} |')
    print(f'| time waiting in the buffer, median | {np.median(wait):.1f} ms |')
    print(f'| frames published / received by the node | {published} / {stats["frames"]} |')
    print(f'| keyframes processed / dropped (latest wins) | {stats["keyframes"]} / '
          f'{stats["dropped"]} |')
    print(f'| bad messages / errors | {stats["bad"]} / {stats["errors"]} |')
    print(f'| map size at the end | {stats["map_size"]} |')
    print(f'| RSS first third -> last third of the run | {first_mb:.0f} -> {last_mb:.0f} MiB '
          f'({last_mb - first_mb:+.1f}) |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
