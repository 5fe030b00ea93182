"""Two robots, one forest, one server: cross-robot retrieval through the nodes' sync threads.

Two traversals of one forest: the places are bench/map.py's structured descriptors (routes in
a 64-d latent space embedded in ``--dim``); robot a and robot b each see every place with
their own noise (another day, another camera pose), b in reverse order. Each robot writes its
own embedded map and syncs it to one bundled PostgreSQL through `FleetLink`, the thread
vpr_node runs with ``fleet_uri`` (two map writers on one server). Then, for each of b's
keyframes, the cross-robot top-1 among a's keyframes is found four ways and compared:

* exact: numpy inner products over a's full descriptors (the reference);
* offline: the codes b's link downloaded (`FleetCodes.search`, no network);
* re-ranked: that code shortlist (``--shortlist``) re-scored on the candidates' full
  descriptors, which a node with a link would fetch for its candidates only;
* server: `PostgresMap.search(..., robots=['a'])` (HNSW/code shortlist + exact re-rank).

A loop (the re-ranked best) is accepted when its exact score reaches ``--min-score``; it is
wrong when it names another place than the one b saw (more than ``--tolerance`` places away
along the route). This verifies against ground truth, not geometry: the synthetic run has no
images, so the features/RANSAC step is not in it.
Prints the CPU model and the figures; run it with `nice -n 5` on a shared machine.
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
from map import CHUNK, Generator  # noqa: E402

from dad_ros.mapping.descriptor_map import DescriptorMap  # noqa: E402
from dad_ros.mapping.fleet_link import FleetLink  # noqa: E402
from dad_ros.mapping.postgres import PostgresMap  # noqa: E402
from dad_ros.mapping.server import PgServer  # noqa: E402


def places(gen: Generator, n: int) -> np.ndarray:
    """The forest: ``n`` place descriptors (unit rows)."""
    return np.concatenate([gen.chunk(s, min(CHUNK, n - s)) for s in range(0, n, CHUNK)])


def traversal(forest: np.ndarray, noise: float, seed: int) -> np.ndarray:
    """One robot's view of every place: the place plus its own isotropic noise, unit rows."""
    rng = np.random.default_rng(seed)
    x = forest + rng.standard_normal(forest.shape, dtype=np.float32) * (
        noise / np.sqrt(forest.shape[1]))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def write_robot(path: Path, x: np.ndarray, order: np.ndarray) -> list[int]:
    """The robot's embedded map, one keyframe per place in its travel order; ids by place."""
    with DescriptorMap.open(path, dim=x.shape[1], fingerprint='bench',
                            preprocessing={'bench': 'two robots'}) as m:
        ids = m.add_many(x[order], np.arange(len(order), dtype=np.float64),
                         poses=[[float(p), 0, 0, 0, 0, 0, 1] for p in order])
    by_place = np.empty(len(order), dtype=np.int64)
    by_place[order] = ids
    return list(by_place)


def sync_both(maps: dict[str, Path], uri: str, timeout: float) -> tuple[dict[str, FleetLink],
                                                                        dict[str, DescriptorMap],
                                                                        float]:
    """Start a link per robot (reopened writable, as a node holds its map); wait for both."""
    opened = {r: DescriptorMap.open(p, fingerprint='bench') for r, p in maps.items()}
    links = {r: FleetLink(m, uri, r, period=0.2) for r, m in opened.items()}
    start = time.perf_counter()
    for link in links.values():
        link.start()
    deadline = time.monotonic() + timeout

    def done() -> bool:
        states = {r: link.state() for r, link in links.items()}
        return all(s.backlog == 0 for s in states.values()) and all(
            link.codes is not None and len(link.codes) == len(opened[other])
            for r, link in links.items() for other in links if other != r)

    while not done():
        if time.monotonic() > deadline:
            msg = f'sync did not finish in {timeout:.0f} s: {[k.state() for k in links.values()]}'
            raise SystemExit(msg)
        time.sleep(0.2)
    return links, opened, time.perf_counter() - start


def agreement(b: np.ndarray, a: np.ndarray, a_ids: list[int], link: FleetLink, uri: str,
              fleet_ids: dict[int, int], min_score: float, tolerance: int,
              shortlist: int) -> dict[str, float]:
    """Cross-robot top-1 of each of b's keyframes: offline codes, re-ranked, server vs exact."""
    codes = link.codes
    assert codes is not None
    exact_place = np.argmax(b @ a.T, axis=1)
    place_of = {key: place for place, key in enumerate(a_ids)}
    offline_ok = rerank_ok = server_ok = accepted = wrong = 0
    server_ms = []
    with PostgresMap.open(uri, readonly=True) as fleet:
        for place, q in enumerate(b):
            want = a_ids[int(exact_place[place])]
            found = codes.search(q, shortlist, -1.0, query_id=place, query_stamp=0.0,
                                 query_robot='b', query_session=-1)
            offline_ok += bool(found) and found[0].match_id == want
            t0 = time.perf_counter()
            hits = fleet.search(q, 1, robots=['a'])
            server_ms.append(1000 * (time.perf_counter() - t0))
            server_ok += bool(hits) and fleet_ids.get(hits[0].id) == want
            if not found:
                continue
            # with a link: the code shortlist re-ranked on the full descriptors fetched for it
            rows = [place_of[c.match_id] for c in found]
            scores = a[rows] @ q
            best = rows[int(np.argmax(scores))]
            rerank_ok += a_ids[best] == want
            if float(scores.max()) >= min_score:
                accepted += 1
                wrong += abs(best - place) > tolerance
    n = len(b)
    return {'offline_top1': offline_ok / n, 'rerank_top1': rerank_ok / n,
            'server_top1': server_ok / n, 'accepted': accepted, 'wrong': wrong, 'revisits': n,
            'server_p50_ms': float(np.median(server_ms)),
            'exact_p50_score': float(np.median(np.max(b @ a.T, axis=1)))}


