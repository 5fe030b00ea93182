"""What an evaluation leaves for people: results.json, table.md, heatmaps and an example grid."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, TypedDict

import numpy as np
from numpy.typing import NDArray

from dad_ros.eval.retrieval.wildcross import (
    REPORTED_K,
    RecallResult,
    Recalls,
    ResultsView,
    group_environments,
)
from dad_ros.util import atomic_write

if TYPE_CHECKING:
    from dad_ros.eval.retrieval.runner import Evaluation

MODEL_LABELS = {'baseline': 'Baseline', 'rgb_finetuned': 'Baseline fine-tuned', 'dad': 'DAD'}


class Disagreement(TypedDict):
    """One query where exactly one of two models has a correct top-1 match."""

    query_seq: str
    query: int
    db_seq: str
    first: int
    first_ok: bool
    second: int
    second_ok: bool


def write_results(results: ResultsView, out_dir: Path) -> Path:
    """results.json with the schema of DESIGN.md (recalls in percent, null when undefined)."""
    return atomic_write(out_dir / 'results.json', json.dumps(results, indent=2) + '\n')


def _cell(rec: Recalls | None) -> str:
    if not rec:
        return '-'
    vals = [rec.get(f'R@{k}') for k in REPORTED_K]
    return ' / '.join('-' if v is None else f'{v:.2f}' for v in vals)


def table_markdown(results: ResultsView, sequences: Sequence[str],
                   env_overrides: Mapping[str, str] | None = None) -> str:
    """Lay results out like the paper's table, one row per model.

    Intra columns per sequence then the average, inter columns per environment then the
    average; cells are R@1 / R@5 in percent. A second table lists every inter-sequence pair.
    """
    intra = results.get('intra', {})
    inter = results.get('inter', {})
    models = [m for m in MODEL_LABELS if m in intra or m in inter]
    envs = list(group_environments(sequences, env_overrides))
    header = ['Model']
    if intra:
        header += [f'Intra {s}' for s in sequences] + ['Intra avg']
    if inter:
        header += [f'Inter {e}' for e in envs if any(e in inter[m] for m in inter)]
        header += ['Inter avg']
    lines = ['Recall@1 / Recall@5 (%), WildCross protocol.', '',
             '| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    for m in models:
        row = [MODEL_LABELS[m]]
        if intra:
            per = intra.get(m, {})
            row += [_cell(per.get(s)) for s in sequences] + [_cell(per.get('average'))]
        if inter:
            per = inter.get(m, {})
            row += [_cell(per.get(e)) for e in envs if any(e in inter[x] for x in inter)]
            row += [_cell(per.get('average'))]
        lines.append('| ' + ' | '.join(row) + ' |')
    if inter:
        pairs = [k for k in next(iter(inter.values())) if '/' in k]
        lines += ['', 'Inter-sequence pairs (query / database):', '',
                  '| Pair | ' + ' | '.join(MODEL_LABELS[m] for m in models) + ' | Queries |',
                  '|' + '---|' * (len(models) + 2)]
        for p in pairs:
            q = next((inter[m][p]['queries'] for m in models if p in inter.get(m, {})), 0)
            lines.append(f'| {p} | ' + ' | '.join(_cell(inter.get(m, {}).get(p))
                                                 for m in models) + f' | {q} |')
    if intra:
        lines += ['', 'Intra-sequence revisit queries: ' + ', '.join(
            f'{s} {intra[models[0]].get(s, {}).get("queries", 0)}' for s in sequences)]
    return '\n'.join(lines) + '\n'


def write_table(results: ResultsView, sequences: Sequence[str], out_dir: Path,
                env_overrides: Mapping[str, str] | None = None) -> Path:
    """Write table.md."""
    return atomic_write(out_dir / 'table.md', table_markdown(results, sequences, env_overrides))


def inter_matrix(results: ResultsView, model: str, sequences: Sequence[str]
                 ) -> NDArray[np.float64]:
    """R@1 matrix [queries, databases]; NaN on the diagonal and for pairs not evaluated."""
    per = results.get('inter', {}).get(model, {})
    mat = np.full((len(sequences), len(sequences)), np.nan)
    for i, q in enumerate(sequences):
        for j, d in enumerate(sequences):
            rec = per.get(f'{q}/{d}')
            r1 = None if rec is None else rec.get('R@1')
            if r1 is not None:
                mat[i, j] = r1
    return mat


def write_heatmaps(results: ResultsView, sequences: Sequence[str], out_dir: Path
                   ) -> list[Path]:
    """Inter-sequence R@1 heatmaps: one per model and each model minus the baseline."""
    from dad_ros.util.figures import new_figure, save_figure

    inter = results.get('inter', {})
    paths: list[Path] = []
    mats = {m: inter_matrix(results, m, sequences) for m in MODEL_LABELS if m in inter}
    # (file, title, matrix, colour map, colour range)
    jobs: list[tuple[str, str, NDArray[np.float64], str, tuple[float, float]]] = [
        (f'inter_r1_{m}.png', f'{MODEL_LABELS[m]}: inter-sequence R@1 (%)', mat, 'viridis',
         (0, 100)) for m, mat in mats.items()]
    if 'baseline' in mats:
        for m, mat in mats.items():
            if m == 'baseline':
                continue
            diff = mat - mats['baseline']
            lim = max(1.0, float(np.nanmax(np.abs(diff)))) if np.isfinite(diff).any() else 1.0
            jobs.append((f'inter_r1_diff_{m}.png',
                         f'{MODEL_LABELS[m]} minus Baseline: R@1 (points)', diff, 'RdBu',
                         (-lim, lim)))
    n = len(sequences)
    for name, title, mat, cmap, (lo, hi) in jobs:
        fig = new_figure(figsize=(1.2 + 0.8 * n, 1.0 + 0.7 * n))
        ax = fig.subplots()
        im = ax.imshow(np.ma.masked_invalid(mat), cmap=cmap, vmin=lo, vmax=hi)
        ax.set_xticks(range(n), sequences, rotation=45, ha='right')
        ax.set_yticks(range(n), sequences)
        ax.set_xlabel('database')
        ax.set_ylabel('query')
        ax.set_title(title, fontsize=9)
        for i in range(n):
            for j in range(n):
                if np.isfinite(mat[i, j]):
                    ax.text(j, i, f'{mat[i, j]:.1f}', ha='center', va='center', fontsize=7,
                            color='black' if cmap == 'RdBu' else 'white')
        fig.colorbar(im, ax=ax, fraction=0.046)
        fig.tight_layout()
        paths.append(save_figure(fig, out_dir / name, dpi=110))
    return paths


def disagreements(evaluation: Evaluation, first: str = 'baseline', second: str = 'dad',
                  limit: int = 8) -> list[Disagreement]:
    """Find queries where exactly one of two models retrieves a correct top-1 match.

    Returns records (kind, query seq, query index, database seq, first's top-1, second's top-1,
    correctness of each), second-model wins first, alternating sources for variety.
    """
    wins: list[Disagreement] = []
    losses: list[Disagreement] = []
    sources: list[tuple[str, str, RecallResult, RecallResult]] = []
    for (model, q, d), res in evaluation.inter.items():
        if model == first and (second, q, d) in evaluation.inter:
            sources.append((q, d, res, evaluation.inter[(second, q, d)]))
    for (model, s), res in evaluation.intra.items():
        if model == first and (second, s) in evaluation.intra:
            sources.append((s, s, res, evaluation.intra[(second, s)]))
    for q, d, a, b in sources:
        rows_b = {int(i): k for k, i in enumerate(b.query_index)}
        for k, qi in enumerate(a.query_index):
            kb = rows_b.get(int(qi))
            if kb is None or bool(a.top1_correct[k]) == bool(b.top1_correct[kb]):
                continue
            rec: Disagreement = {'query_seq': q, 'query': int(qi), 'db_seq': d,
                                'first': int(a.top1[k]), 'first_ok': bool(a.top1_correct[k]),
                                'second': int(b.top1[kb]), 'second_ok': bool(b.top1_correct[kb])}
            (wins if rec['second_ok'] else losses).append(rec)
    step_w = max(1, len(wins) // max(1, limit))
    chosen = wins[::step_w][: max(1, limit - min(len(losses), limit // 4))]
    chosen += losses[: limit - len(chosen)]
    return chosen[:limit]


def write_example_grid(evaluation: Evaluation, thumbs: Mapping[str, NDArray[np.uint8]],
                       out_dir: Path, first: str = 'baseline', second: str = 'dad',
                       limit: int = 8) -> Path | None:
    """PNG grid: query | first model's top-1 | second model's top-1; green true, red false."""
    from dad_ros.util.figures import new_figure, save_figure

    rows = disagreements(evaluation, first, second, limit)
    if not rows:
        return None
    fig = new_figure(figsize=(6.6, 2.2 * len(rows)))
    axes = fig.subplots(len(rows), 3, squeeze=False)
    titles = ['query', f'{MODEL_LABELS[first]} top-1', f'{MODEL_LABELS[second]} top-1']
    for r, rec in enumerate(rows):
        cells = [(thumbs[rec['query_seq']][rec['query']], None),
                 (thumbs[rec['db_seq']][rec['first']], rec['first_ok']),
                 (thumbs[rec['db_seq']][rec['second']], rec['second_ok'])]
        for c, (img, ok) in enumerate(cells):
            ax = axes[r][c]
            ax.imshow(img)
            ax.set_xticks([])
            ax.set_yticks([])
            colour = 'black' if ok is None else ('tab:green' if ok else 'tab:red')
            for spine in ax.spines.values():
                spine.set_edgecolor(colour)
                spine.set_linewidth(4 if ok is not None else 1)
            if r == 0:
                ax.set_title(titles[c], fontsize=9)
        axes[r][0].set_ylabel(f'{rec["query_seq"]}#{rec["query"]}\nvs {rec["db_seq"]}',
                              fontsize=7)
    fig.tight_layout()
    return save_figure(fig, out_dir / f'examples_{first}_vs_{second}.png', dpi=110)
