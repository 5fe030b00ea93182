"""Compare two `scripts/demo_spread.py` results (two bases) on the runs both of them measured.

Issue 21 asks whether a base that never saw depth leaves DAD more to add. A fair answer needs
the same seeds, perturbations and checkpoints on the same CPU kind, and a base that is still a
fair SALAD stand-in (its own baseline intra R@1 >= 40 and inter >= 30 on the demo protocol).
This script pairs the runs, writes both spreads and those checks as Markdown; every verdict in
it is computed from the two JSON files.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

#: The demo base's floor (issue 12): its own baseline R@1 (%) per protocol.
FAIR_FLOOR = {'intra': 40.0, 'inter': 30.0}
PROTOCOLS = ('intra', 'inter')

Key = tuple[int, str, str]  # seed, perturbation, checkpoint


def by_key(data: Mapping[str, Any]) -> dict[Key, Mapping[str, Any]]:
    """The runs of one results file, keyed by seed, perturbation and checkpoint."""
    return {(int(r['seed']), str(r['perturbation']), str(r['checkpoint'])): r
            for r in data['runs']}


def gains(run: Mapping[str, Any]) -> dict[str, float]:
    """DAD minus its own run's baseline, per protocol (R@1 points)."""
    return {p: float(run['dad'][p]) - float(run['baseline'][p]) for p in PROTOCOLS}


def is_fair(baseline: Mapping[str, float]) -> bool:
    """Whether a base's own R@1 meets the SALAD stand-in floor on every protocol."""
    return all(float(baseline[p]) >= floor for p, floor in FAIR_FLOOR.items())


def spread(values: Sequence[float]) -> dict[str, float]:
    """Mean, minimum and maximum, rounded to 0.01 points."""
    return {'mean': round(sum(values) / len(values), 2), 'min': round(min(values), 2),
            'max': round(max(values), 2)}


def target_met(inter: Mapping[str, float], intra: Mapping[str, float]) -> bool:
    """Issue 21's target: inter mean >= +5 and > 0 in every run, intra mean >= 0."""
    return inter['mean'] >= 5 and inter['min'] > 0 and intra['mean'] >= 0


def relation(delta: float) -> str:
    """Whether the new base's mean gain is larger than the old one's, with the margin."""
    if abs(delta) < 0.005:
        return 'the same'
    return f'{"larger" if delta > 0 else "smaller"} by {abs(delta):.2f}'


def render(new: Mapping[str, Any], old: Mapping[str, Any], names: tuple[str, str]) -> str:
    """Per-run table, the spread of both bases and the computed checks, as Markdown."""
    a, b = by_key(new), by_key(old)
    shared = sorted(set(a) & set(b))
    if not shared:
        raise SystemExit('demo_spread_compare: the two results share no seed/perturbation run')
    n_new, n_old = names
    lines = [f'{n_new} vs {n_old}: {len(shared)} shared runs; CPU {new["cpu"]} vs '
             f'{old["cpu"]} ({"same" if new["cpu"] == old["cpu"] else "DIFFERENT"} CPU model).',
             '', f'| seed | perturbation | checkpoint | {n_new} baseline | {n_new} DAD - base '
             f'| {n_old} baseline | {n_old} DAD - base |', '| --- | --- | --- | --- | --- | --- '
             '| --- |']
    for k in shared:
        cells = []
        for run in (a[k], b[k]):
            g = gains(run)
            cells += [f'{run["baseline"]["intra"]:.2f} / {run["baseline"]["inter"]:.2f}',
                      f'{g["intra"]:+.2f} / {g["inter"]:+.2f}']
        lines.append(f'| {k[0]} | {k[1]} | {k[2]} | ' + ' | '.join(cells) + ' |')
    lines += ['', '| base | checkpoint | intra mean (min..max) | inter mean (min..max) | '
              'issue target |', '| --- | --- | --- | --- | --- |']
    for name, runs in ((n_new, a), (n_old, b)):
        for ckpt in sorted({k[2] for k in shared}):
            mine = [gains(runs[k]) for k in shared if k[2] == ckpt]
            st = {p: spread([g[p] for g in mine]) for p in PROTOCOLS}
            cols = [f'{st[p]["mean"]:+.2f} ({st[p]["min"]:+.2f}..{st[p]["max"]:+.2f})'
                    for p in PROTOCOLS]
            met = 'met' if target_met(st['inter'], st['intra']) else 'not met'
            lines.append(f'| {name} | {ckpt} | {cols[0]} | {cols[1]} | {met} |')
    lines.append('')
    for ckpt in sorted({k[2] for k in shared}):
        means = [spread([gains(runs[k])['inter'] for k in shared if k[2] == ckpt])['mean']
                 for runs in (a, b)]
        lines.append(f'- {ckpt}, inter: DAD gains {means[0]:+.2f} on {n_new} vs '
                     f'{means[1]:+.2f} on {n_old}: {relation(means[0] - means[1])}.')
    floor = ' and '.join(f'{p} >= {v:g}' for p, v in FAIR_FLOOR.items())
    for name, runs in ((n_new, a), (n_old, b)):
        fair = all(is_fair(runs[k]['baseline']) for k in shared)
        lines.append(f'- {name}: fair SALAD stand-in ({floor}) in every run: '
                     f'{"yes" if fair else "no"}.')
    return '\n'.join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Print the comparison of NEW against OLD."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('new', type=Path, help='results JSON of the base under test')
    p.add_argument('old', type=Path, help='results JSON to compare with')
    p.add_argument('--names', nargs=2, default=('new', 'old'), metavar=('NEW', 'OLD'))
    args = p.parse_args(argv)
    data = [json.loads(path.read_text()) for path in (args.new, args.old)]
    print(render(data[0], data[1], (args.names[0], args.names[1])))
    return 0


if __name__ == '__main__':
    sys.exit(main())
