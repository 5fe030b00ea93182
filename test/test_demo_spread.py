"""scripts/demo_spread.py: verdicts computed from the measured spread, README kept in step."""

from __future__ import annotations

import json
import subprocess

import pytest
from script_support import ROOT, load_script


@pytest.fixture(scope='module')
def spread():
    load_script('demo')  # demo_spread imports it by name
    return load_script('demo_spread')


def _run(seed, pert, ckpt, base, dad):
    return {'seed': seed, 'perturbation': pert, 'checkpoint': ckpt,
            'baseline': {'intra': base[0], 'inter': base[1]},
            'dad': {'intra': dad[0], 'inter': dad[1]}}


def test_verdict_is_better_or_worse_only_when_every_run_agrees(spread) -> None:
    assert spread.verdict({'min': 0.1, 'max': 3.0}) == 'better'
    assert spread.verdict({'min': -2.0, 'max': -0.5}) == 'worse'
    assert spread.verdict({'min': -0.5, 'max': 6.0}) == 'tied'
    assert spread.verdict({'min': 0.0, 'max': 6.0}) == 'tied'


def test_summary_takes_dad_minus_its_own_runs_baseline(spread) -> None:
    runs = [_run(0, 'default', 'best', (80.0, 60.0), (81.0, 66.0)),
            _run(1, 'default', 'best', (80.0, 62.0), (79.0, 61.0)),
            _run(0, 'default', 'last', (80.0, 60.0), (90.0, 70.0))]
    out = spread.summary(runs)
    assert out['best']['inter'] == {'mean': 2.5, 'min': -1.0, 'max': 6.0, 'n': 2,
                                    'verdict': 'tied'}
    assert out['best']['intra']['mean'] == 0.0
    assert out['last']['inter']['verdict'] == 'better'


def _data(spread, runs):
    return {'cpu': 'Test CPU', 'cpu_units': 'avx2', 'seeds': [0, 1],
            'perturbations': ['default'], 'elapsed_min': 1.0, 'runs': runs,
            'summary': spread.summary(runs)}


def test_render_writes_the_computed_verdict_and_target(spread) -> None:
    lose = [_run(0, 'default', 'best', (80.0, 60.0), (81.0, 66.0)),
            _run(1, 'default', 'best', (80.0, 62.0), (79.0, 61.0))]
    text = spread.render_markdown(_data(spread, lose))
    assert 'DAD is tied with its base' in text
    assert '**Test CPU**' in text
    assert 'mean +2.50, range -1.00 to +6.00' in text and 'not met' in text
    win = [_run(s, 'default', 'best', (80.0, 60.0), (80.0, 66.0)) for s in (0, 1)]
    text = spread.render_markdown(_data(spread, win))
    assert 'DAD is better than its base' in text and ': met)' in text


def test_update_readme_replaces_only_the_marked_block(spread, tmp_path) -> None:
    readme = tmp_path / 'README.md'
    readme.write_text(f'intro\n{spread.BEGIN}\nold\n{spread.END}\noutro\n')
    spread.update_readme('new block', readme)
    assert readme.read_text() == f'intro\n{spread.BEGIN}\nnew block\n{spread.END}\noutro\n'
    readme.write_text('no markers\n')
    with pytest.raises(SystemExit, match='no <!-- demo-spread:begin -->'):
        spread.update_readme('x', readme)


def test_readme_block_is_the_render_of_the_committed_results(spread) -> None:
    data = json.loads(spread.RESULTS.read_text())
    text = (ROOT / 'README.md').read_text()
    start, end = text.index(spread.BEGIN) + len(spread.BEGIN), text.index(spread.END)
    assert text[start:end].strip() == spread.render_markdown(data).strip(), \
        'README drifted from docs/results/demo_spread.json: scripts/demo_spread.py ' \
        '--render-only --readme'
    assert data['summary'] == spread.summary(data['runs'])


def test_the_onednn_off_perturbation_runs_the_real_cli(spread) -> None:
    argv = spread.cli('no-onednn', ['synth', '--help'])
    assert 'torch.backends.mkldnn.enabled = False' in argv[2]
    done = subprocess.run(argv, capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stderr
    assert '--traversals' in done.stdout
