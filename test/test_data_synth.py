"""The synthetic forest: determinism, exact geometry, traversal overlap, bags with true poses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dad_ros.data import read_bag
from dad_ros.errors import ConfigError
from dad_ros.sim.forest import (
    Appearance,
    Camera,
    Forest,
    camera_pose,
    generate_traversal,
    plan_traversal,
    pose_at,
    world_origin,
    write_traversal,
)

SMALL = Camera(width=64, height=48)


@pytest.fixture(scope='module')
def forest() -> Forest:
    return Forest(5, path_length=120.0)


def test_same_seed_same_frames_other_seed_other_forest(forest) -> None:
    a = list(generate_traversal(Forest(5, path_length=120.0), 1, frames=3, size=(64, 48)))
    b = list(generate_traversal(forest, 1, frames=3, size=(64, 48)))
    for fa, fb in zip(a, b, strict=True):
        np.testing.assert_array_equal(fa.rgb, fb.rgb)
        np.testing.assert_array_equal(fa.depth, fb.depth)
        assert fa.stamp == fb.stamp
    other = Forest(6, path_length=120.0)
    assert not np.allclose(other.path, forest.path)
    assert len(other.trunks['x']) != len(forest.trunks['x']) or not np.allclose(
        other.trunks['x'], forest.trunks['x'])


def test_geometry_is_fixed_while_appearance_changes(forest) -> None:
    (x, y), heading = forest.path_point(30.0)
    looks = [Appearance.for_traversal(5, i) for i in range(4)]
    renders = [forest.render(float(x), float(y), float(heading), SMALL, look) for look in looks]
    for rgb, depth in renders[1:]:
        np.testing.assert_array_equal(depth, renders[0][1])
        assert np.abs(rgb.astype(int) - renders[0][0]).mean() > 8
    assert len(set(looks)) == 4


def test_single_trunk_depth_is_exact() -> None:
    forest = Forest(1, path_length=60.0)
    forest.trunks = {k: v[:1].copy() for k, v in forest.trunks.items()}
    forest.trunks.update(x=np.float32([5.0]), y=np.float32([0.0]), r=np.float32([0.3]),
                         lx=np.float32([0.0]), ly=np.float32([0.0]))
    forest.shrubs = {k: v[:0] for k, v in forest.shrubs.items()}
    cam = Camera(width=65, height=48)  # odd width: a pixel ray right on the optical axis
    rgb, depth = forest.render(0.0, 0.0, 0.0, cam, Appearance())
    centre = depth[:20, 32]  # above the horizon: trunk or nothing, never ground
    np.testing.assert_allclose(centre[np.isfinite(centre)], 4.7, atol=1e-4)
    # a column's ray (x_n, 1) * Z meets the circle at the root of a quadratic in Z
    xn = (34 + 0.5 - cam.cx) / cam.fx
    qa, qb, qc = 1 + xn * xn, 5.0, 25 - 0.09
    expected = (qb - math.sqrt(qb * qb - qa * qc)) / qa
    assert depth[10, 34] == pytest.approx(expected, abs=1e-4)
    assert not depth[10, 45] < 10  # that column misses the trunk: canopy or sky behind it
    # rows below the horizon that miss the trunk see the ground at h * f / (v + 0.5 - cy)
    v = 47
    ground = cam.mount_height * cam.fx / (v + 0.5 - cam.cy)
    assert depth[v, 0] == pytest.approx(ground, rel=1e-5)
    assert rgb.dtype == np.uint8 and rgb.shape == (48, 65, 3)


def test_leaning_trunk_matches_a_per_pixel_reference() -> None:
    forest = Forest(2, path_length=60.0)
    forest.trunks = {k: v[:1].copy() for k, v in forest.trunks.items()}
    forest.trunks.update(x=np.float32([6.0]), y=np.float32([0.5]), r=np.float32([0.4]),
                         lx=np.float32([0.1]), ly=np.float32([0.08]))
    forest.shrubs = {k: v[:0] for k, v in forest.shrubs.items()}
    cam = Camera(width=48, height=48)
    _, depth = forest.render(0.0, 0.0, 0.0, cam, Appearance())
    # exact: a pixel ray (forward Z, lateral -x_n Z, up -y_n Z) meets the tilted axis circle
    hits = misses = 0
    for v in range(0, 20):
        for u in range(cam.width):
            xn, yn = (u + 0.5 - cam.cx) / cam.fx, (v + 0.5 - cam.cy) / cam.fx
            zs = np.linspace(0.1, 12, 6000)
            h = cam.mount_height - yn * zs
            px, py = zs, -xn * zs
            cx, cy = 6.0 + 0.1 * h, 0.5 + 0.08 * h
            inside = (px - cx) ** 2 + (py - cy) ** 2 <= 0.16
            if inside.any():
                hits += 1
                ref = zs[np.argmax(inside)]
                if np.isfinite(depth[v, u]) and abs(depth[v, u] - ref) < 0.15:
                    continue
                misses += 1
    assert hits > 50
    assert misses <= 0.1 * hits  # band edges may shift the silhouette by a pixel


def test_depth_range_and_no_return(forest) -> None:
    (x, y), heading = forest.path_point(10.0)
    _, depth = forest.render(float(x), float(y), float(heading), Camera(160, 120))
    valid = depth[np.isfinite(depth)]
    assert valid.size > 0.5 * depth.size
    assert valid.min() > 0 and valid.max() <= forest.max_range
    assert np.isnan(depth).any()  # sky gaps and far ground have no return
    _, noisy = forest.render(float(x), float(y), float(heading), Camera(160, 120),
                             depth_noise=0.001, noise_seed=1)
    both = np.isfinite(noisy) & np.isfinite(depth)
    relative = (noisy[both] - depth[both]) / depth[both] ** 2
    assert np.std(relative) == pytest.approx(0.001, rel=0.2)  # sigma = 0.001 * Z^2


def test_traversals_overlap_revisit_and_span_distinct_places() -> None:
    forest = Forest(5)  # the default 200 m loop
    frames, fps, speed = 121, 1.0, 2.0
    distance = (frames - 1) * speed / fps  # 240 m: traversal 0 comes round again
    plans = [plan_traversal(forest, i, distance, speed) for i in range(3)]
    assert [p.kind for p in plans] == ['forward', 'reverse', 'partial']
    track = [np.array([pose_at(forest, p, p.t0 + k / fps).position[:2] for k in range(frames)])
             for p in plans]
    near0 = [np.linalg.norm(t[:, None] - track[0][None], axis=2).min(axis=1) for t in track]
    assert near0[1].max() < 2.0  # the reverse run drives the same stretch
    assert (near0[2] < 25).mean() > 0.4  # partial overlap
    d00 = np.linalg.norm(track[0][:, None] - track[0][None], axis=2)
    assert d00.max() > 50  # places 50 m apart exist
    gap = np.abs(np.arange(frames)[:, None] - np.arange(frames)[None])
    assert (d00[gap > 80] < 5).any()  # traversal 0 comes back to where it started
    headings = [pose_at(forest, p, p.t0 + 5.0).yaw for p in plans[:2]]
    assert abs(math.remainder(headings[0] - headings[1], 2 * math.pi)) > 2.0  # opposite ways
    assert len({p.t0 for p in plans}) == 3


def test_forests_of_different_seeds_lie_apart_in_the_world_frame() -> None:
    assert world_origin(0) == (0.0, 0.0)
    origins = {world_origin(s) for s in range(250)}
    assert len(origins) == 250  # one grid cell per seed
    a, b = Forest(1, path_length=120.0), Forest(2, path_length=120.0)
    tracks = []
    for forest in (a, b):
        plan = plan_traversal(forest, 0, 100.0)
        local = np.array([camera_pose(forest, plan, t)[:2] for t in range(0, 50, 5)])
        world = np.array([pose_at(forest, plan, plan.t0 + t).position[:2]
                          for t in range(0, 50, 5)])
        np.testing.assert_allclose(world - local, np.tile(forest.origin, (len(local), 1)))
        tracks.append(world)
    gap = np.linalg.norm(tracks[0][:, None] - tracks[1][None], axis=2).min()
    assert gap > 1000  # no place of forest 1 is a positive (or even a near miss) of forest 2


def test_bad_parameters() -> None:
    with pytest.raises(ConfigError, match='path_length'):
        Forest(0, path_length=5)
    with pytest.raises(ConfigError, match='path_length'):
        Forest(0, path_length=20_000)
    with pytest.raises(ConfigError, match='seed'):
        world_origin(-1)
    with pytest.raises(ConfigError, match='frames must be'):
        next(generate_traversal(Forest(0, path_length=60), frames=0))
    with pytest.raises(ConfigError, match='unknown traversal kind'):
        plan_traversal(Forest(0, path_length=60), 0, 10, kind='sideways')


@pytest.mark.parametrize(('storage', 'encoding'), [('sqlite3', '32FC1'), ('mcap', '16UC1')])
def test_bag_read_back_matches_ground_truth(tmp_path, forest, storage, encoding) -> None:
    path = tmp_path / 'S-01'
    kw = dict(frames=6, size=(48, 36), fps=5.0, speed=2.0)
    assert write_traversal(forest, 2, path, storage=storage, depth_encoding=encoding, **kw) == 6
    truth = list(generate_traversal(forest, 2, **kw))
    reader = read_bag(path)
    frames = list(reader)
    assert reader.stats.frames == 6 and reader.stats.unmatched == 0
    assert reader.stats.read['/odom'] > 30
    plan = plan_traversal(forest, 2, 5 * 2.0 / 5.0, 2.0)
    for got, want in zip(frames, truth, strict=True):
        assert got.stamp == pytest.approx(want.stamp, abs=1e-9)
        assert got.frame_id == 'camera_color_optical_frame'
        np.testing.assert_array_equal(got.rgb, want.rgb)
        tol = 1e-6 if encoding == '32FC1' else 5e-4
        np.testing.assert_allclose(got.depth, want.depth, atol=tol, equal_nan=True)
        exact = pose_at(forest, plan, got.stamp)
        assert np.linalg.norm(got.pose.position - exact.position) < 2e-3
        assert abs(math.remainder(got.pose.yaw - exact.yaw, 2 * math.pi)) < 2e-3
