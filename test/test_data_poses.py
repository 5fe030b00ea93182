"""Pose interpolation at image stamps: slerp's shortest arc, the gap limit, coverage, trim."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from dad_ros.data.frame import Pose
from dad_ros.data.poses import PoseTrack, interpolate, pose_from_msg, slerp


def about_z(deg: float) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation by `deg` degrees about +z."""
    half = math.radians(deg) / 2
    return np.array([0.0, 0.0, math.sin(half), math.cos(half)])


def angle_between(q0: np.ndarray, q1: np.ndarray) -> float:
    """Rotation angle (degrees) that takes q0 to q1; q and -q are the same rotation."""
    dot = min(abs(float(np.dot(q0, q1))), 1.0)
    return math.degrees(2 * math.acos(dot))


def yaw_deg(q: np.ndarray) -> float:
    return math.degrees(Pose(np.zeros(3), q).yaw)


def test_slerp_takes_the_shortest_arc_when_the_quaternions_have_opposite_signs() -> None:
    # -about_z(90) is the same rotation as about_z(90); half way is 45 degrees, not the 135
    # degrees the long way round (through the 'other' hemisphere) would give.
    mid = slerp(about_z(0), -about_z(90), 0.5)
    assert yaw_deg(mid) == pytest.approx(45.0, abs=1e-9)
    assert np.linalg.norm(mid) == pytest.approx(1.0, abs=1e-12)
    # A 350-degree turn is a -10 degree one: a quarter of the way is -2.5 degrees.
    assert yaw_deg(slerp(about_z(0), about_z(350), 0.25)) == pytest.approx(-2.5, abs=1e-9)


@pytest.mark.parametrize('t', [0.0, 0.1, 0.25, 0.5, 0.9, 1.0])
def test_slerp_turns_at_a_constant_rate_about_the_fixed_axis(t: float) -> None:
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    q1 = np.append(axis * math.sin(math.radians(60)), math.cos(math.radians(60)))  # 120 deg
    q = slerp(np.array([0.0, 0.0, 0.0, 1.0]), q1, t)
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
    assert angle_between(np.array([0.0, 0.0, 0.0, 1.0]), q) == pytest.approx(120 * t, abs=1e-7)
    if t > 0:
        np.testing.assert_allclose(q[:3] / np.linalg.norm(q[:3]), axis, atol=1e-12)


def test_slerp_of_nearly_equal_rotations_stays_unit_and_between() -> None:
    # 0.01 degrees apart: the nearly-parallel branch (normalised lerp).
    q = slerp(about_z(10), about_z(10.01), 0.3)
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
    assert yaw_deg(q) == pytest.approx(10.003, abs=1e-6)
    assert yaw_deg(slerp(about_z(10), -about_z(10.01), 0.3)) == pytest.approx(10.003, abs=1e-6)


def test_interpolate_moves_linearly_and_returns_the_first_pose_for_an_empty_span() -> None:
    p0 = Pose(np.array([0.0, 0.0, 0.0]), about_z(0))
    p1 = Pose(np.array([4.0, -2.0, 1.0]), about_z(80))
    p = interpolate(10.0, p0, 12.0, p1, 10.5)
    np.testing.assert_allclose(p.position, [1.0, -0.5, 0.25], atol=1e-12)
    assert yaw_deg(p.orientation) == pytest.approx(20.0, abs=1e-9)
    same = interpolate(10.0, p0, 10.0, p1, 10.0)
    assert same is p0


def track(max_gap: float, *stamped: tuple[float, float, float]) -> PoseTrack:
    """A PoseTrack of (stamp, x, yaw degrees) poses."""
    out = PoseTrack(max_gap=max_gap)
    for stamp, x, yaw in stamped:
        out.add(stamp, Pose(np.array([x, 0.0, 0.0]), about_z(yaw)))
    return out


def test_a_frame_inside_a_gap_longer_than_max_gap_gets_no_pose() -> None:
    t = track(0.5, (0.0, 0.0, 0.0), (0.5, 1.0, 10.0), (1.25, 2.0, 20.0))
    # 0 -> 0.5 is exactly max_gap: interpolated; 0.5 -> 1.25 is 0.75 s: no pose inside it
    p = t.at(0.25)
    assert p is not None
    assert p.position[0] == pytest.approx(0.5) and yaw_deg(p.orientation) == pytest.approx(5.0)
    assert t.at(0.75) is None and t.at(1.2) is None
    # ... but the poses at both ends of the gap are still answered exactly
    end = t.at(1.25)
    assert end is not None and end.position[0] == 2.0
    assert track(0.8, (0.5, 1.0, 10.0), (1.25, 2.0, 20.0)).at(0.75) is not None


def test_no_pose_outside_the_covered_span_and_none_from_an_empty_track() -> None:
    t = track(1.0, (1.0, 0.0, 0.0), (2.0, 1.0, 0.0))
    assert t.at(0.999) is None and t.at(2.001) is None
    start, end = t.at(1.0), t.at(2.0)
    assert start is not None and start.position[0] == 0.0
    assert end is not None and end.position[0] == 1.0
    assert PoseTrack().at(0.0) is None
    assert (PoseTrack().start, PoseTrack().end, len(PoseTrack())) == (None, None, 0)


