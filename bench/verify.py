"""Geometric verification on generated RGB-D pairs: the held-out table, latency, tuning.

Default: renders the held-out seeds (`dad_ros.sim.pairs.HELDOUT_SEEDS`, never used for
tuning), extracts SIFT features once per image (timed), verifies every pair with the default
VerifyConfig and prints recall within 0.2 m / 2 deg, false accepts, wrong loops, NEES median
and fraction under chi2(6)'s 95 % bound, rejection reasons, then the latency of one
verification (match + RANSAC + checks, features precomputed) against the encoder's time per
frame (ViT-B/14 SALAD at 322 px, random weights, batch 1, fp32 and bf16 autocast), measured
interleaved in the same run. Ratios, not absolute times, are the figures to compare.

`--tune`: the same on the tuning seeds, plus the threshold sweep and the covariance factor
calibration that chose VerifyConfig's defaults.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import pickle
import statistics
import sys
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from dad_ros.sim import pairs as gen
from dad_ros.sim.calibration import TAIL_QUANTILE, calibrate_tail
from dad_ros.sim.evaluate import (
    CHI2_6_P95,
    PairFeatures,
    PairRecord,
    calibrate_inflation,
    evaluate,
    extract_pairs,
    record,
    summarise,
)
from dad_ros.verify import VerifyConfig, verify
from dad_ros.verify.estimate import (
    Verification,
    accept,
    calibrated_covariance,
    choose,
    hypotheses,
    inlier_spread,
)


def _seeds(text: str) -> dict[str, tuple[int, ...]]:
    """`forest=51,52,53;plantation=61,62,63` -> {'forest': (51, 52, 53), ...}."""
    out = {}
    for item in filter(None, text.split(';')):
        layout, _, values = item.partition('=')
        out[layout.strip()] = tuple(int(v) for v in values.split(','))
    return out


def _size(text: str) -> tuple[int, int]:
    w, h = (int(v) for v in text.lower().split('x'))
    return w, h


def _row(name: str, records: Sequence[PairRecord]) -> str:
    s = summarise(records)
    if not records:
        return f'| {name} | 0 | | | | | | |'
    recall = f'{s["recovered"]}/{s["true"]} ({100 * s["recall"]:.0f} %)' if s['true'] else '-'
    nees = (f'{s["nees_median"]:.2f}' if math.isfinite(s['nees_median']) else '-')
    frac = (f'{100 * s["nees_below_p95"]:.0f} %' if math.isfinite(s['nees_below_p95'])
            else '-')
    return (f'| {name} | {s["pairs"]} | {recall} | {s["outside_tolerance"]} | '
            f'{s["wrong_loops"]} | {s["false_accepts"]}/{s["false"]} | {nees} | {frac} |')


def table(records: Sequence[PairRecord]) -> str:
    """Markdown table: overall and by layout, appearance, distance and yaw."""
    lines = ['| subset | pairs | recovered (0.2 m, 2 deg) | accepted, outside | wrong loops '
             '(> 0.5 m / 5 deg) | false accepts | NEES median | NEES < 12.59 |',
             '|---|---|---|---|---|---|---|---|', _row('all', records)]
    for layout in ('forest', 'plantation'):
        lines.append(_row(layout, [r for r in records if r.spec.layout == layout]))
    true = [r for r in records if r.spec.is_true]
    lines.append(_row('true, same appearance', [r for r in true if r.spec.same_look]))
    lines.append(_row('true, other traversal\'s appearance',
                      [r for r in true if not r.spec.same_look]))
    for lo, hi in ((0.5, 1.5), (1.5, 2.5), (2.5, 4.01)):
        lines.append(_row(f'true, {lo}-{min(hi, 4.0)} m',
                          [r for r in true if lo <= r.spec.distance() < hi]))
    for lo, hi in ((0, 10), (10, 20), (20, 30.01)):
        lines.append(_row(f'true, yaw {lo}-{min(hi, 30)} deg',
                          [r for r in true if lo <= r.spec.yaw_difference_deg() < hi]))
    for kind in ('far', 'alias'):
        lines.append(_row(f'false: {kind}', [r for r in records if r.spec.kind == kind]))
    return '\n'.join(lines)


def reasons(records: Sequence[PairRecord]) -> str:
    """Rejection reasons of true and of false pairs."""
    out = []
    for label, want in (('true pairs rejected', True), ('false pairs rejected', False)):
        counts = Counter(r.reason for r in records if r.spec.is_true == want and not r.accepted)
        out.append(f'{label}: ' + (', '.join(f'{k} {n}' for k, n in counts.most_common())
                                   or 'none'))
    return '\n'.join(out)


def _percentiles(values: Sequence[float]) -> str:
    return f'p50 {np.percentile(values, 50):.1f} ms, p95 {np.percentile(values, 95):.1f} ms'


def latency(features: Sequence[PairFeatures], config: VerifyConfig, rounds: int,
            threads: int) -> None:
    """Verification (features precomputed) vs the encoder, interleaved in the same run."""
    import torch

    from dad_ros.model import build_model

    torch.set_num_threads(threads)
    model = build_model('vitb14', seed=0)
    x = torch.rand(1, 3, 322, 322)
    d = torch.rand(1, 1, 322, 322)
    enc: dict[str, list[float]] = {'fp32': [], 'bf16': []}
    ver: list[float] = []
    with torch.inference_mode():
        model(x, d)  # warm-up
        with torch.autocast('cpu', dtype=torch.bfloat16):
            model(x, d)
        for _ in range(rounds):
            for name in enc:
                start = time.perf_counter()
                if name == 'bf16':
                    with torch.autocast('cpu', dtype=torch.bfloat16):
                        model(x, d)
                else:
                    model(x, d)
                enc[name].append((time.perf_counter() - start) * 1000)
            for item in features:
                start = time.perf_counter()
                verify(item.query, item.match, config)
                ver.append((time.perf_counter() - start) * 1000)
    extract = [t for item in features for t in item.extract_ms]
    p95 = float(np.percentile(ver, 95))
    print(f'\nlatency, {threads} thread(s), {rounds} rounds interleaved, {len(features)} pairs:')
    print(f'  SIFT extraction per image (separate, once per keyframe): {_percentiles(extract)}')
    print(f'  verification of one candidate (match + RANSAC + checks): {_percentiles(ver)}')
    for name, times in enc.items():
        med = statistics.median(times)
        print(f'  encoder ViT-B/14 SALAD 322 px batch 1, {name}: {med:.0f} ms/frame -> '
              f'verify p95 / encoder = {p95 / med:.2f} (target <= 0.5)')


GRID = {
    'min_inliers': (6, 8, 10, 12, 15, 20),
    'min_spread': (0.0, 0.01, 0.02, 0.03, 0.04, 0.05),
    'spread_trim': (0, 1, 2, 3, 4),
    'min_agree_fraction': (0.5, 0.6, 0.7, 0.8),
}


def _trimmed(pre: Sequence[tuple], trim: int) -> list[tuple]:
    """The estimates with their spread re-measured leaving out `trim` inliers."""
    out = []
    for spec, ests in pre:
        out.append((spec, [est if est.pixels is None else dataclasses.replace(
            est, spread=inlier_spread(est.pixels, spec.width, spec.height, trim))
            for est in ests]))
    return out


def _outcome(pre: Sequence[tuple], cfg: VerifyConfig) -> dict:
    recs = []
    for spec, ests in pre:
        est, reason = choose(ests, cfg)
        ok = reason is None
        cov = (calibrated_covariance(est.raw_covariance, cfg, est.method)
               if ok and est.raw_covariance is not None else None)
        result = Verification(ok, None if ok else 'rejected',
                              est.T_match_query if ok else None, cov, est)
        recs.append(record(spec, result, 0.0))
    return summarise(recs)


def sweep(features: Sequence[PairFeatures], base: VerifyConfig,
          ) -> tuple[VerifyConfig, list[tuple]]:
    """Acceptance thresholds by grid search on the tuning pairs; returns the chosen config.

    A setting is safe when it, each of its one-step-looser neighbours in the grid and the
    setting one step looser on every axis at once accept no false pair and no wrong loop (a
    margin: held-out data is never quite the tuning data; one axis at a time let the sweep pick
    8 inliers, leaving false pairs to the spread test alone). A setting at the loosest end of an
    axis has no looser neighbour there, so its margin is unchecked and it is not safe. Among
    safe settings: the most recovered pairs, then the stricter thresholds. Estimates are
    computed once; only the spread and acceptance are re-run.
    """
    loose = base.replace(min_inliers=4, min_spread=0.0, min_agree_fraction=0.0)
    pre = [(item.spec, list(hypotheses(item.query, item.match, loose))) for item in features]
    names = list(GRID)
    by_trim = {int(trim): _trimmed(pre, int(trim)) for trim in GRID['spread_trim']}
    index = {}
    for combo in np.ndindex(*(len(GRID[n]) for n in names)):
        setting = {n: GRID[n][i] for n, i in zip(names, combo, strict=True)}
        index[combo] = _outcome(by_trim[int(setting['spread_trim'])], base.replace(**setting))

    def bad(combo: tuple[int, ...]) -> int:
        s = index[combo]
        return s['false_accepts'] + s['wrong_loops']

    rows = []
    for combo, s in index.items():
        looser = [combo[:d] + (combo[d] - 1,) + combo[d + 1:] for d in range(len(combo))
                  if combo[d] > 0]
        if len(looser) == len(combo):
            looser.append(tuple(i - 1 for i in combo))  # every axis looser at once
        safe = (len(looser) == len(combo) + 1 and bad(combo) == 0
                and all(bad(c) == 0 for c in looser))
        rows.append((not safe, -s['recovered'], tuple(-i for i in combo), combo, s))
    rows.sort(key=lambda r: r[:3])
    print('\nsweep (tuning seeds): min_inliers, min_spread, spread_trim, min_agree -> '
          'recovered/true, outside tolerance, wrong loops, false accepts, safe; best 10:')
    for unsafe, _, _, combo, out in rows[:10]:
        values = [GRID[n][i] for n, i in zip(names, combo, strict=True)]
        print(f'  {values[0]:>3} {values[1]:.2f} {values[2]} {values[3]:.1f} -> '
              f'{out["recovered"]:>3}/{out["true"]} {out["outside_tolerance"]:>2} '
              f'{out["wrong_loops"]:>2} {out["false_accepts"]:>2} {"no" if unsafe else "yes"}')
    best = rows[0][3]
    chosen = base.replace(**{n: GRID[n][i] for n, i in zip(names, best, strict=True)})
    print('chosen: ' + ' '.join(f'{n}={getattr(chosen, n)}' for n in names))
    return chosen, pre


def calibrate_kabsch(pre: Sequence[tuple], cfg: VerifyConfig) -> float:
    """Kabsch's factor on every true pair whose Kabsch pose passes acceptance on its own.

    The fallback rarely decides a pair (PnP comes first), so it is calibrated as if it were
    the only estimator; that gives it enough pairs.
    """
    recs = []
    for spec, ests in pre:
        kab = next((e for e in ests if e.method == 'kabsch'), None)  # query -> match
        if kab is None:
            continue
        ok = accept(kab, cfg) is None
        recs.append(record(spec, Verification(ok, None, kab.T_match_query if ok else None,
                                              None, kab), 0.0))
    return calibrate_inflation(recs, cfg, 'kabsch')


def _features(specs: Sequence[gen.PairSpec], config: VerifyConfig,
              cache: Path | None) -> list[PairFeatures]:
    """Render and extract, or read the features a previous run pickled to `cache`."""
    if cache is not None and cache.exists():
        with cache.open('rb') as handle:
            features: list[PairFeatures] = pickle.load(handle)  # noqa: S301 (our own file)
        if [f.spec.id for f in features] != [s.id for s in specs]:
            raise SystemExit(f'{cache} holds other pairs than these seeds and sizes: delete it')
        return features
    features = extract_pairs(gen.render_all(specs, progress=True), config)
    if cache is not None:
        with cache.open('wb') as handle:
            pickle.dump(features, handle)
    return features


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument('--tune', action='store_true', help='tuning seeds + sweep + '
                        'covariance calibration instead of the held-out table')
    parser.add_argument('--true-per-seed', type=int, default=20, help='revisits per forest')
    parser.add_argument('--false-per-seed', type=int, default=10, help='false pairs per forest')
    parser.add_argument('--size', type=_size, default=(640, 480), help='image size WxH')
    parser.add_argument('--seeds', type=_seeds, default=None, metavar='LAYOUT=S,S;..',
                        help='other seeds than the held-out (or with --tune the tuning) ones, '
                        'e.g. a fresh set: "forest=51,52,53;plantation=61,62,63"')
    parser.add_argument('--rounds', type=int, default=3, help='latency rounds (encoder and '
                        'every verification, interleaved)')
    parser.add_argument('--threads', type=int, default=1, help='torch and OpenCV threads')
    parser.add_argument('--no-latency', action='store_true', help='skip the encoder timing')
    parser.add_argument('--features-cache', type=Path, default=None, metavar='FILE',
                        help='pickle of the extracted features: read when it exists (same '
                        'seeds and sizes are the caller\'s business), written otherwise')
    parser.add_argument('--style', choices=tuple(gen.STYLES), default='default',
                        help='pair generator style (`hard`: species, undergrowth, blur, '
                        'exposure, sensor noise, depth sensor models; dad_ros.sim.pairs)')
    parser.add_argument('--detect-without-depth', action='store_true',
                        help='VerifyConfig(detect_without_depth=True): SIFT in the whole image')
    parser.add_argument('--root-sift', action='store_true',
                        help='VerifyConfig(root_sift=True): RootSIFT matching')
    parser.add_argument('--calibrate', choices=('tail', 'median'), default='tail',
                        help='with --tune: the PnP covariance factor puts the 92nd percentile '
                        '(tail) or the median of the NEES on chi2(6)\'s')
    args = parser.parse_args()
    cv2.setNumThreads(args.threads)
    seeds = args.seeds or (gen.TUNING_SEEDS if args.tune else gen.HELDOUT_SEEDS)
    specs = gen.plan_set(seeds, args.true_per_seed, args.false_per_seed, size=args.size,
                         style=args.style)
    config = VerifyConfig(detect_without_depth=args.detect_without_depth,
                          root_sift=args.root_sift)
    print(f'{"tuning" if args.tune else "held-out"} seeds {dict(seeds)}, {len(specs)} pairs, '
          f'{args.size[0]}x{args.size[1]}, style {args.style}', file=sys.stderr)
    features = _features(specs, config, args.features_cache)
    if args.tune:
        chosen, pre = sweep(features, config)
        chosen_records = evaluate(features, chosen)
        pnp = (calibrate_tail(chosen_records, chosen) if args.calibrate == 'tail'
               else calibrate_inflation(chosen_records, chosen))
        factors = {
            'cov_inflation': round(pnp, 2),
            'kabsch_cov_inflation': round(calibrate_kabsch(pre, chosen), 2),
        }
        target = (f'{100 * TAIL_QUANTILE:.0f}th percentile of the NEES = chi2(6)\'s' if
                  args.calibrate == 'tail' else 'median NEES = 5.348')
        print(f'covariance factors (PnP: {target}; Kabsch: median, accepted true pairs): '
              + ', '.join(f'{k} = {v}' for k, v in factors.items()))
        config = chosen.replace(**factors)
    records = evaluate(features, config)
    print(f'\n{"tuning" if args.tune else "held-out"} pairs, '
          f'{args.size[0]}x{args.size[1]}, {args.true_per_seed} true + {args.false_per_seed} '
          f'false per forest, VerifyConfig{" (chosen)" if args.tune else "()"}:\n')
    print(table(records))
    print('\n' + reasons(records))
    for r in records:
        if r.spec.is_true and r.accepted and not (r.error_t <= 0.2 and r.error_r <= 2.0):
            print(f'accepted outside 0.2 m / 2 deg: {r.spec.id} {r.error_t:.3f} m '
                  f'{r.error_r:.2f} deg, {r.inliers} inliers ({r.method})')
    values = [r.nees for r in records if r.accepted and math.isfinite(r.nees)]
    if values:
        q = np.percentile(values, [25, 50, 75, 90, 95])
        print(f'NEES quartiles/90/95: {", ".join(f"{v:.1f}" for v in q)} (chi2(6): 3.45, '
              f'5.35, 7.84, 10.64, {CHI2_6_P95:.2f}); tail: {sum(v > CHI2_6_P95 for v in values)}'
              f' of {len(values)} above {CHI2_6_P95:.2f}, max {max(values):.1f}')
    if not args.no_latency:
        latency(features, config, args.rounds, args.threads)


if __name__ == '__main__':
    main()
