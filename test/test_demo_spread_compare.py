"""scripts/demo_spread_compare.py: two bases' spreads paired run by run, checks computed."""

from __future__ import annotations

import pytest
from script_support import load_script


@pytest.fixture(scope='module')
def compare():
    return load_script('demo_spread_compare')


def _run(seed, ckpt, base, dad):
    return {'seed': seed, 'perturbation': 'default', 'checkpoint': ckpt,
            'baseline': {'intra': base[0], 'inter': base[1]},
            'dad': {'intra': dad[0], 'inter': dad[1]}}


def test_only_shared_runs_are_compared_and_the_checks_follow_the_numbers(compare) -> None:
    new = {'cpu': 'Test CPU', 'runs': [_run(0, 'best', (50.0, 31.0), (51.0, 38.0)),
                                       _run(1, 'best', (45.0, 30.0), (45.0, 36.0)),
                                       _run(2, 'best', (45.0, 30.0), (0.0, 0.0))]}
    old = {'cpu': 'Test CPU', 'runs': [_run(0, 'best', (80.0, 60.0), (81.0, 61.0)),
                                       _run(1, 'best', (80.0, 60.0), (79.0, 59.0))]}
    text = compare.render(new, old, ('rgb', 'depth'))
    assert '2 shared runs' in text and '(same CPU model)' in text
    assert '| rgb | best | +0.50 (+0.00..+1.00) | +6.50 (+6.00..+7.00) | met |' in text
    assert '| depth | best | +0.00 (-1.00..+1.00) | +0.00 (-1.00..+1.00) | not met |' in text
    assert '- best, inter: DAD gains +6.50 on rgb vs +0.00 on depth: larger by 6.50.' in text
    assert '- rgb: fair SALAD stand-in (intra >= 40 and inter >= 30) in every run: yes.' in text
    new['runs'][1]['baseline']['inter'] = 29.9
    assert 'rgb: fair SALAD stand-in (intra >= 40 and inter >= 30) in every run: no.' in \
        compare.render(new, old, ('rgb', 'depth'))


def test_results_without_a_shared_run_are_refused(compare) -> None:
    new = {'cpu': 'A', 'runs': [_run(5, 'best', (50.0, 31.0), (51.0, 38.0))]}
    old = {'cpu': 'B', 'runs': [_run(0, 'best', (50.0, 31.0), (51.0, 38.0))]}
    with pytest.raises(SystemExit, match='share no'):
        compare.render(new, old, ('a', 'b'))
