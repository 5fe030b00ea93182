"""How robust is the demo's verdict on DAD? Seeds x numerical perturbations, one CPU per run.

The demo's training outcome depends on floating-point detail (a second CPU kind turned DAD's
+4.6 inter-sequence R@1 into -1.6 with the same seed), so one seed on one machine says little.
This script trains DAD on the demo's forests for every seed and every perturbation that stands
in for another CPU (thread count, so another summation order; oneDNN off, so other conv and
matmul kernels), evaluates the best-validation and the last-epoch checkpoints against the frozen
base under the same perturbation, and writes the spread as JSON plus a Markdown block whose
verdicts are computed from the numbers (`render_markdown`), never typed by hand. `--readme`
replaces the block between the spread markers in README.md.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import demo

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / 'docs' / 'results' / 'demo_spread.json'
README = ROOT / 'README.md'
BEGIN, END = '<!-- demo-spread:begin -->', '<!-- demo-spread:end -->'

#: Perturbation name -> (training threads, oneDNN enabled). 'default' is the demo's own run.
PERTURBATIONS: dict[str, tuple[int, bool]] = {
    'default': (1, True),
    'threads2': (2, True),
    'no-onednn': (1, False),
}
CHECKPOINTS = {'best': '_best', 'last': ''}  # suffix of the run's checkpoint stem


def cpu_units() -> str:
    """The matrix units that decide kernels: AMX, AVX-512 or AVX2 only."""
    from dad_ros.model.precision import cpu_flags

    flags = cpu_flags()
    have = [f for f in ('amx_bf16', 'avx512_bf16', 'avx512_vnni', 'avx512f', 'avx2')
            if f in flags]
    return ', '.join(have) or 'none of amx/avx512/avx2'


def base_fingerprint(path: Path) -> str:
    """The base checkpoint's weight fingerprint, so a results file names the base it measured."""
    from dad_ros.model import load_salad

    return str(load_salad(path).base_fingerprint)


def cli(perturbation: str, args: Sequence[str]) -> list[str]:
    """The dad_ros CLI command under a perturbation (oneDNN off needs a flag set first)."""
    _, onednn = PERTURBATIONS[perturbation]
    if onednn:
        return [sys.executable, '-m', 'dad_ros.cli', *args]
    code = ('import sys, torch; torch.backends.mkldnn.enabled = False; '
            'from dad_ros.cli import main; sys.exit(main(sys.argv[1:]))')
    return [sys.executable, '-c', code, *args]


def train_argv(s: demo.Settings, data_a: Path, base: Path, run: Path, seed: int,
               perturbation: str) -> list[str]:
    """The demo's DAD training command at another seed and thread count."""
    threads, _ = PERTURBATIONS[perturbation]
    args = demo.train_args(replace(s, train_seed=seed), data_a, base, 'dad', run, threads)
    cache = args.index('--cache-dir') + 1
    args[cache] = str(run.parent.parent / 'cache')  # one frame cache for every run
    return cli(perturbation, args)


def eval_argv(s: demo.Settings, data_a: Path, data_b: Path, base: Path, dad: Path,
              out: Path, perturbation: str) -> list[str]:
    """The demo's evaluation of the base and one DAD checkpoint (no fine-tuned row)."""
    args = demo.eval_args(s, data_a, data_b, base, dad, dad, out)
    i = args.index('--rgb-finetuned')
    del args[i:i + 2]
    return cli(perturbation, args)


def recalls(results: Mapping[str, Any], model: str) -> dict[str, float]:
    """Intra and inter average R@1 (%) of one model in a results.json."""
    return {p: float(results[p][model]['average']['R@1']) for p in ('intra', 'inter')}


def summarise(values: Sequence[float]) -> dict[str, float]:
    """Mean and range of a list of differences, rounded to 0.01 points."""
    return {'mean': round(sum(values) / len(values), 2), 'min': round(min(values), 2),
            'max': round(max(values), 2), 'n': len(values)}


def verdict(stats: Mapping[str, float]) -> str:
    """Better or worse only when every run agrees; tied when the spread crosses zero."""
    if stats['min'] > 0:
        return 'better'
    if stats['max'] < 0:
        return 'worse'
    return 'tied'


