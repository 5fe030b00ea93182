"""Frame caches: decoded once, keyed by what changes the arrays, streamed, shared under a lock."""

from __future__ import annotations

import gc
import shutil
import threading
import time
import weakref
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from train_eval_data import loop_frames

from dad_ros.data import Frame, write_sequence
from dad_ros.errors import BagDataError
from dad_ros.frames.cache import FrameStore, load_traversal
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
    for folder in tmp_path.iterdir():
        names = sorted(p.name for p in folder.iterdir())
        assert names[:2] == ['depth-' + names[0][6:], 'lock'] and names[2:] == ['meta.npz',
                                                                                 'rgb.npy']
        assert len(names[0]) == len('depth-') + 20 + len('.npy')


def test_depth_comes_from_the_depth_source_and_keys_the_cache(seq: Path,
                                                               tmp_path: Path) -> None:
    class Constant:
        key = 'constant-3m'

        def __call__(self, frame: Frame) -> np.ndarray:
            return np.full(frame.rgb.shape[:2], 3.0, dtype=np.float32)

    reader = CountingReader()
    sensor = load_traversal(str(seq), tmp_path, prep(), TOPICS, 1, True, frames=reader)
    model = load_traversal(str(seq), tmp_path, prep(), TOPICS, 1, True, frames=reader,
                           depth_source=Constant())
    # one folder: the RGB is shared, each depth is a file of its own (read once more for it)
    (folder,) = tmp_path.iterdir()
    assert len(list(folder.glob('depth-*.npy'))) == 2 and reader.opened == 2
    assert model.key == sensor.key
    np.testing.assert_array_equal(model.rgb, sensor.rgb)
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


class Recording(Preprocessor):
    """A Preprocessor that hands out tensors over buffers it owns, and watches the buffers.

    Weak references to the tensors would not do: a builder that kept each tensor's `.numpy()`
    (the old way to run out of memory) drops the tensor object but keeps its buffer.
    """

    def __init__(self) -> None:
        super().__init__(image_size=28, resize='tensor', patch_size=14)
        self.buffers: list[weakref.ref[np.ndarray]] = []
        self.most_alive = 0

    def rgb(self, image: np.ndarray) -> torch.Tensor:
        return self._keep(super().rgb(image))

    def depth(self, depth: np.ndarray) -> torch.Tensor:
        return self._keep(super().depth(depth))

    def _keep(self, tensor: torch.Tensor) -> torch.Tensor:
        buffer = tensor.numpy().copy()
        self.buffers.append(weakref.ref(buffer))
        return torch.from_numpy(buffer)

    def alive(self) -> int:
        return sum(ref() is not None for ref in self.buffers)

    def frames(self, path: str, topics: dict[str, str | None], every: int) -> Iterator[Frame]:
        """The sequence's frames, noting how many preprocessed tensors live at each read."""
        from dad_ros.data import open_frames

        for frame in open_frames(path, every=every):
            gc.collect()
            self.most_alive = max(self.most_alive, self.alive())
            yield frame


def test_the_builder_holds_one_frame_not_the_traversal(seq: Path, tmp_path: Path) -> None:
    pre = Recording()
    trav = load_traversal(str(seq), tmp_path, pre, TOPICS, 1, True, frames=pre.frames)
    assert len(trav) == 8 and trav.depth is not None
    # every earlier frame's tensors were written and dropped before the next frame was read
    assert pre.most_alive == 0
    # and the arrays are exactly what the preprocessor makes of each frame
    frames = pre.frames(str(seq), TOPICS, 1)
    for i, frame in enumerate(frames):
        assert frame.depth is not None
        np.testing.assert_array_equal(trav.rgb[i], pre.rgb(frame.rgb).numpy())
        np.testing.assert_array_equal(trav.depth[i], pre.depth(frame.depth).numpy())


