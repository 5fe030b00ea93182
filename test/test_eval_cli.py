"""`dad_ros eval` end to end on tiny traversals: results.json schema, table, figures, cache."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from train_eval_data import write_loops

from dad_ros.cli import main
from dad_ros.eval.retrieval.report import table_markdown
from dad_ros.train.config import TrainConfig
from dad_ros.train.trainer import train

pytestmark = pytest.mark.slow


@pytest.fixture(scope='module')
def setup(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[Path], Path]:
    root = tmp_path_factory.mktemp('evalcli')
    loops = write_loops(root, count=3, prefix='toy', laps=2, n=24)
    cfg = TrainConfig(sequences=[str(p) for p in loops[:2]], base='tiny', image_size=[56, 56],
                      epochs=1, batch_size=16, lr=2e-3, threads=1, val_holdout='none')
    dad = train(cfg, root / 'run', progress=False)
    return loops, dad


def run_eval(loops: list[Path], dad: Path, out: Path, *extra: str) -> int:
    return main(['eval', '--sequence', *map(str, loops), '--base', 'tiny', '--dad', str(dad),
                 '--image-size', '56', '--stride', '2', '--time-window', '20', '--threshold',
                 '8', '--min-database', '3', '--out', str(out), '--no-progress', *extra])


def test_eval_writes_schema_table_figures_and_reuses_cache(setup, tmp_path: Path,
                                                           capsys) -> None:
    loops, dad = setup
    out = tmp_path / 'ev'
    assert run_eval(loops, dad, out) == 0
    res = json.loads((out / 'results.json').read_text())
    assert set(res) == {'intra', 'inter'}
    assert set(res['intra']) == {'baseline', 'dad'}
    seqs = ['toy-0', 'toy-1', 'toy-2']
    for model in ('baseline', 'dad'):
        intra = res['intra'][model]
        assert set(intra) == {*seqs, 'average'}
        for s in seqs:
            assert set(intra[s]) == {'R@1', 'R@5', 'queries'}
            assert intra[s]['queries'] > 0
            assert 0 <= intra[s]['R@1'] <= intra[s]['R@5'] <= 100
        inter = res['inter'][model]
        pairs = {f'{q}/{d}' for q in seqs for d in seqs if q != d}
        assert set(inter) == pairs | {'toy', 'average'}
        assert inter['average'] == inter['toy']
    table = (out / 'table.md').read_text()
    assert '| Baseline |' in table and '| DAD |' in table and 'Intra toy-0' in table
    for name in ('inter_r1_baseline.png', 'inter_r1_dad.png', 'inter_r1_diff_dad.png'):
        assert (out / name).stat().st_size > 1000
    cached = sorted((out / 'cache').rglob('*.npy'))
    stamps = {p: p.stat().st_mtime_ns for p in cached}
    capsys.readouterr()
    assert run_eval(loops, dad, out) == 0
    assert {p: p.stat().st_mtime_ns for p in cached} == stamps, 'second run re-embedded'
    assert json.loads((out / 'results.json').read_text()) == res
    assert 'Recall@1 / Recall@5' in capsys.readouterr().out


def test_eval_protocol_choice_and_env_override(setup, tmp_path: Path) -> None:
    loops, dad = setup
    out = tmp_path / 'ev'
    assert run_eval(loops, dad, out, '--protocol', 'inter', '--env', 'A=toy-0,toy-1',
                    '--env', 'B=toy-2', '--examples', '0') == 0
    res = json.loads((out / 'results.json').read_text())
    assert res['intra'] == {}
    assert set(res['inter']['baseline']) == {'toy-0/toy-1', 'toy-1/toy-0', 'A', 'average'}
    assert not list(out.glob('examples_*.png'))


def test_precision_and_backend_get_their_own_descriptor_cache(setup, tmp_path: Path,
                                                              capsys) -> None:
    loops, dad = setup
    out = tmp_path / 'ev'
    results = {}
    for precision in ('fp32', 'bf16'):
        assert run_eval(loops, dad, out, '--precision', precision, '--backend', 'torch',
                        '--protocol', 'inter', '--examples', '0') == 0
        assert f'encoder: torch {precision} on cpu' in capsys.readouterr().out
        results[precision] = json.loads((out / 'results.json').read_text())['inter']
    # One descriptor file per model and precision: bf16 did not reuse the fp32 ones.
    cached = list((out / 'cache').rglob('*.npy'))
    assert len([p for p in cached if p.name.startswith('dad-')]) == 3 * 2
    for model in ('baseline', 'dad'):
        diff = abs(results['bf16'][model]['average']['R@1']
                   - results['fp32'][model]['average']['R@1'])
        assert diff <= 10.0  # a handful of near-ties at most on these 12-frame traversals


def test_eval_errors_are_one_line(setup, tmp_path: Path, capsys) -> None:
    loops, dad = setup
    code = main(['eval', '--sequence', str(loops[0]), '--base', 'tiny', '--out',
                 str(tmp_path / 'x'), '--protocol', 'inter', '--image-size', '56',
                 '--no-progress'])
    err = capsys.readouterr().err.strip()
    assert code == 2 and 'two or more sequences' in err and len(err.splitlines()) == 1
    code = main(['eval', '--sequence', str(loops[0]), '--base', 'tiny', '--base-seed', '3',
                 '--dad', str(dad), '--out', str(tmp_path / 'y'), '--image-size', '56'])
    assert code == 2 and 'trained on base weights' in capsys.readouterr().err


def test_table_layout_matches_the_paper() -> None:
    results = {
        'intra': {'baseline': {'V-01': {'R@1': 40.0, 'R@5': 50.0, 'queries': 9},
                               'average': {'R@1': 40.0, 'R@5': 50.0}}},
        'inter': {'baseline': {'V-01/V-02': {'R@1': 57.49, 'R@5': 64.49, 'queries': 3},
                               'Venman': {'R@1': 57.49, 'R@5': 64.49},
                               'average': {'R@1': 57.49, 'R@5': 64.49}}},
    }
    text = table_markdown(results, ['V-01', 'V-02'])
    header = next(line for line in text.splitlines() if line.startswith('| Model'))
    assert header == ('| Model | Intra V-01 | Intra V-02 | Intra avg | Inter Venman | '
                      'Inter avg |')
    row = next(line for line in text.splitlines() if line.startswith('| Baseline |'))
    assert row == ('| Baseline | 40.00 / 50.00 | - | 40.00 / 50.00 | 57.49 / 64.49 | '
                   '57.49 / 64.49 |')


def _mean2(values: list[float]) -> float:
    """Mean of recalls already rounded to 2 decimals, rounded again (WildCross's tables)."""
    return round(sum(values) / len(values) + 1e-12, 2)


def test_eval_values_are_hit_fractions_and_their_means(setup, tmp_path: Path) -> None:
    """Values, not only the schema: each recall is hits / queries, each average their mean."""
    loops, dad = setup
    out = tmp_path / 'ev'
    assert run_eval(loops, dad, out) == 0
    res = json.loads((out / 'results.json').read_text())
    seqs = ['toy-0', 'toy-1', 'toy-2']
    for model in ('baseline', 'dad'):
        intra, inter = res['intra'][model], res['inter'][model]
        for per in [intra[s] for s in seqs] + [inter[k] for k in inter if '/' in k]:
            n = per['queries']
            for k in ('R@1', 'R@5'):
                hits = per[k] * n / 100  # a whole number of queries, up to the 2-decimal rounding
                assert abs(hits - round(hits)) <= 0.005 * n / 100 + 1e-9, (per, k)
        for k in ('R@1', 'R@5'):
            assert intra['average'][k] == pytest.approx(_mean2([intra[s][k] for s in seqs]),
                                                        abs=0.0051)
            pairs = [inter[key][k] for key in inter if '/' in key]
            assert len(pairs) == 6
            assert inter['toy'][k] == pytest.approx(_mean2(pairs), abs=0.0051)
        # toy-0 and toy-1 trained DAD; the three toy loops revisit their places (laps=2), so
        # a working pipeline finds some of them: a recall of exactly zero everywhere is a bug
        assert max(intra[s]['R@5'] for s in seqs) > 0
