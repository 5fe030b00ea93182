"""A robot mapping through a lost link: the keyframe path with and without the sync thread.

The node's per-keyframe map work (search the embedded map, search the other robots' codes
the link holds, add with 300 kB of features, notify the link) is timed on two embedded maps
side by side, keyframes alternating between them so load on a shared machine hits both
alike: map L has no link (local only), map B syncs to the bundled PostgreSQL through
`FleetLink`. Phase "up": the server runs; phase "down": its postmaster and backends are
killed by pid for ``--down-s`` seconds while both maps keep taking keyframes. Then the server
restarts and the script waits until B's backlog is empty and checks that every keyframe of B
is in the fleet exactly once (one row per (robot, local_id)).

The encoder is left out (it is the same with or without a link), so the ratio shown is the
strict one: the map work alone, where any wait on the network would show most. Prints the
CPU model; run it with `nice -n 5` on a shared machine.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from fleet import cpu_name  # noqa: E402
from map import Generator  # noqa: E402

from dad_ros.mapping.descriptor_map import DescriptorMap  # noqa: E402
from dad_ros.mapping.fleet_link import FleetLink  # noqa: E402
from dad_ros.mapping.postgres import PostgresMap  # noqa: E402
from dad_ros.mapping.selector_config import SelectorConfig  # noqa: E402
from dad_ros.mapping.server import PgServer  # noqa: E402
from dad_ros.mapping.sync import sync_map  # noqa: E402
from dad_ros.pipeline.fleet import cross_robot_candidates  # noqa: E402


def keyframe(m: DescriptorMap, link: FleetLink | None, x: np.ndarray, stamp: float,
             features: bytes, selector: SelectorConfig) -> float:
    """The node's map work for one keyframe (seconds): what encode -> publish adds to encode."""
    t0 = time.perf_counter()
    m.search(x, k=selector.top_k, max_stamp=stamp - selector.exclude_recent_s)
    cross_robot_candidates(link, x, stamp, -1, selector)
    m.add(x, stamp, attachments={'features': features})
    if link is not None:
        link.notify()
    return time.perf_counter() - t0


def phase(maps: dict[str, DescriptorMap], link: FleetLink, gen: Generator, start: int,
          seconds: float, period: float, selector: SelectorConfig) -> dict[str, list[float]]:
    """Keyframes every ``period`` s for ``seconds``, alternating L and B; times per map."""
    rng = np.random.default_rng(start)
    times: dict[str, list[float]] = {'L': [], 'B': []}
    end = time.monotonic() + seconds
    i = start
    while time.monotonic() < end:
        x = gen.chunk(i, 1)[0]
        features = rng.bytes(300_000)
        for name in ('L', 'B') if i % 2 else ('B', 'L'):
            times[name].append(keyframe(maps[name], link if name == 'B' else None, x,
                                        float(i), features, selector))
        i += 1
        time.sleep(period)
    return times


def summary(label: str, times: dict[str, list[float]]) -> None:
    p = {name: (1000 * np.percentile(t, 50), 1000 * np.percentile(t, 99))
         for name, t in times.items()}
    print(f'{label}: {len(times["B"])} keyframes each; local only p50 {p["L"][0]:.1f} ms, p99 '
          f'{p["L"][1]:.1f} ms; with the link p50 {p["B"][0]:.1f} ms, p99 {p["B"][1]:.1f} ms; '
          f'p99 ratio {p["B"][1] / p["L"][1]:.2f}')


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('--dim', type=int, default=8448, help='descriptor dimension')
    parser.add_argument('--other', type=int, default=2000, help="robot a's keyframes")
    parser.add_argument('--up-s', type=float, default=30.0, help='phase with the server up')
    parser.add_argument('--down-s', type=float, default=60.0, help='server killed this long')
    parser.add_argument('--period', type=float, default=0.2, help='keyframe interval (s)')
    args = parser.parse_args()
    print(f'CPU: {cpu_name()}; {args.dim}-d, 300 kB features per keyframe, robot a holds '
          f'{args.other} keyframes')
    root = Path(tempfile.mkdtemp(prefix='dad_ros_offline_'))
    pg_root = Path(tempfile.mkdtemp(prefix='dad_ros_offline_pg_'))
    server = PgServer(pg_root)
    server.init()
    uri = server.start()
    gen = Generator(args.dim)
    selector = SelectorConfig()
    try:
        with DescriptorMap.open(root / 'a', dim=args.dim, fingerprint='bench') as a:
            a.add_many(gen.chunk(0, args.other), np.arange(args.other, dtype=np.float64))
        sync_map(root / 'a', uri, 'a', download=False)
        with DescriptorMap.open(root / 'L', dim=args.dim, fingerprint='bench') as local, \
                DescriptorMap.open(root / 'B', dim=args.dim, fingerprint='bench') as mine:
            link = FleetLink(mine, uri, 'b', period=2.0)
            link.start()
            try:
                deadline = time.monotonic() + 120
                while link.codes is None or len(link.codes) < args.other:
                    if time.monotonic() > deadline:
                        raise SystemExit(f'no codes downloaded: {link.state()}')
                    time.sleep(0.2)
                maps = {'L': local, 'B': mine}
                summary('server up', phase(maps, link, gen, 10**6, args.up_s, args.period,
                                           selector))
                server.kill()
                summary(f'server killed {args.down_s:.0f} s',
                        phase(maps, link, gen, 2 * 10**6, args.down_s, args.period, selector))
                state = link.state()
                print(f'while down: {state.link}, backlog {state.backlog}')
                t0 = time.perf_counter()
                server.start()
                while link.state().backlog != 0:
                    time.sleep(0.1)
                print(f'after the restart: backlog 0 in {time.perf_counter() - t0:.1f} s')
            finally:
                link.stop()
            ids = mine.ids()
        with PostgresMap.open(uri, readonly=True) as fleet:
            rows = fleet._conn.execute(
                "SELECT local_id, count(*) FROM keyframes WHERE robot = 'b' GROUP BY local_id"
            ).fetchall()
        counts = {int(r[0]): int(r[1]) for r in rows}
        once = sorted(counts) == ids and set(counts.values()) == {1}
        print(f'{len(ids)} keyframes of b, {len(counts)} in the fleet, each exactly once: {once}')
    finally:
        server.stop()
        subprocess.run(['rm', '-rf', str(root), str(pg_root)], check=False)
    return 0


if __name__ == '__main__':
    sys.exit(main())
