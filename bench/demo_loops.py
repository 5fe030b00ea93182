"""Why the demo's replay misses revisits, and what the node's levers buy, offline.

Why: a `make demo` replay takes minutes and answers for one setting. The node's map keeps every
keyframe's descriptor and SIFT features, so the same queries can be re-selected and re-verified
offline: each keyframe searches the keyframes inserted before it (as the node's selector does),
its candidates are verified best first until one is accepted, and the edges are judged against
the bag's ground truth with the package's scorer. For each revisit the node missed, it says
where the chance was lost: no candidate within verification reach (retrieval), or a
candidate there rejected (and why). Then it measures `top_k`, the selector's duplicate window
and the `VerifyConfig` options, with the verification p95 against the encoders' frame time in
the same process.

Run: `.venv/bin/python bench/demo_loops.py --demo demo_out` (after `make demo`); `--variant
name:field=value,...` adds settings (`top_k`, `duplicate_window_s`, `min_score` and any
`VerifyConfig` field).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt
import yaml

from dad_ros.eval.loops import scoring as lp
from dad_ros.eval.loops.settings import ScoringConfig
from dad_ros.eval.loops.trajectory import Trajectory, load_trajectory, map_keyframes
from dad_ros.mapping import DescriptorMap
from dad_ros.mapping.loop_closure import Candidate, CandidateSelector
from dad_ros.mapping.records import Match
from dad_ros.mapping.selector_config import SelectorConfig
from dad_ros.verify import VerifyConfig
from dad_ros.verify.config import DEFAULT_CAMERA_TO_BASE, StepConfig
from dad_ros.verify.edge import LoopEdge
from dad_ros.verify.estimate import Verification, verify
from dad_ros.verify.features import Features, extract_features
from dad_ros.verify.step import FEATURES

#: Selector fields a variant may set; every other key is a `VerifyConfig` field.
SELECTOR_KEYS = ('top_k', 'duplicate_window_s', 'min_score')
#: A verified loop is within reach when its places are at most this far apart (m): every
#: loop the demo's node accepted at 320x240 was 0.03-2.2 m apart (docs/verify.md).
REACH_M = 3.0


@dataclass(frozen=True)
class Keyframe:
    """One map keyframe as the node stored it."""

    id: int
    stamp: float
    descriptor: npt.NDArray[np.float32]
    features: Features | None


@dataclass
class Variant:
    """One setting of the levers."""

    name: str
    selector: SelectorConfig
    verify: VerifyConfig
    edges: list[LoopEdge] = field(default_factory=list)
    reasons: Counter[str] = field(default_factory=Counter)
    verify_ms: list[float] = field(default_factory=list)
    tried: int = 0


def _parse_variant(text: str, selector: SelectorConfig, base: VerifyConfig) -> Variant:
    """`name:field=value,...` into a Variant (bools, ints and floats parsed)."""
    name, _, body = text.partition(':')
    sel: dict[str, float] = {}
    ver: dict[str, float | int | bool] = {}
    for item in filter(None, body.split(',')):
        key, _, raw = item.partition('=')
        value: float | int | bool
        if raw in ('true', 'false'):
            value = raw == 'true'
        elif raw.lstrip('-').isdigit():
            value = int(raw)
        else:
            value = float(raw)
        if key in SELECTOR_KEYS:
            sel[key] = value
        else:
            ver[key] = value
    chosen = replace(selector, top_k=int(sel.get('top_k', selector.top_k)),
                     duplicate_window_s=sel.get('duplicate_window_s', selector.duplicate_window_s),
                     min_score=sel.get('min_score', selector.min_score))
    return Variant(name, chosen, base.replace(**ver))


def load_keyframes(map_dir: Path) -> list[Keyframe]:
    """Every keyframe of the node's map with its descriptor and stored features, by id."""
    out = []
    with DescriptorMap.open_readonly(map_dir) as store:
        for rec in sorted(store.records(descriptors=True), key=lambda r: r.id):
            blob = store.attachment(rec.id, FEATURES)
            feats = Features.from_bytes(blob) if blob is not None else None
            assert rec.descriptor is not None
            out.append(Keyframe(rec.id, rec.stamp, np.asarray(rec.descriptor), feats))
    return out


def reextract(keyframes: Sequence[Keyframe], bag: Path, config: VerifyConfig) -> list[Keyframe]:
    """The keyframes with features extracted again from the bag's frames under `config`."""
    from dad_ros.data import open_frames

    by_stamp = {round(k.stamp, 3): k for k in keyframes}
    out = {}
    for frame in open_frames(bag):
        key = by_stamp.get(round(frame.stamp, 3))
        if key is None or frame.depth is None or frame.intrinsics is None:
            continue
        out[key.id] = replace(key, features=extract_features(frame.rgb, frame.depth,
                                                             frame.intrinsics, config))
    return [out.get(k.id, replace(k, features=None)) for k in keyframes]