def test_out_of_order_poses_are_placed_repeats_replace_and_non_finite_ones_are_dropped() -> None:
    t = track(1.0, (2.0, 2.0, 0.0), (1.0, 1.0, 0.0), (3.0, 3.0, 0.0), (2.0, 5.0, 0.0))
    t.add(2.5, Pose(np.array([np.nan, 0.0, 0.0]), about_z(0)))
    assert (len(t), t.start, t.end) == (3, 1.0, 3.0)
    p = t.at(1.5)
    assert p is not None and p.position[0] == pytest.approx(3.0)  # between 1 and the new 5
    p = t.at(2.5)
    assert p is not None and p.position[0] == pytest.approx(4.0)  # the NaN pose never landed


def test_trim_keeps_the_pose_at_or_before_the_cut_so_later_stamps_still_interpolate() -> None:
    t = track(1.0, *((float(s), float(s), 0.0) for s in range(6)))
    t.trim(2.5)
    assert (len(t), t.start) == (4, 2.0)
    p = t.at(2.5)
    assert p is not None and p.position[0] == pytest.approx(2.5)
    t.trim(4.0)
    assert (len(t), t.start) == (2, 4.0)
    t.trim(0.0)  # nothing before the first pose: nothing to drop
    assert len(t) == 2


def _msg(sec: int, nanosec: int, x: float, q: np.ndarray, wrapped: bool) -> SimpleNamespace:
    pose = SimpleNamespace(position=SimpleNamespace(x=x, y=2.0, z=3.0),
                           orientation=SimpleNamespace(x=q[0], y=q[1], z=q[2], w=q[3]))
    if wrapped:  # Odometry / PoseWithCovarianceStamped: msg.pose.pose
        pose = SimpleNamespace(pose=pose, covariance=[0.0] * 36)
    return SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=sec,
                                                                        nanosec=nanosec)),
                           pose=pose)


def test_messages_are_read_by_their_header_stamp_and_either_pose_layout() -> None:
    t = PoseTrack(max_gap=1.0)
    assert t.add_msg(_msg(10, 0, 1.0, about_z(0), wrapped=True)) == 10.0
    assert t.add_msg(_msg(10, 500_000_000, 2.0, about_z(30), wrapped=False)) == 10.5
    p = t.at(10.25)
    assert p is not None
    np.testing.assert_allclose(p.position, [1.5, 2.0, 3.0], atol=1e-12)
    assert yaw_deg(p.orientation) == pytest.approx(15.0, abs=1e-9)
    direct = pose_from_msg(_msg(0, 0, 7.0, about_z(90), wrapped=True))
    np.testing.assert_allclose(direct.orientation, about_z(90), atol=1e-12)


def test_slerp_of_identical_or_single_precision_quaternions_is_exact_float64() -> None:
    q = about_z(33)
    np.testing.assert_allclose(slerp(q, q, 0.3), q, atol=1e-12)  # no 0/0 at zero angle
    np.testing.assert_allclose(slerp(q, -q, 0.7), q, atol=1e-12)
    # float32 messages are computed in float64 (no single-precision rounding in the result)
    q0 = np.array([0.1, 0.2, 0.3, 0.9]) / np.linalg.norm([0.1, 0.2, 0.3, 0.9])
    q1 = np.array([-0.3, 0.5, 0.1, 0.8]) / np.linalg.norm([-0.3, 0.5, 0.1, 0.8])
    single = (q0.astype(np.float32), q1.astype(np.float32))
    mid = slerp(*single, 0.5)
    assert mid.dtype == np.float64
    # the same numbers widened first: a float32 dot product (rounded ~5e-8 here) would differ
    ref = slerp(single[0].astype(np.float64), single[1].astype(np.float64), 0.5)
    np.testing.assert_allclose(mid, ref, rtol=0, atol=1e-12)


def test_the_default_gap_limit_is_one_second() -> None:
    assert track(1.0, (0.0, 0.0, 0.0), (1.0, 1.0, 0.0)).at(0.5) is not None
    default = PoseTrack()
    for stamp, x in ((0.0, 0.0), (1.5, 1.0)):
        default.add(stamp, Pose(np.array([x, 0.0, 0.0]), about_z(0)))
    assert default.at(0.75) is None  # 1.5 s apart: longer than the default 1 s
    short = PoseTrack()
    for stamp, x in ((0.0, 0.0), (1.0, 1.0)):
        short.add(stamp, Pose(np.array([x, 0.0, 0.0]), about_z(0)))
    assert short.at(0.5) is not None


def test_trim_drops_a_single_older_pose() -> None:
    t = track(1.0, (0.0, 0.0, 0.0), (1.0, 1.0, 0.0), (2.0, 2.0, 0.0))
    t.trim(1.5)  # the pose at 1.0 is the one at or before the cut: only 0.0 goes
    assert (len(t), t.start) == (2, 1.0)