def test_a_builder_that_kept_every_row_is_caught(seq: Path, tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """The check above can fail: rows kept as arrays (not tensors) count as alive."""
    import dad_ros.frames.cache as cache_mod

    kept: list[np.ndarray] = []
    real = cache_mod._RowWriter.append

    def keeping(self, row):  # type: ignore[no-untyped-def]
        kept.append(row)
        return real(self, row)

    monkeypatch.setattr(cache_mod._RowWriter, 'append', keeping)
    pre = Recording()
    load_traversal(str(seq), tmp_path, pre, TOPICS, 1, True, frames=pre.frames)
    assert pre.most_alive > 0


def test_a_killed_build_leaves_no_temporaries_after_the_next(seq: Path, tmp_path: Path) -> None:
    first = load_traversal(str(seq), tmp_path, prep(), TOPICS, 1, True)
    (folder,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    (folder / 'meta.npz').unlink()  # as if the build died before its last rename
    leftover = folder / '.rgb.npy.4242.deadbeef.tmp.npy'
    leftover.write_bytes(b'\0' * 1024)
    again = load_traversal(str(seq), tmp_path, prep(), TOPICS, 1, True)
    assert not leftover.exists()
    np.testing.assert_array_equal(again.rgb, first.rgb)


def test_depth_for_a_cached_rgb_must_come_from_the_same_frames(seq: Path,
                                                               tmp_path: Path) -> None:
    load_traversal(str(seq), tmp_path, prep(), TOPICS, 1, False)

    def shifted(path: str, topics: dict[str, str | None], every: int) -> Iterator[Frame]:
        from dad_ros.data import open_frames

        for frame in open_frames(path, every=every):
            frame.stamp += 0.5
            yield frame

    with pytest.raises(BagDataError, match=r'frame 0 \(t=1000\.500\) is not the frame its '
                       'cached RGB holds'):
        load_traversal(str(seq), tmp_path, prep(), TOPICS, 1, True, frames=shifted)
    (folder,) = tmp_path.iterdir()
    assert not list(folder.glob('depth-*')) and not list(folder.glob('.*'))  # nothing half
    assert len(load_traversal(str(seq), tmp_path, prep(), TOPICS, 1, True)) == 8


def test_a_regenerated_traversal_gets_a_new_cache_key(tmp_path: Path) -> None:
    path = tmp_path / 'loop'
    write_sequence(loop_frames(n=6, size=28, seed=1), path)
    first = load_traversal(str(path), tmp_path / 'c', prep(), TOPICS, 1, True)
    shutil.rmtree(path)
    write_sequence(loop_frames(n=6, size=28, seed=2), path)  # same name and frame count
    again = load_traversal(str(path), tmp_path / 'c', prep(), TOPICS, 1, True)
    assert again.key != first.key and len(again) == len(first)
    assert not np.array_equal(again.rgb, first.rgb)


def test_two_runs_filling_one_cache_decode_it_once(seq: Path, tmp_path: Path) -> None:
    started = threading.Event()

    class Slow(CountingReader):
        def __call__(self, path: str, topics: dict[str, str | None], every: int
                     ) -> Iterator[Frame]:
            for frame in super().__call__(path, topics, every):
                started.set()
                time.sleep(0.02)
                yield frame

    reader, waits, results = Slow(), [], {}

    def run(name: str) -> None:
        results[name] = load_traversal(str(seq), tmp_path, prep(), TOPICS, 1, True,
                                       frames=reader, on_wait=waits.append)

    first = threading.Thread(target=run, args=('first',))
    first.start()
    assert started.wait(10)
    run('second')  # finds the folder locked, waits, then reads what the first one built
    first.join()
    assert reader.opened == 1
    assert len(waits) == 1 and 'waiting for another process filling the frame cache' in waits[0]
    np.testing.assert_array_equal(results['second'].rgb, results['first'].rgb)
    np.testing.assert_array_equal(results['second'].depth, results['first'].depth)
