"""Frame caches: decoded once, keyed by what changes the arrays, refusing unusable frames."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from train_eval_data import loop_frames

from dad_ros.data import Frame, write_sequence
from dad_ros.data.cache import FrameStore, load_traversal
from dad_ros.errors import BagDataError
from dad_ros.model import Preprocessor

TOPICS: dict[str, str | None] = {'rgb': None, 'depth': None, 'pose': None}


def prep(size: int = 28) -> Preprocessor:
    return Preprocessor(image_size=size, resize='tensor', patch_size=14)


class CountingReader:
    """Reads sequences like the default reader and counts how often one is opened."""

    def __init__(self) -> None:
        self.opened = 0

    def __call__(self, path: str, topics: dict[str, str | None], every: int) -> Iterator[Frame]:
        from dad_ros.data import open_frames

        self.opened += 1
        return iter(open_frames(path, every=every))


@pytest.fixture(scope='module')
def seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp('data') / 'loop-a'
    write_sequence(loop_frames(n=8, size=28), out)
    return out


def test_a_traversal_is_decoded_once_and_rebuilt_when_settings_change(seq: Path,
                                                                      tmp_path: Path) -> None:
    reader = CountingReader()
    first = load_traversal(str(seq), tmp_path, prep(), TOPICS, 1, True, frames=reader)
    again = load_traversal(str(seq), tmp_path, prep(), TOPICS, 1, True, frames=reader)
    assert reader.opened == 1
    assert first.name == 'loop-a' and len(first) == 8
    assert first.rgb.shape == (8, 3, 28, 28) and first.depth is not None
    np.testing.assert_array_equal(again.rgb, first.rgb)
    np.testing.assert_array_equal(again.positions, first.positions)
    load_traversal(str(seq), tmp_path, prep(42), TOPICS, 1, True, frames=reader)
    load_traversal(str(seq), tmp_path, prep(), TOPICS, 2, True, frames=reader)
    assert reader.opened == 3
    # complete caches only: no temporary file is left next to the arrays
    names = {p.name for p in tmp_path.rglob('*') if p.is_file()}
    assert names == {'meta.npz', 'rgb.npy', 'depth.npy'}


def test_depth_comes_from_the_depth_source_and_keys_the_cache(seq: Path,
                                                               tmp_path: Path) -> None:
    class Constant:
        key = 'constant-3m'

        def __call__(self, frame: Frame) -> np.ndarray:
            return np.full(frame.rgb.shape[:2], 3.0, dtype=np.float32)

    sensor = load_traversal(str(seq), tmp_path, prep(), TOPICS, 1, True)
    model = load_traversal(str(seq), tmp_path, prep(), TOPICS, 1, True, depth_source=Constant())
    assert len(list(tmp_path.iterdir())) == 2
    assert model.depth is not None and sensor.depth is not None
    np.testing.assert_allclose(model.depth, 3.0 / 60.0)  # metric scaling by max_depth 60 m
    assert not np.allclose(sensor.depth, 3.0 / 60.0)


def test_frames_without_depth_or_pose_are_refused_naming_the_source(tmp_path: Path) -> None:
    no_depth = tmp_path / 'no-depth'
    write_sequence(loop_frames(n=4, size=28, depth=False), no_depth)
    with pytest.raises(BagDataError, match=r'no-depth: frame at t=1000\.000 has no depth'):
        load_traversal(str(no_depth), tmp_path / 'c', prep(), TOPICS, 1, True)
    rgb_only = load_traversal(str(no_depth), tmp_path / 'c', prep(), TOPICS, 1, False)
    assert rgb_only.depth is None
    frames = loop_frames(n=4, size=28)
    frames[2].pose = None
    no_pose = tmp_path / 'no-pose'
    write_sequence(frames, no_pose)
    with pytest.raises(BagDataError, match='has no pose; training needs poses'):
        load_traversal(str(no_pose), tmp_path / 'c', prep(), TOPICS, 1, False)


def test_frame_store_gathers_across_traversals_in_request_order(seq: Path,
                                                                tmp_path: Path) -> None:
    other = tmp_path / 'loop-b'
    write_sequence(loop_frames(n=5, size=28, seed=3), other)
    a = load_traversal(str(seq), tmp_path / 'c', prep(), TOPICS, 1, True)
    b = load_traversal(str(other), tmp_path / 'c', prep(), TOPICS, 1, True)
    store = FrameStore([a, b])
    assert len(store) == 13 and store.sequence.tolist() == [0] * 8 + [1] * 5
    rgb, depth = store.gather([9, 0, 12])
    np.testing.assert_array_equal(rgb, np.stack([b.rgb[1], a.rgb[0], b.rgb[4]]))
    assert depth is not None and a.depth is not None and b.depth is not None
    np.testing.assert_array_equal(depth, np.stack([b.depth[1], a.depth[0], b.depth[4]]))
    assert store.gather([1])[1] is not None
    assert FrameStore([a, load_traversal(str(other), tmp_path / 'c', prep(), TOPICS, 1,
                                         False)]).gather([1])[1] is None
