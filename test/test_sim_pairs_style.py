"""The hard pair generator: forest variety and camera defects as options (`Style`)."""

from __future__ import annotations

import numpy as np
import pytest

from dad_ros.errors import ConfigError
from dad_ros.sim import pairs as gen
from dad_ros.sim.forest import Camera, Forest


def test_varied_species_keep_the_geometry_and_add_barks() -> None:
    classic = Forest(3, path_length=60.0, detail=1.0)
    varied = Forest(3, path_length=60.0, detail=1.0, species='varied')
    for key in ('x', 'y', 'r', 'lx', 'ly'):
        assert np.array_equal(classic.trunks[key], varied.trunks[key])
    assert classic.trunks['bark'].max() < 4 <= varied.trunks['bark'].max()
    pose = (*classic.path_point(10.0)[0], float(classic.path_point(10.0)[1]))
    cam = Camera(160, 120)
    rgb_c, depth_c = classic.render(*pose, cam)
    rgb_v, depth_v = varied.render(*pose, cam)
    assert np.array_equal(np.isnan(depth_c), np.isnan(depth_v))
    assert np.nanmax(np.abs(depth_c - depth_v)) == 0.0
    assert np.abs(rgb_c.astype(int) - rgb_v.astype(int)).mean() > 2.0


def test_a_varied_plantation_stays_one_species() -> None:
    forest = Forest(4, path_length=60.0, layout='plantation', tree_spacing=3.0, species='varied')
    assert len(np.unique(forest.trunks['bark'])) == 1


def test_undergrowth_adds_plants_off_the_path_and_keeps_the_others() -> None:
    plain = Forest(3, path_length=60.0)
    dense = Forest(3, path_length=60.0, undergrowth=0.5)
    n = plain.shrubs['x'].size
    assert dense.shrubs['x'].size > 2 * n
    assert np.array_equal(dense.shrubs['x'][:n], plain.shrubs['x'])
    extra_x, extra_y = dense.shrubs['x'][n:], dense.shrubs['y'][n:]
    off = dense.path_distance.sample(extra_x, extra_y) - dense.shrubs['r'][n:]
    assert off.min() > dense.path_half_width


def test_bad_forest_options_are_one_line_errors() -> None:
    with pytest.raises(ConfigError, match='species'):
        Forest(3, path_length=60.0, species='oak')
    with pytest.raises(ConfigError, match='undergrowth'):
        Forest(3, path_length=60.0, undergrowth=2.0)


def test_hard_specs_are_named_apart_and_round_trip() -> None:
    hard = gen.plan_pairs(5, 'forest', 2, 1, size=(160, 120), style='hard')
    assert [s.id for s in hard] == ['hf5-true-000', 'hf5-true-001', 'hf5-far-000']
    assert all(s.style == 'hard' for s in hard)
    assert gen.PairSpec.from_dict(hard[0].as_dict()) == hard[0]
    old = {k: v for k, v in hard[0].as_dict().items() if k != 'style'}  # an older truth file
    assert gen.PairSpec.from_dict(old).style == 'default'
    truth = hard[0].truth()
    assert np.allclose(truth[3], [0, 0, 0, 1]) and hard[0].distance() > 0.4


def test_unknown_styles_and_depth_models_are_refused() -> None:
    with pytest.raises(ValueError, match='unknown pair style'):
        gen.plan_pairs(5, 'forest', 1, 0, style='brutal')
    with pytest.raises(ValueError, match='unknown depth models'):
        gen.Style(depth_models=('lidar',))


def test_hard_render_is_deterministic_and_harder_than_default() -> None:
    spec = gen.plan_pairs(5, 'forest', 1, 0, size=(160, 120), style='hard')[0]
    a, b = gen.render_pair(spec), gen.render_pair(spec)
    assert np.array_equal(a.query_rgb, b.query_rgb)
    assert np.array_equal(a.match_depth, b.match_depth, equal_nan=True)
    soft = gen.render_pair(gen.PairSpec(**{**spec.as_dict(), 'style': 'default'}))
    assert not np.array_equal(a.query_rgb, soft.query_rgb)


def test_every_depth_model_is_drawn_in_a_hard_set() -> None:
    specs = gen.plan_pairs(5, 'forest', 24, 0, size=(160, 120), style='hard')
    models = {gen.sensor_of(s) for s in specs}
    assert models == set(gen.STYLES['hard'].depth_models)
    assert {gen.sensor_of(s) for s in gen.plan_pairs(5, 'forest', 4, 0)} == {'quadratic'}
