"""Descriptor map speed: insert rate, query latency, memory/disk per keyframe, ANN agreement.

Descriptors are synthetic but shaped like real ones: keyframes lie along smooth routes in a
low-dimensional latent space (consecutive keyframes are similar, as on a robot trajectory),
embedded in the full dimension plus isotropic noise, then L2-normalised. Queries are noisy
copies of stored keyframes (a revisit sees the same place differently). Random unit vectors
would be a pathological case for any approximate index (no structure to exploit) and are not
what a VPR model produces.

The exact path is measured in the same run as the baseline, and the approximate path's
recall@1 agreement is the fraction of queries whose top match equals exact search's top match.

The attachment section stores a keyframe's local features (an opaque blob of ``--attach-kb``)
with each keyframe and compares, in the same run, the insert rate and the search latency of a
map with attachments against one without (search must not read them).

Usage: python bench/map.py [--sizes 1000 10000 100000] [--dim 8448] [--queries 200]
       [--attach-count 500] [--attach-kb 300]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

CHUNK = 2000


class Generator:
    """Deterministic clustered descriptors, produced chunk by chunk (100k x 8448 is 3.4 GB)."""

    def __init__(self, dim: int, seed: int = 0, latent: int = 64, route: int = 500,
                 noise: float = 0.5) -> None:
        rng = np.random.default_rng(seed)
        self.dim, self.seed, self.route, self.noise = dim, seed, route, noise
        self.latent = latent
        self.basis = (rng.standard_normal((latent, dim)) / np.sqrt(latent)).astype(np.float32)

    def chunk(self, start: int, count: int) -> np.ndarray:
        """Rows [start, start + count) of the stream, float32 unit vectors."""
        out = np.empty((count, self.dim), dtype=np.float32)
        rows = np.arange(start, start + count)
        routes = rows // self.route
        latent = np.empty((count, self.latent), dtype=np.float32)
        for r in np.unique(routes):
            rng = np.random.default_rng([self.seed, int(r)])
            origin = rng.standard_normal(self.latent)
            walk = np.cumsum(rng.standard_normal((self.route, self.latent)) * 0.08, axis=0)
            sel = routes == r
            latent[sel] = (origin + walk[rows[sel] % self.route]).astype(np.float32)
        rng = np.random.default_rng([self.seed, 10**6 + start])
        noise = rng.standard_normal((count, self.dim), dtype=np.float32)
        out[:] = latent @ self.basis
        out /= np.linalg.norm(out, axis=1, keepdims=True)
        out += noise * (self.noise / np.sqrt(self.dim))
        out /= np.linalg.norm(out, axis=1, keepdims=True)
        return out

    def queries(self, n_total: int, count: int) -> tuple[np.ndarray, np.ndarray]:
        """Noisy copies of ``count`` random stored rows: (queries, source row indices)."""
        rng = np.random.default_rng([self.seed, 7])
        src = np.sort(rng.choice(n_total, size=count, replace=False))
        base = np.empty((count, self.dim), dtype=np.float32)
        for block in np.unique(src // CHUNK):
            start = int(block) * CHUNK
            rows = self.chunk(start, min(CHUNK, n_total - start))
            sel = src // CHUNK == block
            base[sel] = rows[src[sel] - start]
        noise = rng.standard_normal(base.shape, dtype=np.float32)
        q = base + noise * (0.6 / np.sqrt(self.dim))
        return (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32), src


def exact_top1(gen: Generator, n: int, queries: np.ndarray) -> np.ndarray:
    """Ground-truth top-1 row per query by streaming the whole collection."""
    best = np.full(len(queries), -np.inf)
    arg = np.zeros(len(queries), dtype=np.int64)
    for start in range(0, n, CHUNK):
        block = gen.chunk(start, min(CHUNK, n - start))
        scores = queries @ block.T
        top = scores.argmax(axis=1)
        val = scores[np.arange(len(queries)), top]
        better = val > best
        best[better] = val[better]
        arg[better] = top[better] + start
    return arg


def latency(fn, queries: np.ndarray) -> tuple[float, float, list]:
    times, results = [], []
    for q in queries:
        t0 = time.perf_counter()
        results.append(fn(q))
        times.append((time.perf_counter() - t0) * 1000)
    times.sort()
    return statistics.median(times), times[min(len(times) - 1, int(0.99 * len(times)))], results


def rss_mb() -> float:
    import psutil

    return psutil.Process().memory_info().rss / 2**20


def disk_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.iterdir() if p.is_file())


def bench_inserts(root: Path, dim: int, gen: Generator, count: int) -> dict[str, float]:
    from dad_ros.mapping import DescriptorMap, MapOptions

    data = gen.chunk(0, count)
    rates = {}
    for sync in ('full', 'normal'):
        path = root / f'insert-{sync}'
        with DescriptorMap.open(path, dim=dim, options=MapOptions(synchronous=sync)) as m:
            t0 = time.perf_counter()
            for i, vec in enumerate(data):
                m.add(vec, float(i), pose=(i, 0, 0, 0, 0, 0, 1))
            rates[f'add() synchronous={sync}'] = count / (time.perf_counter() - t0)
        shutil.rmtree(path)
    return rates


def bench_attachments(root: Path, dim: int, gen: Generator, count: int, size: int,
                      n_queries: int, threads: int) -> dict[str, dict[str, float]]:
    """Same keyframes with and without a ``size``-byte attachment each, measured in one run.

    The two maps are open side by side and every add and query alternates between them, so a
    change of load on the shared machine hits both alike. Per variant: single-``add`` rates
    (full and normal sync), then search p50/p99 with the exact scan and with the approximate
    index (whose re-rank reads descriptor blobs from SQLite, the path a bigger file could
    slow down), and the time to read one attachment back.
    """
    from dad_ros.mapping import DescriptorMap, IndexConfig, MapOptions

    data = gen.chunk(0, count)
    rng = np.random.default_rng(3)
    pool = [rng.bytes(size) for _ in range(16)]  # incompressible, like SIFT descriptors
    queries, _ = gen.queries(count, min(n_queries, count))
    exact = IndexConfig(approximate_above=None, threads=threads)
    approx = IndexConfig(approximate_above=1, threads=threads)
    variants = ('none', 'attached')
    rows: dict[str, dict[str, float]] = {v: {} for v in variants}
    for sync in ('full', 'normal'):
        options = MapOptions(index=exact, synchronous=sync)
        maps = {v: DescriptorMap.open(root / f'attach-{v}-{sync}', dim=dim, options=options)
                for v in variants}
        spent = dict.fromkeys(variants, 0.0)
        for i, vec in enumerate(data):
            for v in variants:
                extra = {'features': pool[i % len(pool)]} if v == 'attached' else None
                t0 = time.perf_counter()
                maps[v].add(vec, float(i), attachments=extra)
                spent[v] += time.perf_counter() - t0
        for v in variants:
            maps[v].close()
            rows[v][f'add_{sync}'] = count / spent[v]
    paths = {v: root / f'attach-{v}-normal' for v in variants}
    for v in variants:
        rows[v]['disk_mb'] = disk_bytes(paths[v]) / 2**20
    for name, config in (('exact', exact), ('approx', approx)):
        maps = {v: DescriptorMap.open(paths[v], options=MapOptions(index=config))
                for v in variants}
        times: dict[str, list[float]] = {v: [] for v in variants}
        for v in variants:
            maps[v].search(queries[0], 1)
        for q in queries:
            for v in variants:
                t0 = time.perf_counter()
                maps[v].search(q, 5)
                times[v].append((time.perf_counter() - t0) * 1000)
        for v in variants:
            ordered = sorted(times[v])
            rows[v][f'{name}_p50'] = statistics.median(ordered)
            rows[v][f'{name}_p99'] = ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))]
        if name == 'exact':
            m = maps['attached']
            keys = np.array(m.ids())[::max(1, count // len(queries))]
            p50, p99, _ = latency(lambda k, m=m: m.attachment(int(k), 'features'), keys)
            rows['attached']['read_p50'], rows['attached']['read_p99'] = p50, p99
        for v in variants:
            maps[v].close()
    for sync in ('full', 'normal'):
        for v in variants:
            shutil.rmtree(root / f'attach-{v}-{sync}')
    return rows


def print_attachments(rows: dict[str, dict[str, float]], count: int, size: int) -> None:
    none, att = rows['none'], rows['attached']
    print(f'\n# attachments: {count} keyframes, one {size // 1000} kB blob each vs none '
          '(same run)')
    print('| measure | no attachment | with attachment | ratio |')
    print('|---|---|---|---|')
    for key, label, unit in (('add_full', 'add() synchronous=full', '/s'),
                             ('add_normal', 'add() synchronous=normal', '/s'),
                             ('exact_p50', 'search k=5 exact p50', ' ms'),
                             ('exact_p99', 'search k=5 exact p99', ' ms'),
                             ('approx_p50', 'search k=5 approx p50', ' ms'),
                             ('approx_p99', 'search k=5 approx p99', ' ms'),
                             ('disk_mb', 'disk', ' MB')):
        print(f'| {label} | {none[key]:.2f}{unit} | {att[key]:.2f}{unit} | '
              f'{att[key] / none[key]:.2f} |')
    print(f"attachment() read of one {size // 1000} kB blob: p50 {att['read_p50']:.2f} ms, "
          f"p99 {att['read_p99']:.2f} ms", flush=True)


def bench_size(root: Path, n: int, dim: int, gen: Generator, n_queries: int, args) -> dict:
    from dad_ros.mapping import DescriptorMap, IndexConfig, MapOptions

    path = root / f'map-{n}'
    exact_cfg = IndexConfig(approximate_above=None, threads=args.threads)
    approx_cfg = IndexConfig(approximate_above=1, method=args.method, pca_dim=args.pca_dim,
                             rerank=args.rerank, ef_search=args.ef_search, hnsw_m=args.hnsw_m,
                             threads=args.threads)
    t0 = time.perf_counter()
    with DescriptorMap.open(path, dim=dim,
                            options=MapOptions(index=exact_cfg, synchronous='normal')) as m:
        for start in range(0, n, CHUNK):
            block = gen.chunk(start, min(CHUNK, n - start))
            stamps = np.arange(start, start + len(block), dtype=np.float64)
            m.add_many(block, stamps)
    bulk_s = time.perf_counter() - t0
    queries, src = gen.queries(n, n_queries)
    truth = exact_top1(gen, n, queries) + 1  # map ids start at 1 in insertion order
    row = {'n': n, 'bulk_insert_per_s': n / bulk_s}

    before = rss_mb()
    t0 = time.perf_counter()
    with DescriptorMap.open_readonly(path, index=exact_cfg) as m:
        m.index_kind  # noqa: B018 - a read-only map builds its index on first use
        row['exact_open_s'] = time.perf_counter() - t0
        row['exact_rss_mb'] = rss_mb() - before
        p50, p99, res = latency(lambda q: m.search(q, 1), queries[: min(50, n_queries)])
        row['exact_p50_ms'], row['exact_p99_ms'] = p50, p99
        ids = np.array([r[0].id for r in res])
        row['exact_agree'] = float(np.mean(ids == truth[: len(ids)]))
    del m

    before = rss_mb()
    t0 = time.perf_counter()
    with DescriptorMap.open(path, options=MapOptions(index=approx_cfg)) as m:  # builds, saves
        row['build_s'] = time.perf_counter() - t0
        row['index_mem_per_kf'] = m.stats()['index']['memory_bytes'] / n
        m.search(queries[0], 1)
        p50, p99, res = latency(lambda q: m.search(q, 1), queries)
        row['approx_p50_ms'], row['approx_p99_ms'] = p50, p99
        ids = np.array([r[0].id for r in res])
        row['agree'] = float(np.mean(ids == truth))
        row['self_hit'] = float(np.mean(ids == src + 1))
    t0 = time.perf_counter()
    with DescriptorMap.open(path, options=MapOptions(index=approx_cfg)) as m:
        row['reopen_s'] = time.perf_counter() - t0
        row['approx_rss_mb'] = rss_mb() - before
    row['disk_per_kf'] = disk_bytes(path) / n
    if not args.keep:
        shutil.rmtree(path)
    return row


def bench_online(root: Path, n: int, online: int, dim: int, gen: Generator, args) -> dict:
    """The robot case: after the index exists, keyframes arrive one by one in route order."""
    from dad_ros.mapping import DescriptorMap, IndexConfig, MapOptions

    path = root / f'online-{n}'
    config = IndexConfig(approximate_above=n, method=args.method, pca_dim=args.pca_dim,
                         rerank=args.rerank, ef_search=args.ef_search, hnsw_m=args.hnsw_m,
                         threads=args.threads)
    total = n + online
    with DescriptorMap.open(path, dim=dim,
                            options=MapOptions(index=config, synchronous='normal')) as m:
        for start in range(0, n, CHUNK):
            block = gen.chunk(start, min(CHUNK, n - start))
            m.add_many(block, np.arange(start, start + len(block), dtype=np.float64))
        t0 = time.perf_counter()
        for start in range(n, total, CHUNK):
            block = gen.chunk(start, min(CHUNK, total - start))
            for i, vec in enumerate(block):
                m.add(vec, float(start + i))
        rate = online / (time.perf_counter() - t0)
        queries, src = gen.queries(total, min(args.queries, total))
        late = src >= n
        truth = exact_top1(gen, total, queries) + 1
        ids = np.array([m.search(q, 1)[0].id for q in queries])
    shutil.rmtree(path)
    return {'rate': rate, 'agree': float(np.mean(ids == truth)),
            'agree_online': float(np.mean(ids[late] == truth[late])), 'online_queries':
            int(late.sum())}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('--sizes', type=int, nargs='*', default=[1000, 10000, 100000],
                        help='map sizes (keyframes) to measure (none: skip the size table)')
    parser.add_argument('--dim', type=int, default=8448, help='descriptor dimension')
    parser.add_argument('--queries', type=int, default=200, help='queries per size')
    parser.add_argument('--inserts', type=int, default=300, help='single durable adds timed')
    parser.add_argument('--method', default='pca-sq8', choices=('pca-sq8', 'pca-flat', 'hnsw'),
                        help='approximate index')
    parser.add_argument('--pca-dim', type=int, default=128, help='PCA dimension')
    parser.add_argument('--rerank', type=int, default=64, help='exact re-rank shortlist')
    parser.add_argument('--ef-search', type=int, default=128, help='HNSW efSearch')
    parser.add_argument('--hnsw-m', type=int, default=32, help='HNSW degree')
    parser.add_argument('--threads', type=int, default=2, help='faiss threads')
    parser.add_argument('--online', type=int, default=0,
                        help='after a map of the first size, add this many keyframes one by '
                        'one in route order and measure agreement on them (0: skip)')
    parser.add_argument('--attach-count', type=int, default=500,
                        help='keyframes of the attachment comparison (0: skip it)')
    parser.add_argument('--attach-kb', type=int, default=300,
                        help='attachment size per keyframe in kB (SIFT features: about 300)')
    parser.add_argument('--dir', default=None, help='scratch directory (default: a temp dir)')
    parser.add_argument('--keep', action='store_true', help='keep the maps written')
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix='dad_map_bench_', dir=args.dir))
    gen = Generator(args.dim)
    print(f'# descriptor map bench: dim {args.dim}, {os.cpu_count()} cpus, faiss threads '
          f'{args.threads}, approximate = PCA-{args.pca_dim} {args.method} + exact re-rank of '
          f'{args.rerank}')
    try:
        for name, rate in bench_inserts(root, args.dim, gen, args.inserts).items():
            print(f'insert rate, {name}: {rate:.0f} keyframes/s')
        if args.attach_count:
            size = args.attach_kb * 1000
            print_attachments(bench_attachments(root, args.dim, gen, args.attach_count, size,
                                                args.queries, args.threads),
                              args.attach_count, size)
        if not args.sizes:
            return 0
        header = ('| keyframes | bulk insert/s | exact p50 ms | exact p99 ms | approx p50 ms | '
                  'approx p99 ms | speed-up | agreement R@1 | build s | reopen s | '
                  'index B/kf | disk B/kf | RSS exact MB | RSS approx MB |')
        print(header)
        print('|' + '---|' * (header.count('|') - 1))
        for n in args.sizes:
            r = bench_size(root, n, args.dim, gen, min(args.queries, n), args)
            print(f"| {n} | {r['bulk_insert_per_s']:.0f} | {r['exact_p50_ms']:.1f} | "
                  f"{r['exact_p99_ms']:.1f} | {r['approx_p50_ms']:.2f} | "
                  f"{r['approx_p99_ms']:.2f} | {r['exact_p50_ms'] / r['approx_p50_ms']:.1f}x | "
                  f"{100 * r['agree']:.1f}% | {r['build_s']:.1f} | {r['reopen_s']:.2f} | "
                  f"{r['index_mem_per_kf']:.0f} | {r['disk_per_kf']:.0f} | "
                  f"{r['exact_rss_mb']:.0f} | {r['approx_rss_mb']:.0f} |", flush=True)
            if r['exact_agree'] < 1.0:
                print(f"  warning: the exact path agreed with brute force on only "
                      f"{100 * r['exact_agree']:.1f}% of queries")
        if args.online:
            n = args.sizes[0]
            r = bench_online(root, n, args.online, args.dim, gen, args)
            print(f"online: {args.online} single adds after a {n}-keyframe {args.method} "
                  f"index: {r['rate']:.0f} adds/s; agreement R@1 {100 * r['agree']:.1f}% "
                  f"overall, {100 * r['agree_online']:.1f}% on the {r['online_queries']} "
                  'queries of online keyframes')
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