def candidates(keyframes: Sequence[Keyframe], selector: SelectorConfig) -> list[list[Candidate]]:
    """Each keyframe's candidates among the keyframes inserted before it (the node's order)."""
    desc = np.stack([k.descriptor for k in keyframes])
    sel = CandidateSelector(selector, session=0)
    out: list[list[Candidate]] = []
    for i, key in enumerate(keyframes):
        scores = desc[:i] @ key.descriptor
        matches = [Match(keyframes[j].id, float(scores[j]), keyframes[j].stamp, 0)
                   for j in range(i)]
        out.append(sel.select(key.stamp, matches, query_id=key.id))
    return out


def run_variant(variant: Variant, keyframes: Sequence[Keyframe],
                cands: Sequence[Sequence[Candidate]],
                cache: dict[tuple[int, int, str], tuple[Verification, float]],
                feature_set: str) -> None:
    """Verify each keyframe's candidates best first until one is accepted (max_loops 1)."""
    by_id = {k.id: k for k in keyframes}
    c2b = StepConfig(camera_to_base=DEFAULT_CAMERA_TO_BASE).camera_to_base_matrix
    tag = f'{feature_set}|{variant.verify!r}'
    for key, options in zip(keyframes, cands, strict=True):
        if key.features is None:
            continue
        for cand in options:
            match = by_id[cand.match_id].features
            if match is None:
                continue
            slot = (key.id, cand.match_id, tag)
            if slot not in cache:
                t0 = time.perf_counter()
                result = verify(key.features, match, variant.verify)
                cache[slot] = (result, (time.perf_counter() - t0) * 1000)
            result, ms = cache[slot]
            variant.verify_ms.append(ms)
            variant.tried += 1
            if result.accepted:
                variant.edges.append(result.to_edge(cand.query_stamp, cand.match_stamp,
                                                    cand.query_id, cand.match_id,
                                                    float(cand.score), c2b))
                break
            variant.reasons[result.reason_key] += 1


def diagnose(truth: Trajectory, revisit_ids: set[int], cands: Sequence[Sequence[Candidate]],
             keyframes: Sequence[Keyframe], judged: Sequence[lp.JudgedLoop],
             cache: Mapping[tuple[int, int, str], tuple[Verification, float]],
             tag: str) -> Counter[str]:
    """Why each revisit without a correct edge was missed (one cause each)."""
    row = {int(i): r for r, i in enumerate(truth.ids)}
    hit = {j.query_id for j in judged if j.correct}
    causes: Counter[str] = Counter()
    for key, options in zip(keyframes, cands, strict=True):
        if key.id not in revisit_ids or key.id in hit:
            continue
        q = row[key.id]
        earlier = [row[k.id] for k in keyframes if k.id < key.id
                   and abs(k.stamp - key.stamp) >= 60.0]
        nearest = min(float(np.linalg.norm(truth.positions[q] - truth.positions[m]))
                      for m in earlier)
        if nearest > REACH_M:
            causes[f'no map keyframe within {REACH_M:g} m (nearest {nearest:.0f} m)'] += 1
            continue
        gaps = [float(np.linalg.norm(truth.positions[q] - truth.positions[row[c.match_id]]))
                for c in options]
        near = [c for c, g in zip(options, gaps, strict=True) if g <= REACH_M]
        if not options:
            causes['no candidate above min_score'] += 1
        elif not near:
            causes[f'no candidate within {REACH_M:g} m (retrieval)'] += 1
        else:
            why = [cache[(key.id, c.match_id, tag)][0].reason_key
                   for c in near if (key.id, c.match_id, tag) in cache]
            causes['candidate within reach rejected: ' + (', '.join(sorted(set(why)))
                                                          or 'accepted, wrong pose')] += 1
    return causes


def encoder_ms(demo: Path, rounds: int) -> tuple[float, float]:
    """Median frame time of the demo's DAD student (126 px) and of ViT-B/14 SALAD (322 px)."""
    import torch

    from dad_ros.model import build_model, load_dad, load_salad

    torch.set_num_threads(1)
    params = yaml.safe_load((demo / 'node' / 'params.yaml').read_text())
    values = next(iter(params.values()))['ros__parameters']
    tiny = load_salad(values['base_checkpoint'])
    load_dad(tiny, values['dad_checkpoint'])
    size = int(values['image_size'])
    big = build_model('vitb14', seed=0)
    times: dict[str, list[float]] = {'tiny': [], 'vitb14': []}
    inputs = {'tiny': (torch.rand(1, 3, size, size), torch.rand(1, 1, size, size)),
              'vitb14': (torch.rand(1, 3, 322, 322), torch.rand(1, 1, 322, 322))}
    with torch.inference_mode():
        tiny.student(*inputs['tiny'])
        big(*inputs['vitb14'])
        for _ in range(rounds):
            for name, model in (('tiny', tiny.student), ('vitb14', big)):
                n = 20 if name == 'tiny' else 1
                t0 = time.perf_counter()
                for _ in range(n):
                    model(*inputs[name])
                times[name].append((time.perf_counter() - t0) * 1000 / n)
    return statistics.median(times['tiny']), statistics.median(times['vitb14'])


