"""Planning of the verification pairs (`dad_ros.sim.pairs`): specs, geometry, round trip.

Fast: specs only, no pixels (the renderer is tested in test_sim_pairs_style and the
verification tests). Expected values come from the documented geometry, not from the planner:
a true pair is 0.5 m to `max_distance` and at most `max_yaw_deg` apart, a far pair 45 m or
more, an alias a whole number of lattice rows 45-75 m away facing the same way modulo 90
degrees.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from types import SimpleNamespace
from typing import cast

import numpy as np
import pytest

from dad_ros.sim import pairs as gen
from dad_ros.sim.forest import Forest


def _plan(seed: int, layout: str, n_true: int, n_false: int, **kw: object) -> list[gen.PairSpec]:
    # Not cached across tests: a plan reused from an earlier test would hide from mutmut's
    # per-test coverage that this test runs the planner (its mutants then skip the test).
    return gen.plan_pairs(seed, layout, n_true, n_false, size=(160, 120), **kw)


def _spec(**kw: object) -> gen.PairSpec:
    base: dict[str, object] = dict(id='p', seed=1, layout='forest', kind='true',
                                   match=(0.0, 0.0, 0.0), query=(1.0, 0.0, 0.0), match_look=0,
                                   query_look=0, noise_seed=7)
    return gen.PairSpec(**{**base, **kw})


def _clear_of_trees(forest: Forest, x: float, y: float) -> bool:
    t, s = forest.trunks, forest.shrubs
    return bool(np.all(np.hypot(t['x'] - x, t['y'] - y) - t['r'] >= 0.5)
                and np.all(np.hypot(s['x'] - x, s['y'] - y) - s['r'] >= 0.3))


def _inside(forest: Forest, x: float, y: float) -> bool:
    x0, y0, x1, y1 = forest.bounds
    return x0 + 5 < x < x1 - 5 and y0 + 5 < y < y1 - 5


class _Line:
    """A straight path across open ground: only what the planner reads of a forest.

    On it a planned pose is checked against exact geometry (the path point it was drawn at is
    recorded), which a winding forest path with trees hides.
    """

    path_length = 200.0
    path_half_width = 1.2

    def __init__(self, heading: float = 0.6,
                 bounds: tuple[float, float, float, float] = (-1e4, -1e4, 1e4, 1e4)) -> None:
        self.heading = heading
        self.bounds = bounds
        empty = np.zeros(0, np.float32)
        self.trunks = self.shrubs = {'x': empty, 'y': empty, 'r': empty}
        self.path_distance = SimpleNamespace(sample=lambda x, y: np.zeros(len(x)))
        self.arcs: list[float] = []

    def direction(self) -> np.ndarray:
        return np.array([math.cos(self.heading), math.sin(self.heading)])

    def path_point(self, s: float) -> tuple[np.ndarray, np.float64]:
        self.arcs.append(float(s))
        return s * self.direction(), np.float64(self.heading)

    def forest(self) -> Forest:
        return cast(Forest, self)


def test_camera_pose_is_a_level_camera_at_mount_height_looking_along_yaw() -> None:
    yaw = 0.7
    pose = gen.camera_pose(2.0, -3.0, yaw)
    assert np.allclose(pose[:3, 3], [2.0, -3.0, 1.5])
    assert np.allclose(pose[3], [0, 0, 0, 1])
    # optical frame: z forward, x right, y down
    assert np.allclose(pose[:3, 2], [math.cos(yaw), math.sin(yaw), 0.0])
    assert np.allclose(pose[:3, 0], [math.sin(yaw), -math.cos(yaw), 0.0])
    assert np.allclose(pose[:3, 1], [0.0, 0.0, -1.0])
    assert np.allclose(gen.camera_pose(0.0, 0.0, 0.0, mount_height=0.4)[2, 3], 0.4)


def test_truth_maps_query_points_into_the_match_camera() -> None:
    # query 1 m ahead of the match, both facing +x: a point 1 m in front of the query is 2 m
    # in front of the match
    spec = _spec(match=(0.0, 0.0, 0.0), query=(1.0, 0.0, 0.0))
    assert np.allclose(spec.truth() @ [0.0, 0.0, 1.0, 1.0], [0.0, 0.0, 2.0, 1.0])
    assert np.allclose(_spec(query=(0.0, 0.0, 0.0)).truth(), np.eye(4))
    # query turned 90 degrees left at the match's place: its forward axis is the match's left,
    # i.e. the match's optical -x
    turned = _spec(query=(0.0, 0.0, math.pi / 2)).truth()
    assert np.allclose(turned @ [0.0, 0.0, 1.0, 1.0], [-1.0, 0.0, 0.0, 1.0])


def test_distance_yaw_difference_and_flags() -> None:
    spec = _spec(match=(1.0, 2.0, 3.0), query=(4.0, 6.0, -3.0), match_look=2, query_look=5)
    assert spec.distance() == pytest.approx(5.0)
    # 3 and -3 rad are 2*pi - 6 rad apart the short way
    assert spec.yaw_difference_deg() == pytest.approx(math.degrees(2 * math.pi - 6.0))
    assert _spec(query=(0.0, 0.0, math.pi)).yaw_difference_deg() == pytest.approx(180.0)
    assert _spec(query=(0.0, 0.0, -0.25)).yaw_difference_deg() == pytest.approx(
        math.degrees(0.25))
    assert not spec.same_look and _spec(match_look=3, query_look=3).same_look
    assert spec.is_true and not _spec(kind='far').is_true and not _spec(kind='alias').is_true


def test_spec_round_trips_with_every_field_and_defaults_for_old_files() -> None:
    spec = _spec(match=(1.5, -2.0, 0.25), query=(3.0, 4.0, -1.0), match_look=1, query_look=4,
                 width=320, height=200, style='hard')
    data = spec.as_dict()
    assert data['width'] == 320 and data['height'] == 200 and data['style'] == 'hard'
    assert data['match'] == (1.5, -2.0, 0.25) and data['noise_seed'] == 7
    assert gen.PairSpec.from_dict(data) == spec
    old = {k: v for k, v in data.items() if k not in ('width', 'height', 'style')}
    back = gen.PairSpec.from_dict({**old, 'match': [1, 2, 3]})  # JSON lists of ints
    assert (back.width, back.height, back.style) == (640, 480, 'default')
    assert back.match == (1.0, 2.0, 3.0) and all(isinstance(v, float) for v in back.match)
    assert gen.PairSpec.from_dict({**old, 'width': 99}).width == 99
    assert gen.PairSpec.from_dict({**old, 'height': 77}).height == 77


@pytest.mark.parametrize(('change', 'message'), [
    ({'extra': 1, 'more': 2}, 'unknown pair spec fields: extra, more'),
    ({'seed': True}, 'field seed must be an integer, not True'),
    ({'seed': 1.0}, 'field seed must be an integer'),
    ({'id': 5}, 'field id must be a string, not 5'),
    ({'width': '640'}, 'field width must be an integer'),
    ({'style': 1}, 'field style must be a string'),
    ({'match': [1.0, 2.0]}, r'field match must be three numbers \(x, y, yaw\), not \[1.0, 2.0\]'),
    ({'query': [1.0, 2.0, 3.0, 4.0]}, 'field query must be three numbers'),
    ({'query': [1.0, True, 3.0]}, 'field query must be three numbers'),
    ({'query': [1.0, 'a', 3.0]}, 'field query must be three numbers'),
    ({'query': 'abc'}, 'field query must be three numbers'),
])
def test_bad_spec_fields_are_type_errors_naming_the_field(change: dict, message: str) -> None:
    data = {**_spec().as_dict(), **change}
    with pytest.raises(TypeError, match=message):
        gen.PairSpec.from_dict(data)


@pytest.mark.parametrize('name', ['id', 'seed', 'layout', 'kind', 'match', 'query',
                                  'match_look', 'query_look', 'noise_seed'])
def test_a_missing_required_field_is_named(name: str) -> None:
    data = {k: v for k, v in _spec().as_dict().items() if k != name}
    with pytest.raises(TypeError, match=f"pair spec has no field '{name}'"):
        gen.PairSpec.from_dict(data)


def test_forest_plan_has_the_asked_counts_names_and_size() -> None:
    specs = _plan(5, 'forest', 3, 2)
    assert [s.id for s in specs] == ['f5-true-000', 'f5-true-001', 'f5-true-002',
                                     'f5-far-000', 'f5-far-001']
    assert [s.kind for s in specs] == ['true'] * 3 + ['far'] * 2
    assert all((s.seed, s.layout, s.width, s.height, s.style) == (5, 'forest', 160, 120,
                                                                  'default') for s in specs)
    assert all(0 <= s.noise_seed < 2**31 for s in specs)
    assert len({s.noise_seed for s in specs}) == len(specs)
    assert gen.plan_pairs(5, 'forest', 3, 2, size=(160, 120)) == specs  # deterministic
    assert gen.plan_pairs(5, 'forest', 0, 0) == []
    many = _plan(5, 'forest', 30, 10)  # noise seeds: 31-bit draws, so 40 never repeat
    assert len({s.noise_seed for s in many}) == 40 and max(s.noise_seed for s in many) >= 2**30


def test_a_match_without_a_query_is_replaced_and_the_plan_keeps_its_counts(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # every other query search fails (as it does for a match hemmed in by trees): the plan
    # draws another match instead of stopping, and numbers the pairs it made without gaps
    def flaky(find: Callable[..., object]) -> Callable[..., object]:
        calls = [0]

        def query(*args: object, **kw: object) -> object:
            calls[0] += 1
            return None if calls[0] % 2 else find(*args, **kw)
        return query

    for name in ('_true_query', '_far_query', '_alias_query'):
        monkeypatch.setattr(gen, name, flaky(getattr(gen, name)))
    specs = gen.plan_pairs(6, 'plantation', 2, 4, size=(160, 120))
    assert [s.id for s in specs] == ['p6-true-000', 'p6-true-001', 'p6-alias-000',
                                     'p6-alias-001', 'p6-far-000', 'p6-far-001']


def test_plantation_false_pairs_are_half_aliases_half_far() -> None:
    specs = _plan(6, 'plantation', 1, 3)
    assert [s.id for s in specs] == ['p6-true-000', 'p6-alias-000', 'p6-alias-001',
                                     'p6-far-000']
    assert [s.kind for s in _plan(6, 'plantation', 0, 2)] == ['alias', 'far']


def test_true_pairs_are_revisits_within_the_limits_on_free_ground() -> None:
    for seed, layout in ((5, 'forest'), (6, 'plantation')):
        forest = Forest(seed, path_length=200.0,
                        tree_spacing=gen.PLANTATION_SPACING if layout == 'plantation' else 4.0,
                        layout=layout, detail=1.0)
        for spec in _plan(seed, layout, 12, 0):
            assert 0.5 <= spec.distance() <= 4.0
            assert spec.yaw_difference_deg() <= 30.0
            for x, y, yaw in (spec.match, spec.query):
                assert _inside(forest, x, y) and _clear_of_trees(forest, x, y)
                assert -math.pi <= yaw < math.pi
            qx, qy, _ = spec.query
            near = forest.path_distance.sample(np.array([qx]), np.array([qy]))[0]
            assert near < forest.path_half_width + 1.5
            mx, my, _ = spec.match
            on = forest.path_distance.sample(np.array([mx]), np.array([my]))[0]
            assert on <= 0.8 + 0.2  # a keyframe drives within 0.8 m of the path centre
    tight = _plan(5, 'forest', 10, 0, max_distance=1.0, max_yaw_deg=5.0)
    assert all(0.5 <= s.distance() <= 1.0 and s.yaw_difference_deg() <= 5.0 for s in tight)
    wide = _plan(5, 'forest', 30, 0)
    assert max(s.distance() for s in wide) > 2.5  # the limits are used, not just met
    assert max(s.yaw_difference_deg() for s in wide) > 15.0


def test_keyframes_face_along_the_path_either_way() -> None:
    forest = Forest(5, path_length=200.0, tree_spacing=4.0, layout='forest', detail=1.0)
    reversed_count = 0
    specs = _plan(5, 'forest', 30, 10)
    points = [forest.path_point(v) for v in np.linspace(0.0, forest.path_length, 2000)]
    for spec in specs:
        x, y, yaw = spec.match
        # the path's heading at the nearest path point
        near = min(points, key=lambda p: math.hypot(p[0][0] - x, p[0][1] - y))
        off = (yaw - float(near[1]) + math.pi) % (2 * math.pi) - math.pi
        if abs(off) > math.pi / 2:
            reversed_count += 1
            off = (off + 2 * math.pi) % (2 * math.pi) - math.pi
        assert min(abs(off), abs(abs(off) - math.pi)) <= math.radians(8.0 + 3.0)
    assert 0 < reversed_count < len(specs) * 0.6  # about 30 % drive the other way


def test_far_pairs_are_45_m_or_more_apart() -> None:
    specs = [s for s in _plan(5, 'forest', 0, 8) + _plan(6, 'plantation', 0, 8)
             if s.kind == 'far']
    assert len(specs) == 12
    assert all(s.distance() >= 45.0 for s in specs)


def test_alias_pairs_are_whole_lattice_rows_apart_facing_the_same_way_modulo_90() -> None:
    specs = [s for s in _plan(6, 'plantation', 0, 16) if s.kind == 'alias']
    assert len(specs) == 8
    quarters = set()
    for spec in specs:
        dx = (spec.query[0] - spec.match[0]) / gen.PLANTATION_SPACING
        dy = (spec.query[1] - spec.match[1]) / gen.PLANTATION_SPACING
        assert abs(dx - round(dx)) < 1e-9 and abs(dy - round(dy)) < 1e-9
        assert 45.0 <= spec.distance() <= 75.0
        turn = math.degrees((spec.query[2] - spec.match[2]) % (2 * math.pi))
        quarter = round(turn / 90.0) % 4
        quarters.add(quarter)
        off = (turn - 90.0 * round(turn / 90.0))
        assert abs(off) <= 3.0 + 1e-9
    assert len(quarters) >= 3  # any of the four headings, not only the match's


def test_looks_are_half_shared_and_otherwise_differ() -> None:
    rng = np.random.default_rng(3)
    draws = [gen._looks(rng) for _ in range(4000)]
    same = sum(a == b for a, b in draws) / len(draws)
    assert 0.46 < same < 0.54
    assert {a for a, _ in draws} == set(range(gen.LOOKS))
    assert {b for _, b in draws} == set(range(gen.LOOKS))
    differ = [(a, b) for a, b in draws if a != b]
    # every ordered pair of distinct looks is drawn about equally often
    counts = {(a, b): 0 for a in range(gen.LOOKS) for b in range(gen.LOOKS) if a != b}
    for pair in differ:
        counts[pair] += 1
    expect = len(differ) / len(counts)
    assert all(0.6 * expect < c < 1.4 * expect for c in counts.values())
    specs = _plan(5, 'forest', 30, 10)
    assert all(0 <= s.match_look < gen.LOOKS and 0 <= s.query_look < gen.LOOKS for s in specs)
    assert 0 < sum(s.same_look for s in specs) < len(specs)


def test_plan_set_is_every_seed_in_order_and_styles_are_named_apart() -> None:
    seeds = {'forest': (5, 7), 'plantation': (6,)}
    got = gen.plan_set(seeds, 1, 2, size=(160, 120))
    want = (gen.plan_pairs(5, 'forest', 1, 2, size=(160, 120))
            + gen.plan_pairs(7, 'forest', 1, 2, size=(160, 120))
            + gen.plan_pairs(6, 'plantation', 1, 2, size=(160, 120)))
    assert got == want
    assert gen.plan_set({'forest': (5,)}, 1, 0)[0].width == 640  # the default size
    hard = gen.plan_set({'forest': (5,)}, 1, 0, size=(160, 120), style='hard')
    assert hard[0].id == 'hf5-true-000' and hard[0].style == 'hard'


def test_unknown_layouts_and_styles_are_refused_by_name() -> None:
    layouts = r"\(\('forest', 'plantation'\)\)"
    with pytest.raises(ValueError, match=rf"unknown layout 'meadow' {layouts}"):
        gen.plan_pairs(5, 'meadow', 1, 0)
    with pytest.raises(ValueError, match=r"unknown pair style 'brutal' \(\('default', 'hard'\)\)"):
        gen._style('brutal')


def test_forests_are_built_to_the_layout_and_cached() -> None:
    cache: gen.ForestCache = {}
    plantation = gen._forest(6, 'plantation', cache)
    assert plantation.lattice[2] == gen.PLANTATION_SPACING
    assert gen._forest(6, 'plantation', cache) is plantation
    assert list(cache) == [(6, 'plantation', 'default')]
    hard = gen._forest(6, 'plantation', cache, style='hard')
    assert hard is not plantation and hard.species == 'varied' and hard.undergrowth == 0.5
    assert plantation.species == 'classic' and plantation.detail == 1.0
    assert plantation.path_length == 200.0
    forest = gen._forest(5, 'forest')
    assert forest.layout == 'forest' and gen._forest(5, 'forest') is not forest
    # a natural forest is planted 4 m apart (3 m is the plantation's lattice)
    reference = Forest(5, path_length=200.0, tree_spacing=4.0, layout='forest', detail=1.0)
    assert np.array_equal(forest.trunks['x'], reference.trunks['x'])
    assert np.array_equal(forest.trunks['y'], reference.trunks['y'])


def test_alias_queries_span_the_whole_band_and_all_four_headings() -> None:
    forest = gen._forest(6, 'plantation')
    match = _plan(6, 'plantation', 0, 2)[0].match
    rng = np.random.default_rng(11)
    found = [gen._alias_query(forest, match, rng) for _ in range(400)]
    got = [q for q in found if q is not None]
    assert len(got) >= 390  # an alias is almost always found (500 tries)
    dist = np.array([math.hypot(q[0] - match[0], q[1] - match[1]) for q in got])
    assert dist.min() == pytest.approx(45.0) and dist.max() == pytest.approx(75.0)  # inclusive
    assert np.all((dist >= 45.0 - 1e-9) & (dist <= 75.0 + 1e-9))
    turn = np.degrees(np.array([(q[2] - match[2]) % (2 * math.pi) for q in got]))
    quarter = np.round(turn / 90.0) % 4
    counts = np.bincount(quarter.astype(int), minlength=4)
    assert np.all(np.abs(counts / len(got) - 0.25) < 0.07)  # each heading about a quarter
    off = turn - 90.0 * np.round(turn / 90.0)
    assert np.all(np.abs(off) <= 3.0 + 1e-9)
    assert off.min() < -2.0 and off.max() > 2.0  # the wobble is +-3 degrees


def test_far_queries_are_45_m_or_more_away_in_any_direction() -> None:
    forest = gen._forest(5, 'forest')
    match = _plan(5, 'forest', 0, 1)[0].match
    rng = np.random.default_rng(4)
    got = [q for q in (gen._far_query(forest, match, rng) for _ in range(150)) if q is not None]
    assert len(got) >= 145
    dx = np.array([q[0] - match[0] for q in got])
    dy = np.array([q[1] - match[1] for q in got])
    dist = np.hypot(dx, dy)
    assert dist.min() >= 45.0
    assert dist.min() < 45.5  # the bound is 45 m, not more
    # diagonal: neither axis alone is 45 m, only the distance
    assert np.any((np.abs(dx) < 45.0) & (np.abs(dy) < 45.0))


def test_true_queries_surround_the_match_and_turn_both_ways() -> None:
    forest = gen._forest(5, 'forest')
    match = _plan(5, 'forest', 1, 0)[0].match
    rng = np.random.default_rng(8)
    got = [q for q in (gen._true_query(forest, match, rng, 4.0, 30.0) for _ in range(150))
           if q is not None]
    assert len(got) >= 100
    bearing = np.array([math.atan2(q[1] - match[1], q[0] - match[0]) for q in got])
    # every direction from the match where the path allows: both halves of the circle
    relative = (bearing - match[2] + math.pi) % (2 * math.pi) - math.pi
    assert np.any(relative > 0.5) and np.any(relative < -0.5)
    assert np.any(np.abs(relative) < math.pi / 2) and np.any(np.abs(relative) > math.pi / 2)
    turn = np.degrees([(q[2] - match[2] + math.pi) % (2 * math.pi) - math.pi for q in got])
    assert np.all(np.abs(turn) <= 30.0 + 1e-9)
    assert turn.min() < -20.0 and turn.max() > 20.0


def test_clear_ground_keeps_away_from_trunks_shrubs_and_the_edge() -> None:
    forest = gen._forest(5, 'forest')
    t, s = forest.trunks, forest.shrubs
    x0, y0, x1, y1 = forest.bounds
    for k in range(len(t['x'])):  # a trunk well inside, with nothing else within 3 m
        tx, ty, tr = float(t['x'][k]), float(t['y'][k]), float(t['r'][k])
        others = np.hypot(t['x'] - tx, t['y'] - ty) - t['r']
        bushes = np.hypot(s['x'] - tx, s['y'] - ty) - s['r']
        if (np.sort(others)[1] > 3.0 and bushes.min() > 3.0 and _inside(forest, tx - 3, ty)
                and _inside(forest, tx + 3, ty)):
            break
    else:
        pytest.fail('no lone trunk')
    assert gen._clear(forest, tx + tr + 0.6, ty) and gen._clear(forest, tx - tr - 0.6, ty)
    assert not gen._clear(forest, tx + tr + 0.4, ty)
    assert not gen._clear(forest, tx, ty - tr - 0.4)
    for k in range(len(s['x'])):  # a shrub alone
        sx, sy, sr = float(s['x'][k]), float(s['y'][k]), float(s['r'][k])
        near = (np.hypot(t['x'] - sx, t['y'] - sy) - t['r']).min()
        bushes = np.sort(np.hypot(s['x'] - sx, s['y'] - sy) - s['r'])
        if (near > 2.0 and bushes[1] > 2.0 and _inside(forest, sx - 2, sy)
                and _inside(forest, sx, sy + 2)):
            break
    else:
        pytest.fail('no lone shrub')
    assert gen._clear(forest, sx - sr - 0.4, sy)
    assert not gen._clear(forest, sx - sr - 0.2, sy) and not gen._clear(forest, sx, sy + sr + 0.2)
    # 5 m from every edge of the world
    xs, ys = np.linspace(x0 + 6, x1 - 6, 40), np.linspace(y0 + 6, y1 - 6, 40)
    grid = [(x, y) for x in xs for y in ys]
    free = [(x, y) for x, y in grid if gen._clear(forest, x, y)]
    assert free
    fx, fy = free[len(free) // 2]
    for x, y in ((x0 + 4.9, fy), (x1 - 4.9, fy), (fx, y0 + 4.9), (fx, y1 - 4.9)):
        assert not gen._clear(forest, x, y)


def test_keyframes_sit_square_to_the_path_within_0_8_m_facing_along_it_30_percent_reversed(
) -> None:
    line = _Line()
    rng = np.random.default_rng(5)
    poses = np.array([gen._keyframe_pose(line.forest(), rng) for _ in range(3000)])
    assert len(line.arcs) == len(poses)  # open ground: every first draw is kept
    arcs = np.array(line.arcs)
    # the whole path, from its start
    assert arcs.min() < 1.0 and arcs.max() > line.path_length - 1.0
    offset = poses[:, :2] - arcs[:, None] * line.direction()
    left = np.array([-math.sin(line.heading), math.cos(line.heading)])
    assert np.all(np.abs(offset @ line.direction()) < 1e-9)  # sideways only, not along
    lateral = offset @ left
    assert np.all(np.abs(lateral) <= 0.8) and lateral.min() < -0.75 and lateral.max() > 0.75
    off = (poses[:, 2] - line.heading + math.pi) % (2 * math.pi) - math.pi
    back = np.abs(off) > math.pi / 2
    assert 0.27 < back.mean() < 0.33  # 30 % drive the other way
    off[back] = (off[back] + 2 * math.pi) % (2 * math.pi) - math.pi
    wobble = np.degrees(off)
    assert np.all(np.abs(wobble) <= 8.0 + 1e-9) and wobble.min() < -7.0 and wobble.max() > 7.0
    assert np.all((poses[:, 2] >= -math.pi) & (poses[:, 2] < math.pi))


def test_a_path_without_free_ground_is_an_error_naming_it() -> None:
    line = _Line(bounds=(0.0, 0.0, 8.0, 8.0))  # no point is 5 m inside every edge
    with pytest.raises(RuntimeError, match='^no free camera position on the path$'):
        gen._keyframe_pose(line.forest(), np.random.default_rng(0))


def test_true_queries_on_open_ground_come_from_every_bearing() -> None:
    line = _Line()
    match = (50.0, 20.0, 0.3)
    rng = np.random.default_rng(9)
    got = [gen._true_query(line.forest(), match, rng, 4.0, 30.0) for _ in range(2000)]
    assert all(q is not None for q in got)  # open ground: the first draw is kept
    q = np.array(got)
    dist = np.hypot(q[:, 0] - match[0], q[:, 1] - match[1])
    assert np.all((dist >= 0.5) & (dist <= 4.0)) and dist.min() < 0.6 and dist.max() > 3.9
    bearing = np.arctan2(q[:, 1] - match[1], q[:, 0] - match[0])
    counts = np.histogram(bearing, bins=8, range=(-math.pi, math.pi))[0]
    assert np.all(np.abs(counts / len(q) - 1 / 8) < 0.03)  # each eighth of the circle alike


def test_hard_pairs_stand_clear_of_the_hard_forests_undergrowth() -> None:
    # planned in the forest they are rendered in: the hard style's undergrowth adds shrubs
    hard = gen._forest(5, 'forest', style='hard')
    for spec in _plan(5, 'forest', 60, 20, style='hard'):
        for x, y, _ in (spec.match, spec.query):
            assert _inside(hard, x, y) and _clear_of_trees(hard, x, y)


def test_clear_ground_starts_just_past_5_m_from_each_edge() -> None:
    forest = gen._forest(5, 'forest')
    x0, y0, x1, y1 = forest.bounds
    along_x = np.linspace(x0 + 10, x1 - 10, 200)
    along_y = np.linspace(y0 + 10, y1 - 10, 200)
    # (the edge's coordinate, inward direction, whether it bounds x) for each edge
    for edge, inward, is_x in ((x0, 1, True), (x1, -1, True), (y0, 1, False), (y1, -1, False)):
        def point(depth: float, v: float, edge: float = edge, inward: int = inward,
                  is_x: bool = is_x) -> tuple[float, float]:
            c = edge + inward * depth
            return (c, v) if is_x else (v, c)

        v = next(v for v in (along_y if is_x else along_x)
                 if _clear_of_trees(forest, *point(5, v))
                 and _clear_of_trees(forest, *point(5.5, v)))  # tree-free ground at the edge
        assert gen._clear(forest, *point(5.5, v))  # half a metre past the 5 m margin: free
        assert not gen._clear(forest, *point(5, v))  # the margin itself is out


def test_clear_ground_allows_exactly_the_clearance_from_bark_and_shrubs() -> None:
    forest = gen._forest(5, 'forest')
    t, s = forest.trunks, forest.shrubs
    # a point on the x axis of a trunk (or shrub) whose clearance, as the forest's float32
    # fields give it, is exactly 0.5 m (0.3 m) and nothing else is nearer than allowed
    for fields, limit, other, other_limit in ((t, 0.5, s, 0.3), (s, 0.3, t, 0.5)):
        for k in range(len(fields['x'])):
            cx, cy, r = float(fields['x'][k]), float(fields['y'][k]), float(fields['r'][k])
            x = cx + r + limit
            gap = np.hypot(fields['x'] - x, fields['y'] - cy) - fields['r']
            rest = np.hypot(other['x'] - x, other['y'] - cy) - other['r']
            if (gap[k] == limit and np.sum(gap < limit + 0.2) == 1 and rest.min() > other_limit
                    and _inside(forest, x, cy)):
                break
        else:
            pytest.fail('no point exactly at the clearance')
        assert gen._clear(forest, x, cy)  # exactly the clearance is enough
        assert not gen._clear(forest, x - 0.05, cy)