def summary(runs: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """DAD minus baseline per checkpoint and protocol, with its computed verdict."""
    out: dict[str, Any] = {}
    for ckpt in CHECKPOINTS:
        mine = [r for r in runs if r['checkpoint'] == ckpt]
        if not mine:
            continue
        out[ckpt] = {}
        for proto in ('intra', 'inter'):
            stats = summarise([r['dad'][proto] - r['baseline'][proto] for r in mine])
            out[ckpt][proto] = {**stats, 'verdict': verdict(stats)}
    return out


def _sign(x: float) -> str:
    return f'{x:+.2f}'


def render_markdown(data: Mapping[str, Any]) -> str:
    """The README block: every run, then the spread and the verdict computed from it."""
    runs = data['runs']
    lines = [
        f'DAD minus the frozen base, avg R@1 points, over {len(data["seeds"])} seeds x '
        f'{len(data["perturbations"])} numerical perturbations '
        f'({", ".join(data["perturbations"])}), measured by `scripts/demo_spread.py` on '
        f'**{data["cpu"]}** ({data["cpu_units"]}), {data["elapsed_min"]:.0f} min:', '',
        '| checkpoint | protocol | mean | min | max | runs | verdict |',
        '| --- | --- | --- | --- | --- | --- | --- |']
    for ckpt, per in data['summary'].items():
        for proto, st in per.items():
            lines.append(f'| {ckpt} | {proto} | {_sign(st["mean"])} | {_sign(st["min"])} | '
                         f'{_sign(st["max"])} | {st["n"]} | {st["verdict"]} |')
    lines += ['', 'Every run (R@1 %, intra / inter):', '',
              '| seed | perturbation | checkpoint | Baseline | DAD | DAD - Baseline |',
              '| --- | --- | --- | --- | --- | --- |']
    for r in runs:
        b, d = r['baseline'], r['dad']
        lines.append(
            f'| {r["seed"]} | {r["perturbation"]} | {r["checkpoint"]} | '
            f'{b["intra"]:.2f} / {b["inter"]:.2f} | {d["intra"]:.2f} / {d["inter"]:.2f} | '
            f'{_sign(d["intra"] - b["intra"])} / {_sign(d["inter"] - b["inter"])} |')
    best = data['summary'].get('best', {}).get('inter')
    if best is not None:
        relation = {'better': 'better than', 'worse': 'worse than', 'tied': 'tied with'}
        lines += ['', f'**Verdict (best-validation checkpoint, inter-sequence): DAD is '
                      f'{relation[best["verdict"]]} its base on this CPU** '
                      f'(mean {_sign(best["mean"])}, range {_sign(best["min"])} to '
                      f'{_sign(best["max"])}; target: mean >= +5 and > 0 in every run: '
                      f'{"met" if best["mean"] >= 5 and best["min"] > 0 else "not met"}).']
    return '\n'.join(lines)


def update_readme(block: str, readme: Path = README) -> None:
    """Replace the text between the spread markers (both must be there)."""
    text = readme.read_text()
    pattern = re.compile(re.escape(BEGIN) + r'.*?' + re.escape(END), re.S)
    if not pattern.search(text):
        raise SystemExit(f'demo_spread: {readme} has no {BEGIN} ... {END} block')
    readme.write_text(pattern.sub(lambda _: f'{BEGIN}\n{block}\n{END}', text))


def run_one(runner: demo.Runner, s: demo.Settings, data: tuple[Path, Path], base: Path,
            seed: int, perturbation: str) -> list[dict[str, Any]]:
    """Train one DAD run, evaluate both of its checkpoints; one row per checkpoint."""
    data_a, data_b = data
    name = f's{seed}_{perturbation}'
    run = runner.out / 'runs' / name
    shutil.rmtree(run, ignore_errors=True)
    runner.run(f'train_{name}', train_argv(s, data_a, base, run, seed, perturbation),
               quiet=True)
    rows = []
    for ckpt, suffix in CHECKPOINTS.items():
        ev = runner.out / 'eval' / f'{name}_{ckpt}'
        runner.run(f'eval_{name}_{ckpt}', eval_argv(s, data_a, data_b, base,
                                                    run / f'dad{suffix}.pt', ev, perturbation),
                   quiet=True)
        res = json.loads((ev / 'results.json').read_text())
        rows.append({'seed': seed, 'perturbation': perturbation, 'checkpoint': ckpt,
                     'baseline': recalls(res, 'baseline'), 'dad': recalls(res, 'dad')})
        print(f'{name} {ckpt}: baseline {rows[-1]["baseline"]}, dad {rows[-1]["dad"]}',
              flush=True)
    return rows


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """CLI flags with the defaults the committed figures were made with."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument('--out', type=Path, default=ROOT / 'demo_out' / 'spread',
                   help='working folder (forests, runs, evaluations, logs)')
    p.add_argument('--base', type=Path, default=demo.BASE_CKPT, help='the demo base model')
    p.add_argument('--seeds', type=int, nargs='+', default=[0, 1, 2])
    p.add_argument('--perturbations', nargs='+', default=list(PERTURBATIONS),
                   choices=list(PERTURBATIONS))
    p.add_argument('--epochs', type=int, default=demo.Settings.dad_epochs)
    p.add_argument('--results', type=Path, default=RESULTS, help='JSON to write')
    p.add_argument('--readme', action='store_true', help='rewrite the README block')
    p.add_argument('--render-only', action='store_true',
                   help='no training: render --results into the README block')
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the spread (or only render it) and print the Markdown block."""
    args = parse_args(sys.argv[1:] if argv is None else argv)
    if args.render_only:
        block = render_markdown(json.loads(args.results.read_text()))
    else:
        t0 = time.perf_counter()
        s = replace(demo.Settings(), dad_epochs=args.epochs)
        runner = demo.Runner(args.out.resolve(), domain_id=0)
        data = demo.synthesize(runner, s)
        runs: list[dict[str, Any]] = []
        for seed in args.seeds:
            for pert in args.perturbations:
                runs += run_one(runner, s, data, args.base.resolve(), seed, pert)
        data_json = {'cpu': demo.cpu_model(), 'cpu_units': cpu_units(),
                     'base': args.base.name, 'base_fingerprint': base_fingerprint(args.base),
                     'seeds': args.seeds,
                     'perturbations': args.perturbations, 'epochs': args.epochs,
                     'elapsed_min': round((time.perf_counter() - t0) / 60, 1),
                     'runs': runs, 'summary': summary(runs)}
        args.results.parent.mkdir(parents=True, exist_ok=True)
        args.results.write_text(json.dumps(data_json, indent=2) + '\n')
        block = render_markdown(data_json)
    if args.readme:
        update_readme(block)
    print(block)
    return 0


if __name__ == '__main__':
    sys.exit(main())
