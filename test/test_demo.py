"""The demo orchestrator's pure parts: its commands, node parameters and loop-closure scoring."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope='module')
def demo():
    spec = importlib.util.spec_from_file_location('demo', ROOT / 'scripts' / 'demo.py')
    module = importlib.util.module_from_spec(spec)
    sys.modules['demo'] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope='module')
def parser():
    from dad_ros.cli import build_parser

    return build_parser()


def test_every_command_parses_with_the_real_cli(demo, parser, tmp_path) -> None:
    s = demo.Settings()
    base, dad, ft = tmp_path / 'b.ckpt', tmp_path / 'dad.pt', tmp_path / 'ft.pt'
    commands = [s.synth_args(s.forest_a, tmp_path / 'a'),
                demo.train_args(s, tmp_path / 'a', base, 'dad', tmp_path / 'r', 1),
                demo.train_args(s, tmp_path / 'a', base, 'rgb-finetune', tmp_path / 'f', 1),
                demo.eval_args(s, tmp_path / 'a', tmp_path / 'b', base, dad, ft, tmp_path / 'e'),
                demo.base_train_args(tmp_path / 'base', tmp_path / 'run')]
    parsed = [parser.parse_args(c) for c in commands]
    assert parsed[0].seed == s.forest_a.seed and parsed[0].prefix == 'A'
    assert parsed[1].mode == 'dad' and parsed[2].mode == 'rgb-finetune'
    assert [Path(b).name for b in parsed[1].bags] == ['A-01', 'A-02', 'A-03', 'A-05', 'A-07',
                                                     'A-08']
    assert parsed[1].lr == s.dad_lr and parsed[2].lr == s.finetune_lr
    # both trainings share one frame cache; every training of the demo is fp32
    assert parsed[1].cache_dir == parsed[2].cache_dir == str(tmp_path / 'cache')
    assert parsed[1].precision == parsed[2].precision == parsed[4].precision == 'fp32'
    assert parsed[1].exclude_adjacent_s == parsed[2].exclude_adjacent_s == 30.0
    assert [Path(b).name for b in parsed[3].bags] == ['A-04', 'A-06', 'B-01', 'B-03']
    assert parsed[3].threshold == 25.0 and parsed[3].time_window == s.time_window_s
    assert (parsed[3].precision, parsed[3].backend) == ('fp32', 'torch')  # reference figures
    assert parsed[4].mode == 'salad' and parsed[4].base == 'tiny'
    assert [Path(b).name for b in parsed[4].val_bags] == ['B101-06']


def test_node_parameters_pass_the_node_validation(demo, tmp_path) -> None:
    from dad_ros.config import NodeConfig
    from dad_ros.errors import ConfigError

    s = demo.Settings()
    values = demo.node_params(s, tmp_path / 'b.ckpt', tmp_path / 'd.pt', tmp_path / "it's map",
                              0.93)
    path = tmp_path / 'params.yaml'
    path.write_text(demo.params_yaml(values))
    config = NodeConfig.from_yaml(path)
    assert config.min_score == pytest.approx(0.93)
    assert config.exclude_recent_s == s.exclude_recent_s
    assert str(config.map_path).endswith("it's map")
    with pytest.raises(ConfigError, match='min_score'):
        NodeConfig.from_mapping({**values, 'min_score': 3.0})


def test_nearest_rows_matches_stamps_and_refuses_strangers(demo) -> None:
    ref = [0.0, 1.0, 2.0, 3.0]
    assert demo.nearest_rows([2.01, 0.0, 2.99, 0.49], ref, tolerance=0.5) == [2, 0, 3, 0]
    with pytest.raises(ValueError, match='no ground-truth frame'):
        demo.nearest_rows([5.0], ref)
    with pytest.raises(ValueError, match='no ground-truth stamps'):
        demo.nearest_rows([0.0], [])


def test_calibration_takes_the_best_f1_threshold(demo) -> None:
    scores = [0.99, 0.98, 0.97, 0.96, 0.95, 0.94]
    correct = [True, False, True, True, False, False]
    # 4 revisits; accepting down to s: TP 1,1,2,3,3,3 -> F1 .4, .33, .57, .75, .67, .6
    assert demo.calibrate_min_score(scores, correct, 4) == pytest.approx(0.96)
    # many revisits make recall count: accepting more stays worth it longer
    assert demo.calibrate_min_score([0.9, 0.8, 0.7], [True, False, True], 20) == \
        pytest.approx(0.7)
    assert demo.calibrate_min_score([0.9, 0.8, 0.7], [True, False, True], 1) == \
        pytest.approx(0.9)
    # no correct match at all: F1 is 0 everywhere, the highest threshold is kept
    assert demo.calibrate_min_score([0.5, 0.4], [False, False], 2) == pytest.approx(0.5)
    with pytest.raises(ValueError, match='no scores'):
        demo.calibrate_min_score([], [], 1)


def _row(q, m, rank, score=0.9):
    return {'query_stamp': float(q), 'match_stamp': float(m), 'score': score,
            'query_id': float(q), 'match_id': float(m), 'match_session': 1.0,
            'rank': float(rank)}


def test_loop_closures_scored_against_ground_truth(demo) -> None:
    # Keyframes 0..9 at 1 s, driving 10 m/s along x, then back at keyframes 10..12 (x 5, 15, 90).
    ids = list(range(13))
    stamps = [float(i) for i in ids]
    xyz = np.zeros((13, 3))
    xyz[:10, 0] = np.arange(10) * 10.0
    xyz[10:, 0] = [5.0, 15.0, 90.0]
    records = [
        {'topic': 'candidates', 'rows': [_row(10, 0, 1), _row(10, 9, 2)]},  # right, then wrong
        {'topic': 'candidates', 'rows': [_row(11, 5, 1)]},                   # wrong (35 m)
        {'topic': 'loop_closure', 'query_stamp': 10.0, 'match_stamp': 0.0},  # right
        {'topic': 'loop_closure', 'query_stamp': 11.0, 'match_stamp': 5.0},  # wrong
    ]
    score = demo.score_loop_closures(records, ids, stamps, xyz, radius=8.0,
                                     exclude_recent_s=3.0)
    # revisits: 10 (near 0 and 1), 11 (near 1 and 2), 12 (at 9, which is 3 s older: allowed)
    assert score.revisits == 3
    assert (score.rank1.true_positives, score.rank1.false_positives) == (1, 1)
    assert score.rank1.precision == pytest.approx(0.5)
    assert score.rank1.recall == pytest.approx(1 / 3)
    assert score.all_candidates.precision == pytest.approx(1 / 3)
    assert (score.loop_closures, score.loop_closures_correct) == (2, 1)
    cells = score.row()
    assert cells[0] == '8 m' and cells[2] == '50.0%' and cells[-1] == '1/2 (50.0%)'


def test_markdown_table_shape(demo) -> None:
    text = demo.markdown_table(['a', 'b'], [[1, 2], ['x', 'y']])
    lines = text.splitlines()
    assert lines[0] == '| a | b |' and lines[1] == '| --- | --- |' and lines[3] == '| x | y |'