def local_ids_by_fleet_id(uri: str, robot: str) -> dict[int, int]:
    """Fleet id -> the robot's embedded-map id (what the offline candidates name)."""
    with PostgresMap.open(uri, readonly=True) as fleet:
        rows = fleet._conn.execute('SELECT id, local_id FROM keyframes WHERE robot = %s',
                                   (robot,)).fetchall()
    return {int(r[0]): int(r[1]) for r in rows}


def report(label: str, row: dict[str, float]) -> None:
    print(f'{label}: cross-robot top-1 agreement with exact: offline codes '
          f'{100 * row["offline_top1"]:.1f} %, codes + exact re-rank '
          f'{100 * row["rerank_top1"]:.1f} %, server {100 * row["server_top1"]:.1f} % '
          f'(p50 {row["server_p50_ms"]:.1f} ms); loops accepted {row["accepted"]} of '
          f'{row["revisits"]} revisits, wrong {row["wrong"]} (median exact top-1 score '
          f'{row["exact_p50_score"]:.2f})')


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('--places', type=int, default=1000, help='places in the forest')
    parser.add_argument('--dim', type=int, default=8448, help='descriptor dimension')
    parser.add_argument('--noise', type=float, default=0.6, help="each robot's view noise")
    parser.add_argument('--min-score', type=float, default=0.6, help='loop acceptance score')
    parser.add_argument('--tolerance', type=int, default=2, help='places counted as the same')
    parser.add_argument('--shortlist', type=int, default=10,
                        help='code candidates re-ranked on their full descriptors')
    parser.add_argument('--timeout', type=float, default=900.0, help='sync time limit (s)')
    args = parser.parse_args()
    print(f'CPU: {cpu_name()}; {args.places} places x {args.dim}-d, two robots')
    root = Path(tempfile.mkdtemp(prefix='dad_ros_two_robots_'))
    pg_root = Path(tempfile.mkdtemp(prefix='dad_ros_two_robots_pg_'))
    server = PgServer(pg_root)  # init gives this directory to the server user
    server.init()
    uri = server.start()
    links: dict[str, FleetLink] = {}
    opened: dict[str, DescriptorMap] = {}
    try:
        forest = places(Generator(args.dim), args.places)
        a, b = traversal(forest, args.noise, 1), traversal(forest, args.noise, 2)
        a_ids = write_robot(root / 'a', a, np.arange(args.places))
        write_robot(root / 'b', b, np.arange(args.places)[::-1])
        links, opened, sync_s = sync_both({'a': root / 'a', 'b': root / 'b'}, uri, args.timeout)
        print(f'sync: {2 * args.places} keyframes up and both robots\' codes down in '
              f'{sync_s:.1f} s ({2 * args.places / sync_s:.0f} keyframes/s)')
        fleet_ids = local_ids_by_fleet_id(uri, 'a')
        report('seeded projection', agreement(b, a, a_ids, links['b'], uri, fleet_ids,
                                              args.min_score, args.tolerance, args.shortlist))
        with PostgresMap.open(uri, args.dim, robot='operator', session=False) as fleet:
            t0 = time.perf_counter()
            fleet.refit_projection()
            refit_s = time.perf_counter() - t0
        version = PostgresMap.open(uri, readonly=True)
        want = version.projection.version
        version.close()
        links['b'].notify()
        deadline = time.monotonic() + args.timeout
        while (links['b'].codes is None or links['b'].codes.projection.version != want):
            if time.monotonic() > deadline:
                raise SystemExit('the link did not download the refitted codes')
            time.sleep(0.2)
        print(f'fleet PCA refit + recode + index: {refit_s:.1f} s')
        report('fleet PCA', agreement(b, a, a_ids, links['b'], uri, fleet_ids,
                                      args.min_score, args.tolerance, args.shortlist))
    finally:
        for link in links.values():
            link.stop()
        for m in opened.values():
            m.close()
        server.stop()
        subprocess.run(['rm', '-rf', str(root), str(pg_root)], check=False)
    return 0


if __name__ == '__main__':
    sys.exit(main())
