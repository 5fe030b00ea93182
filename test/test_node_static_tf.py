"""camera_to_base from TF: the choice and the lookup, with a fake tf2 buffer (no tf2_ros here)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from dad_ros.ros.static_tf import choose, lookup, make_buffer

DEFAULT = (0.0, 0.0, 0.0, -0.5, 0.5, -0.5, 0.5)
MOUNT = (0.3, 0.0, 0.2, -0.5, 0.5, -0.5, 0.5)


class FakeBuffer:
    """tf2_ros.Buffer's lookup_transform for one known edge."""

    def __init__(self, edges: dict[tuple[str, str], tuple[float, ...]]) -> None:
        self.edges = edges
        self.asked: list[tuple[str, str]] = []

    def lookup_transform(self, target: str, source: str, time, timeout=None):
        del time, timeout
        self.asked.append((target, source))
        if (target, source) not in self.edges:
            raise LookupError(f'"{target}" passed to lookupTransform does not exist')
        x, y, z, qx, qy, qz, qw = self.edges[(target, source)]
        v = SimpleNamespace
        return v(transform=v(translation=v(x=x, y=y, z=z), rotation=v(x=qx, y=qy, z=qz, w=qw)))


def test_lookup_asks_base_from_the_optical_frame() -> None:
    pytest.importorskip('rclpy')
    buffer = FakeBuffer({('base_link', 'camera_color_optical_frame'): MOUNT})
    value, why = lookup(buffer, 'base_link', 'camera_color_optical_frame')
    assert value == MOUNT and why == '/tf (base_link <- camera_color_optical_frame)'
    assert buffer.asked == [('base_link', 'camera_color_optical_frame')]
    value, why = lookup(buffer, 'base_footprint', 'camera_color_optical_frame')
    assert value is None and 'no transform base_footprint <- camera_color_optical_frame' in why


def test_without_tf2_or_frame_there_is_no_lookup() -> None:
    assert lookup(None, 'base_link', 'cam') == (None,
                                                'tf2_ros is not installed (pip-only install)')
    assert lookup(FakeBuffer({}), 'base_link', '')[0] is None


def test_choice_parameter_wins_then_tf_then_default() -> None:
    set_by_user = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    assert choose(set_by_user, False, MOUNT, '/tf')[0] == set_by_user
    value, line = choose(DEFAULT, True, MOUNT, '/tf (base_link <- cam)')
    assert value == MOUNT and line.startswith('camera_to_base from /tf (base_link <- cam)')
    value, line = choose(DEFAULT, True, None, 'tf2_ros is not installed (pip-only install)')
    assert value == DEFAULT and 'default' in line and 'pip-only' in line


def test_make_buffer_without_tf2_ros_is_none() -> None:
    try:
        import tf2_ros  # noqa: F401
    except ImportError:
        assert make_buffer(object()) is None
    else:  # a ROS install: a real buffer
        pytest.skip('tf2_ros present: covered by the node on a ROS install')
