"""`dad_ros eval --loops`: the node's recognizer offline, loops with and without verification.

A bag of rendered forest frames with texture (places 2.5 m apart along 20 m of path, then
three revisits 0.5 m from a place) with CameraInfo; the tiny random base model retrieves
poorly, so loose retrieval (every older keyframe a candidate) leaves the decision to
verification. The stretch is short on purpose: the renderer's finest ground texture repeats
every 25.6 m (`Forest.ground_fine`, 1024 texels of 2.5 cm), and places about that far apart
can verify as ground-plane aliases (seen here with 10 and 18 inliers at 36 m vs 4 m / 12 m
of path); see docs/verify.md.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from node_support import textured_frames, write_bag

from dad_ros.cli import main
from dad_ros.eval.loops.scoring import parse_candidates, parse_edges, parse_loop_topic, read_jsonl

PLACES = tuple(2.5 * i for i in range(9))
REVISITS = ((0, 0.5, 0.1), (3, 0.5, 0.1), (6, 0.5, -0.1))

pytestmark = pytest.mark.slow  # like test_eval_cli.py: a whole eval run (about 9 s)


@pytest.fixture(scope='module')
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    frames = textured_frames(places=PLACES, revisits=REVISITS, period=1.0)
    return write_bag(tmp_path_factory.mktemp('loops') / 'bag', frames)


def _params(tmp_path: Path, **extra) -> Path:
    values = {'min_score': -1.0, 'top_k': 20, 'exclude_recent_s': 5.0,
              'duplicate_window_s': 0.0, 'keyframe_min_interval_s': 0.0, 'num_threads': 1,
              'image_size': 126, 'loop_closure_min_period_s': 0.0, **extra}
    lines = ['vpr_node:', '  ros__parameters:']
    lines += [f'    {k}: {v!r}' for k, v in values.items()]
    path = tmp_path / 'params.yaml'
    path.write_text('\n'.join(lines) + '\n')
    return path


def test_loops_are_scored_with_and_without_verification(bag, tmp_path, capsys) -> None:
    out = tmp_path / 'ev'
    code = main(['eval', '--bag', str(bag), '--base', 'tiny', '--protocol', 'none', '--loops',
                 '--loop-params', str(_params(tmp_path)), '--threshold', '2', '--stride', '1',
                 '--out', str(out), '--no-progress'])
    assert code == 0
    loops = out / 'loops'
    results = json.loads((loops / 'results.json').read_text())
    sets = {(s['name'], s['criterion']): s for s in results['loops']}
    assert results['run']['verifying'] and results['run']['keyframes'] == 12
    edges = sets[('verified edges', 'pose within 0.5 m, 5 deg')]
    rank1 = sets[('candidates, rank 1 (unverified)', 'place within 2 m')]
    published = sets[('~/loop_closure (published)', 'place within 2 m')]
    # the three revisits are the only queries with a true match within 2 m
    assert edges['revisits'] == rank1['revisits'] == 3
    assert edges['wrong'] == 0 and edges['correct'] >= 2, edges
    assert edges['recall'] >= 2 / 3 and edges['max_recall_at_100p'] == edges['recall']
    assert published['wrong'] == 0 and published['correct'] == edges['correct']
    # without verification every keyframe with an older one publishes its best guess
    assert rank1['published'] == 12 - 5 and rank1['wrong'] > 0
    assert 0 < rank1['precision'] < 1 == edges['precision']
    assert (loops / 'pr_curve.png').stat().st_size > 1000
    table = (loops / 'table.md').read_text()
    assert '| verified edges | pose within 0.5 m, 5 deg |' in table
    assert not (out / 'results.json').exists()  # --protocol none: no WildCross report
    # what the node would have published, as candidate_log records
    records = read_jsonl(loops / 'log.jsonl')
    assert len(parse_edges(records)) == edges['published']
    assert len(parse_loop_topic(records)) == published['published']
    assert len(parse_candidates(records)) == sets[('candidates, all ranks (unverified)',
                                                   'place within 2 m')]['published']
    assert 'verified edges (pose within 0.5 m, 5 deg)' in capsys.readouterr().out


def test_verification_off_scores_candidates_only(bag, tmp_path) -> None:
    out = tmp_path / 'ev'
    assert main(['eval', '--bag', str(bag), '--base', 'tiny', '--protocol', 'none', '--loops',
                 '--loop-params', str(_params(tmp_path, verify='off')), '--threshold', '2',
                 '--stride', '1', '--out', str(out), '--no-progress']) == 0
    results = json.loads((out / 'loops' / 'results.json').read_text())
    assert not results['run']['verifying']
    assert not any(s['name'] == 'verified edges' for s in results['loops'])


def test_protocol_none_needs_loops(bag, tmp_path, capsys) -> None:
    assert main(['eval', '--bag', str(bag), '--base', 'tiny', '--protocol', 'none',
                 '--out', str(tmp_path / 'ev')]) != 0
    assert 'evaluates nothing without --loops' in capsys.readouterr().err


def test_loop_config_takes_dav2_settings_and_otherwise_keeps_the_parameters(
        tmp_path: Path) -> None:
    from dad_ros.depth.settings import DepthSettings
    from dad_ros.pipeline.node_config import NodeConfig
    from dad_ros.pipeline.replay import loop_config

    weights = tmp_path / 'dav2.pth'
    weights.write_bytes(b'')
    params = NodeConfig(verify='auto', depth_kind='relative', depth_input_size=280)
    kept = loop_config(params, 'base.ckpt', '', tmp_path / 'map', 'cpu')
    assert (kept.base_checkpoint, kept.dad_checkpoint, kept.map_path, kept.device) == (
        'base.ckpt', '', str(tmp_path / 'map'), 'cpu')
    assert (kept.verify, kept.insert_keyframes, kept.reset_map_on_start) == ('on', True, False)
    assert (kept.depth_source, kept.depth_kind, kept.depth_input_size) == (
        'topic', 'relative', 280)
    assert loop_config(params, 'b', '', tmp_path, 'cpu', DepthSettings('sensor')) == kept.replace(
        base_checkpoint='b', map_path=str(tmp_path))
    dav2 = loop_config(params.replace(verify='off'), 'b', 'dad.pt', tmp_path, 'cpu',
                       DepthSettings('dav2', str(weights), 'metric', 20.0, None, 'fp32'))
    assert (dav2.depth_source, dav2.depth_checkpoint, dav2.depth_kind) == (
        'dav2', str(weights), 'metric')
    assert (dav2.depth_metric_range_m, dav2.depth_input_size, dav2.verify) == (20.0, 0, 'off')
