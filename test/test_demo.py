"""The demo orchestrator's pure parts: its commands, the replayed node, targets and summary.

The scoring itself is the package's (`dad_ros.eval.loops.scoring`, `loop_report`; their tests).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from script_support import load_script


@pytest.fixture(scope='module')
def demo():
    return load_script('demo')


@pytest.fixture(scope='module')
def demo_base():
    return load_script('demo_base')


@pytest.fixture(scope='module')
def parser():
    from dad_ros.cli import build_parser

    return build_parser()


def test_every_command_parses_with_the_real_cli(demo, demo_base, parser, tmp_path) -> None:
    s = demo.Settings()
    base, dad, ft = tmp_path / 'b.ckpt', tmp_path / 'dad.pt', tmp_path / 'ft.pt'
    commands = [s.synth_args(s.forest_a, tmp_path / 'a'),
                demo.train_args(s, tmp_path / 'a', base, 'dad', tmp_path / 'r', 1),
                demo.train_args(s, tmp_path / 'a', base, 'rgb-finetune', tmp_path / 'f', 1),
                demo.eval_args(s, tmp_path / 'a', tmp_path / 'b', base, dad, ft, tmp_path / 'e'),
                demo_base.RECIPE.synth_args(101, tmp_path / 'base')]
    parsed = [parser.parse_args(c) for c in commands]
    assert parsed[0].seed == s.forest_a.seed and parsed[0].prefix == 'A'
    assert parsed[0].size == (320, 240) and parsed[0].detail == 1.0  # SIFT texture
    assert parsed[1].mode == 'dad' and parsed[2].mode == 'rgb-finetune'
    assert [Path(b).name for b in parsed[1].bags] == ['A-01', 'A-02', 'A-03', 'A-05', 'A-07']
    # the validation traversal is neither trained on nor evaluated, and the same for both rows
    assert [Path(b).name for b in parsed[1].val_bags] == ['A-08']
    assert parsed[2].val_bags == parsed[1].val_bags and parsed[2].bags == parsed[1].bags
    assert parsed[1].lr == s.dad_lr and parsed[2].lr == s.finetune_lr
    assert parsed[1].augment == parsed[2].augment == s.augment > 0
    # both trainings share one frame cache; every training of the demo is fp32
    assert parsed[1].cache_dir == parsed[2].cache_dir == str(tmp_path / 'cache')
    assert parsed[1].precision == parsed[2].precision == 'fp32'
    assert parsed[1].exclude_adjacent_s == parsed[2].exclude_adjacent_s == 30.0
    assert [Path(b).name for b in parsed[3].bags] == ['A-04', 'A-06', 'B-01', 'B-03']
    assert not {Path(b).name for b in parsed[3].bags} & {Path(b).name for b in
                                                         parsed[1].bags + parsed[1].val_bags}
    assert parsed[3].threshold == 25.0 and parsed[3].time_window == s.time_window_s
    assert (parsed[3].precision, parsed[3].backend) == ('fp32', 'torch')  # reference figures
    # the base's training forests are other seeds than the demo's, rendered without detail
    assert parsed[4].seed == 101 and parsed[4].prefix == 'B101' and parsed[4].detail == 0.0
    assert not {s.forest_a.seed, s.forest_b.seed} & set(demo_base.RECIPE.seeds)


def test_the_replayed_node_verifies_and_is_played_every_topic_it_reads(demo, parser,
                                                                      tmp_path) -> None:
    from dad_ros.params import params_yaml
    from dad_ros.pipeline.node_config import NodeConfig

    s = demo.Settings()
    values = demo.node_params(s, tmp_path / 'b.ckpt', tmp_path / 'd.pt', tmp_path / "it's map",
                              0.93)
    path = tmp_path / 'params.yaml'
    path.write_text(params_yaml(values))
    config = NodeConfig.from_yaml(path)
    assert config.min_score == pytest.approx(0.93)
    assert config.verifies and config.dad_checkpoint.endswith('d.pt')
    # the demo's revisit window (the scorer uses the same), the node's own top_k
    assert config.exclude_recent_s == s.exclude_recent_s == 60.0
    assert config.top_k == NodeConfig().top_k == s.top_k
    assert config.buffer_size >= s.frames  # every frame becomes a keyframe
    assert str(config.map_path).endswith("it's map")
    play = parser.parse_args(demo.play_args(s, tmp_path / 'B-01', config))
    # a verifying node reads CameraInfo: without it no loop could be verified
    assert set(play.topics) == {config.rgb_topic, config.depth_topic, config.odom_topic,
                                config.camera_info} and len(play.topics) == 4
    assert config.camera_info == '/camera/color/camera_info'
    assert play.rate == s.rate and play.wait_subscribers > 0
    unverified = NodeConfig.from_mapping({**values, 'verify': 'off'})
    assert config.camera_info not in parser.parse_args(
        demo.play_args(s, tmp_path / 'B-01', unverified)).topics


def test_the_replay_gets_a_shared_memory_segment_larger_than_an_rgbd_pair(demo) -> None:
    import xml.etree.ElementTree as ET

    env = demo.replay_env({'PATH': '/bin'})
    assert [env[v] for v in demo.PROFILE_VARIABLES] == [str(demo.DDS_PROFILE)] * 2
    assert env['PATH'] == '/bin'
    ns = {'p': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}
    root = ET.parse(demo.DDS_PROFILE).getroot()
    shm = [d for d in root.iterfind('.//p:transport_descriptor', ns)
           if d.findtext('p:type', namespaces=ns) == 'SHM']
    pair_320x240 = 320 * 240 * 3 + 320 * 240 * 4  # RGB8 + 32FC1 depth, as the demo's bags
    assert int(shm[0].findtext('p:segment_size', namespaces=ns)) >= 8 * pair_320x240
    participant = root.find('.//p:participant', ns)
    assert participant is not None and participant.get('is_default_profile') == 'true'
    # the user's own profile, or another middleware, is left alone
    mine = {'FASTRTPS_DEFAULT_PROFILES_FILE': '/etc/mine.xml'}
    assert demo.replay_env(mine) == mine
    cyclone = {'RMW_IMPLEMENTATION': 'rmw_cyclonedds_cpp'}
    assert demo.replay_env(cyclone) == cyclone


def _results(edges_correct: int, edges: int, ate: tuple[float, float],
             revisits: int = 100) -> dict:
    """A `write_report` result with the rows loop_targets reads."""
    row = {'name': 'verified edges', 'criterion': 'pose within 0.5 m, 5 deg',
           'published': edges, 'correct': edges_correct,
           'precision': edges_correct / edges if edges else None, 'curve': {'recall': [1.0]},
           'recall': min(1.0, edges_correct / revisits)}
    place = {**row, 'criterion': 'place within 25 m', 'correct': edges,
             'precision': 1.0 if edges else None}
    runs = [{'name': 'odometry only', 'ate_aligned_rmse_m': ate[0]},
            {'name': 'odometry + verified edges', 'ate_aligned_rmse_m': ate[1]}]
    return {'loops': [place, row], 'posegraph': {'runs': runs}}


def test_loop_targets_read_the_pose_verdict_and_the_aligned_ate(demo) -> None:
    met = demo.loop_targets(_results(199, 200, (6.0, 3.0)))
    assert met['precision'] == pytest.approx(0.995) and met['precision_met']
    assert met['ate_ratio_aligned'] == pytest.approx(0.5) and met['ate_met']
    # one wrong loop in 50 is 98 %: missed, although every loop is at the right place
    missed = demo.loop_targets(_results(49, 50, (6.0, 3.1)))
    assert not missed['precision_met'] and not missed['ate_met']
    assert (missed['verified_edges'], missed['verified_edges_correct']) == (50, 49)
    # nothing verified: no precision to speak of, and that is not a met target
    none = demo.loop_targets(_results(0, 0, (6.0, 6.0)))
    assert none['precision'] is None and not none['precision_met']
    assert demo.loop_targets({'loops': []})['ate_ratio_aligned'] is None


def test_issue_20s_targets_need_80_percent_of_revisits_and_a_015_ate_ratio(demo) -> None:
    met = demo.loop_targets(_results(80, 80, (10.0, 1.5), revisits=100))
    assert met['revisits_verified'] == pytest.approx(0.8) and met['revisits_met']
    assert met['ate_tight_met'] and met['ate_met']
    missed = demo.loop_targets(_results(79, 79, (10.0, 1.6), revisits=100))
    assert not missed['revisits_met'] and not missed['ate_tight_met'] and missed['ate_met']
    assert not demo.loop_targets({'loops': []})['revisits_met']


def test_the_summary_shows_both_tables_and_the_targets(demo, tmp_path) -> None:
    report = tmp_path / 'node' / 'posegraph'
    report.mkdir(parents=True)
    (report / 'table.md').write_text('## Loop closures\n\n| loops |\n\n## Pose graph (GTSAM)'
                                     '\n\n| trajectory |\n')
    results = _results(10, 10, (5.0, 1.0))
    scored = {'frames_in_bag': 390, 'keyframes': 388, 'results': results,
              'targets': demo.loop_targets(results), 'report': report,
              'plot': tmp_path / 'node' / 'loop_closures.png',
              'diagnostics': {'frames': 390, 'dropped_keyframes': 0, 'latency_ms': 120.0}}
    calib = {'min_score': 0.9, 'traversal': 'A-01', 'accepted': 5, 'precision': 0.8,
             'recall': 0.5, 'revisits': 8, 'rule': 'keeps 100% of the correct best matches'}
    path = demo.write_summary(tmp_path, demo.Settings(), calib, {}, scored, {'play': 40.0},
                              41.0)
    text = path.read_text()
    assert '### Loop closures' in text and '### Pose graph (GTSAM)' in text
    assert '10 of 10 verified loops correct' in text and '0.20x: **met**' in text
    assert '388 keyframes stored' in text and 'node/posegraph/trajectories.png' in text
    assert 'min_score 0.9000 (keeps 100% of the correct best matches on training' in text
    saved = json.loads((tmp_path / 'summary.json').read_text())['loop_closures']
    assert saved['targets']['ate_met'] is True
    assert all('curve' not in row for row in saved['loops'])  # curves stay in results.json


def test_markdown_table_shape(demo) -> None:
    text = demo.markdown_table(['a', 'b'], [[1, 2], ['x', 'y']])
    lines = text.splitlines()
    assert lines[0] == '| a | b |' and lines[1] == '| --- | --- |' and lines[3] == '| x | y |'