def main(argv: Sequence[str] | None = None) -> None:
    """Re-select and re-verify a demo replay under each variant; print one table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--demo', type=Path, default=Path('demo_out'), help='make demo output')
    p.add_argument('--variant', action='append', default=[],
                   help='name:field=value,... (selector: top_k, duplicate_window_s, '
                        'min_score; else VerifyConfig fields)')
    p.add_argument('--reextract', action='store_true',
                   help='re-extract every keyframe\'s features from the bag for variants that '
                        'set detect_without_depth')
    p.add_argument('--encoder-rounds', type=int, default=3, help='0: skip the encoder timing')
    args = p.parse_args(argv)
    import cv2

    cv2.setNumThreads(1)
    demo = args.demo
    params = yaml.safe_load((demo / 'node' / 'params.yaml').read_text())
    values = next(iter(params.values()))['ros__parameters']
    selector = SelectorConfig(min_score=float(values['min_score']), top_k=int(values['top_k']),
                              exclude_recent_s=float(values['exclude_recent_s']))
    bag = demo / 'data' / 'forest_b' / 'B-01'
    keyframes = load_keyframes(demo / 'node' / 'map')
    truth = map_keyframes(load_trajectory(bag), demo / 'node' / 'map')
    scoring = ScoringConfig(radius_m=25.0, exclude_recent_s=selector.exclude_recent_s)
    revisit_ids = lp.revisits(truth, scoring)
    variants = [Variant('node as run', selector, VerifyConfig())]
    variants += [_parse_variant(v, selector, VerifyConfig()) for v in args.variant]
    cache: dict[tuple[int, int, str], tuple[Verification, float]] = {}
    reextracted: dict[bool, list[Keyframe]] = {False: keyframes}
    print(f'{len(keyframes)} keyframes, {len(revisit_ids)} revisits; node: min_score '
          f'{selector.min_score:.4f}, top_k {selector.top_k}', flush=True)
    rows = []
    for v in variants:
        wd = v.verify.detect_without_depth and args.reextract
        if wd not in reextracted:
            reextracted[wd] = reextract(keyframes, bag, v.verify)
        kfs = reextracted[wd]
        cands = candidates(kfs, v.selector)
        t0 = time.perf_counter()
        run_variant(v, kfs, cands, cache, 'wd' if wd else 'stored')
        judged = lp.judge_edges(v.edges, truth, scoring) if v.edges else []
        correct = {j.query_id for j in judged if j.correct} & revisit_ids
        wrong = sum(not j.correct for j in judged)
        tag = f'{"wd" if wd else "stored"}|{v.verify!r}'
        causes = diagnose(truth, revisit_ids, cands, kfs, judged, cache, tag)
        p95 = float(np.percentile(v.verify_ms, 95)) if v.verify_ms else float('nan')
        p50 = float(np.percentile(v.verify_ms, 50)) if v.verify_ms else float('nan')
        rows.append((v, len(correct), wrong, p50, p95, causes))
        print(f'\n[{v.name}] top_k {v.selector.top_k}, duplicate window '
              f'{v.selector.duplicate_window_s:g} s: {len(correct)}/{len(revisit_ids)} revisits '
              f'verified ({100 * len(correct) / len(revisit_ids):.1f} %), {wrong} wrong, '
              f'{v.tried} candidates verified, verify p50 {p50:.1f} / p95 {p95:.1f} ms '
              f'({time.perf_counter() - t0:.0f} s)', flush=True)
        print('  missed revisits: ' + '; '.join(f'{n} {c}' for c, n in causes.most_common()))
        print('  rejections: ' + ', '.join(f'{c} {n}' for c, n in v.reasons.most_common()))
    tiny = big = float('nan')
    if args.encoder_rounds > 0:
        tiny, big = encoder_ms(demo, args.encoder_rounds)
    print(f'\nencoders (median, 1 thread): demo DAD student {tiny:.1f} ms, ViT-B/14 SALAD '
          f'322 px fp32 {big:.0f} ms')
    print('\n| setting | revisits verified | wrong | candidates verified | verify p50 / p95 '
          '(ms) | p95 / tiny encoder | p95 / ViT-B/14 |')
    print('| --- | --- | --- | --- | --- | --- | --- |')
    for v, n, wrong, p50, p95, _ in rows:
        print(f'| {v.name} | {n}/{len(revisit_ids)} ({100 * n / len(revisit_ids):.1f} %) | '
              f'{wrong} | {v.tried} | {p50:.1f} / {p95:.1f} | {p95 / tiny:.2f} | '
              f'{p95 / big:.3f} |')


if __name__ == '__main__':
    main()
