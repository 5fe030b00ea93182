"""Render a generated pair set once and extract its features under several settings.

Why: extraction options (`sift_octave_layers`, `sift_precise_upscale`, `contrast_threshold`,
`detect_without_depth`) change the features, so each needs its own `--features-cache` pickle
for `bench/verify_oracle.py` and `bench/verify_variants.py`; rendering the hard pairs is the
slow part, and it is deterministic, so it runs once here for every variant.

Run: `python bench/verify_extract.py --style hard --seeds "forest=11,12,13;plantation=21,22,23"
--out /tmp/feat --variant oct5:sift_octave_layers=5` writes `defaults.pkl` and `oct5.pkl`.
"""

from __future__ import annotations

import argparse
import pickle
import sys
from pathlib import Path

import cv2

from dad_ros.sim import pairs as gen
from dad_ros.sim.evaluate import extract_pairs
from dad_ros.verify import VerifyConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from verify import _seeds  # noqa: E402 (bench scripts are not a package)
from verify_variants import _variant  # noqa: E402


def main() -> None:
    """Render once, then one features pickle per variant (and `defaults`)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--seeds', type=_seeds, required=True, metavar='LAYOUT=S,S;..')
    p.add_argument('--style', choices=tuple(gen.STYLES), default='default')
    p.add_argument('--true-per-seed', type=int, default=20)
    p.add_argument('--false-per-seed', type=int, default=10)
    p.add_argument('--out', type=Path, required=True, help='folder for NAME.pkl')
    p.add_argument('--variant', action='append', default=[], metavar='NAME:F=V,..')
    p.add_argument('--no-defaults', action='store_true', help='only the variants')
    args = p.parse_args()
    cv2.setNumThreads(1)
    specs = gen.plan_set(args.seeds, args.true_per_seed, args.false_per_seed, size=(640, 480),
                         style=args.style)
    rendered = list(gen.render_all(specs, progress=True))
    args.out.mkdir(parents=True, exist_ok=True)
    variants = [_variant(v) for v in args.variant]
    for name, changes in variants if args.no_defaults else [('defaults', {}), *variants]:
        features = extract_pairs(rendered, VerifyConfig().replace(**changes))
        with (args.out / f'{name}.pkl').open('wb') as handle:
            pickle.dump(features, handle)
        keypoints = sum(len(f.query) + len(f.match) for f in features) / (2 * len(features))
        print(f'{name}: {len(features)} pairs, {keypoints:.0f} keypoints per image', flush=True)


if __name__ == '__main__':
    main()
