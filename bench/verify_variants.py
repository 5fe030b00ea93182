"""Verification variants on cached pair features: what each idea buys, tuning vs held-out.

Why: `bench/verify.py` measures the defaults; choosing what to change needs the same pairs
verified under several settings (RootSIFT, both directions, guided gates, thresholds) with
the rejections' reasons and recall per depth sensor, and the choice made on the tuning set
only. Reads the `--features-cache` pickles `bench/verify.py` writes (SIFT descriptors stay
plain: RootSIFT is applied at matching time), so no rendering is repeated.

Run: `bench/verify.py --style hard --tune --features-cache T.pkl` and the held-out run with
`H.pkl`, then `python bench/verify_variants.py --tuning T.pkl --heldout H.pkl`.
"""

from __future__ import annotations

import argparse
import math
import pickle
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import cv2

from dad_ros.sim.calibration import calibrate_tail
from dad_ros.sim.evaluate import CHI2_6_P95, PairFeatures, PairRecord, evaluate, summarise
from dad_ros.sim.pairs import sensor_of
from dad_ros.verify import VerifyConfig


def _load(path: Path) -> list[PairFeatures]:
    with path.open('rb') as handle:
        features: list[PairFeatures] = pickle.load(handle)  # noqa: S301 (our own file)
    return features


def _variant(text: str) -> tuple[str, dict[str, float | int | bool]]:
    """`name:field=value,field=value` (values parsed as int, float or bool)."""
    name, _, body = text.partition(':')
    changes: dict[str, float | int | bool] = {}
    for item in filter(None, body.split(',')):
        key, _, value = item.partition('=')
        if value in ('true', 'false'):
            changes[key] = value == 'true'
        elif value.lstrip('-').isdigit():
            changes[key] = int(value)
        else:
            changes[key] = float(value)
    return name, changes


#: depth_sigma_rel2 a user would configure for each generated sensor (`dad_ros.sim.sensor`):
#: stereo 0.08 px / (f b) and 0.25 px / (f b) at f = 466 px (640 px, 69 deg); ToF's
#: 2 mm + 0.2 % is about 0.001 Z^2 at 3 m, like the renderer's own.
SENSOR_SIGMA = {'quadratic': 0.001, 'active_stereo': 0.0034, 'passive_stereo': 0.0045,
                'tof': 0.001}


def run(features: Sequence[PairFeatures], cfg: VerifyConfig,
        per_sensor: bool) -> list[PairRecord]:
    """Verify every pair; with `per_sensor`, under its sensor's configured depth noise."""
    if not per_sensor:
        return evaluate(features, cfg)
    out: list[PairRecord] = []
    for item in features:
        sigma = SENSOR_SIGMA[sensor_of(item.spec)]
        out += evaluate([item], cfg.replace(depth_sigma_rel2=sigma))
    return out


def line(name: str, records: Sequence[PairRecord]) -> str:
    """One summary line: recall, wrong, false accepts, NEES, p95 time, reasons, per sensor."""
    s = summarise(records)
    reasons = Counter(r.reason.split(' (')[0] for r in records
                      if r.spec.is_true and not r.accepted)
    per_sensor: Counter[str] = Counter()
    totals: Counter[str] = Counter()
    for r in records:
        if r.spec.is_true:
            totals[sensor_of(r.spec)] += 1
            per_sensor[sensor_of(r.spec)] += int(r.accepted and r.error_t <= 0.2
                                                 and r.error_r <= 2.0)
    sensors = ', '.join(f'{k} {per_sensor[k]}/{n}' for k, n in sorted(totals.items()))
    nees = (f'{s["nees_median"]:.2f}, {100 * s["nees_below_p95"]:.0f} %'
            if math.isfinite(s['nees_median']) else '-')
    return (f'| {name} | {s["recovered"]}/{s["true"]} ({100 * s["recall"]:.0f} %) | '
            f'{s["outside_tolerance"]} | {s["wrong_loops"]} | {s["false_accepts"]}/{s["false"]} '
            f'| {nees} | {s["verify_p95_ms"]:.0f} | '
            f'{", ".join(f"{k} {n}" for k, n in reasons.most_common())} | {sensors} |')


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--tuning', type=Path, required=True, help='tuning features pickle')
    parser.add_argument('--heldout', type=Path, default=None, help='held-out features pickle')
    parser.add_argument('--variant', action='append', default=[], metavar='NAME:F=V,..',
                        help='a VerifyConfig variant (repeatable); "defaults" always runs')
    parser.add_argument('--calibrate', action='store_true', help='per variant, the PnP '
                        'covariance factor calibrated on the tuning records (tail)')
    parser.add_argument('--sensor-sigma', action='store_true', help='each pair verified '
                        'with its depth sensor\'s depth_sigma_rel2 (SENSOR_SIGMA), as a user '
                        'configures it for the camera')
    args = parser.parse_args()
    cv2.setNumThreads(1)
    sets = [('tuning', _load(args.tuning))]
    if args.heldout is not None:
        sets.append(('held-out', _load(args.heldout)))
    variants: list[tuple[str, dict[str, float | int | bool]]] = [('defaults', {})]
    variants += [_variant(v) for v in args.variant]
    print('| variant | recovered (0.2 m, 2 deg) | outside | wrong | false accepts | NEES median,'
          ' < 12.59 | verify p95 ms | true rejected by | recovered per depth sensor |')
    print('|---|---|---|---|---|---|---|---|---|')
    for name, changes in variants:
        cfg = VerifyConfig().replace(**changes)
        tuned = run(sets[0][1], cfg, args.sensor_sigma)
        if args.calibrate:
            try:
                cfg = cfg.replace(cov_inflation=round(calibrate_tail(tuned, cfg), 2))
                tuned = run(sets[0][1], cfg, args.sensor_sigma)
            except ValueError as err:
                print(f'{name}: no calibration ({err})')
        factor = f' (k={cfg.cov_inflation:.2f})' if args.calibrate else ''
        print(line(f'{name}, tuning{factor}', tuned), flush=True)
        for label, features in sets[1:]:
            print(line(f'{name}, {label}', run(features, cfg, args.sensor_sigma)), flush=True)
    print(f'(NEES bound {CHI2_6_P95:.2f}; times under the machine\'s load, one thread)')


if __name__ == '__main__':
    main()
