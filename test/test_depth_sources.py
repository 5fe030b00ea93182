"""DAv2 depth where it is used, without ROS: the DAD record, node settings, the recognizer.

The checkpoint's record of its training depth is compared with what a run feeds the student;
`CachedDepth` computes a frame's depth once per model; with `depth_source: dav2` the
recognizer computes depth from RGB alone.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from depth_support import DAV2_INPUT, dad_with_record, dav2_record, tiny_dav2
from node_support import IMAGE_SIZE, revisit_frames

from dad_ros.data import Frame
from dad_ros.depth.settings import (
    DepthRecord,
    DepthSettings,
    check_depth_record,
    depth_mismatches,
)
from dad_ros.errors import CheckpointError, ConfigError, ImageFormatError
from dad_ros.frames.cache import CachedDepth
from dad_ros.pipeline.node_config import NodeConfig
from dad_ros.pipeline.recognizer import PlaceRecognizer


@pytest.fixture(scope='module')
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp('dav2src')
    dav2 = tiny_dav2(root)
    record = dav2_record(dav2)
    base, dad = dad_with_record(root / 'dav2', record, IMAGE_SIZE, 'relative')
    _, sensor = dad_with_record(root / 'sensor', {'source': 'sensor', 'depth_norm': 'metric'},
                                IMAGE_SIZE, 'metric')
    _, old = dad_with_record(root / 'old', None, IMAGE_SIZE, 'metric')
    return {'root': root, 'dav2': dav2, 'base': base, 'dad': dad, 'sensor': sensor, 'old': old}


def _record(**changes: object) -> DepthRecord:
    dav2 = {'encoder': 'vits', 'kind': 'relative', 'max_depth': None, 'input_size': 518,
            'weights_fingerprint': 'a' * 64, 'fingerprint': 'b' * 64}
    dav2.update(changes)
    return DepthRecord.of_dav2(dav2, 'relative')


# The record ----------------------------------------------------------------------------------

def test_record_round_trips_and_old_checkpoints_read_as_unknown_sensor() -> None:
    rec = _record()
    again = DepthRecord.from_config({'depth': rec.to_dict()})
    assert again == rec and again.known
    old = DepthRecord.from_config({'preprocess': {'depth_norm': 'metric'}})
    assert (old.source, old.depth_norm, old.known) == ('sensor', 'metric', False)
    notes = check_depth_record(old, rec, allow=False, checkpoint='dad.pt', override='x')
    assert len(notes) == 1 and 'dad.pt records no depth source' in notes[0]
    for bad in ({'source': 'lidar'}, {'source': 'dav2'}, 'dav2'):
        with pytest.raises(CheckpointError, match='malformed depth record'):
            DepthRecord.from_config({'depth': bad})


def test_a_mismatch_names_both_sides_and_is_an_error_unless_allowed() -> None:
    trained = _record()
    assert check_depth_record(trained, _record(), allow=False, checkpoint='d', override='x') == []
    assert depth_mismatches(trained, _record(input_size=266, kind='metric')) == [
        'kind relative vs metric', 'input_size 518 vs 266']
    assert depth_mismatches(trained, _record(weights_fingerprint='c' * 64)) == [
        f'weights_fingerprint {"a" * 12} vs {"c" * 12}']
    sensor = DepthRecord.sensor('metric')
    with pytest.raises(CheckpointError) as err:
        check_depth_record(trained, sensor, allow=False, checkpoint='run/dad.pt',
                           override='--allow-depth-mismatch')
    text = str(err.value)
    assert '\n' not in text and text.startswith('run/dad.pt was trained on Depth Anything V2')
    assert 'is fed sensor depth, depth_norm metric' in text
    assert 'source dav2 vs sensor' in text and '--allow-depth-mismatch' in text
    notes = check_depth_record(trained, sensor, allow=True, checkpoint='d', override='flag')
    assert len(notes) == 1 and notes[0].endswith('running anyway (flag)')


def test_unset_dav2_settings_come_from_the_record_then_the_defaults() -> None:
    settings = DepthSettings('dav2', 'm.pth')
    assert settings.resolved(None) == DepthSettings('dav2', 'm.pth', None, None, 518)
    metric = _record(kind='metric', max_depth=60.0, input_size=266)
    assert settings.resolved(metric) == DepthSettings('dav2', 'm.pth', 'metric', 60.0, 266)
    mine = DepthSettings('dav2', 'm.pth', 'relative', None, 42)
    assert mine.resolved(metric) == DepthSettings('dav2', 'm.pth', 'relative', None, 42)
    assert settings.resolved(DepthRecord.sensor('metric')).input_size == 518
    for bad in (dict(source='lidar'), dict(checkpoint=''), dict(kind='inverse'),
                dict(max_depth=-1.0), dict(input_size=13), dict(precision='fp8')):
        with pytest.raises(ConfigError):
            DepthSettings(**{'source': 'dav2', 'checkpoint': 'm.pth', **bad})  # type: ignore


def test_node_settings_for_a_camera_only_robot() -> None:
    config = NodeConfig(dad_checkpoint='dad.pt', depth_source='dav2', depth_topic='',
                        depth_checkpoint='dav2.pth')
    assert config.use_depth and not config.subscribes_depth
    assert config.depth_settings() == DepthSettings('dav2', 'dav2.pth', None, None, None,
                                                    'auto')
    tuned = config.replace(depth_kind='metric', depth_metric_range_m=60.0, depth_input_size=266,
                           precision='fp32')
    assert tuned.depth_settings() == DepthSettings('dav2', 'dav2.pth', 'metric', 60.0, 266,
                                                   'fp32')
    # DAv2 follows the node's precision (the package-wide names and auto rule)
    for node in ('bf16', 'fp32', 'auto', 'fp16'):
        assert config.replace(precision=node).depth_settings().precision == node
    with pytest.raises(ConfigError, match='depth_checkpoint'):
        config.replace(depth_checkpoint='')
    with pytest.raises(ConfigError, match='at least 14'):
        config.replace(depth_input_size=10)
    with pytest.raises(ConfigError, match='set depth_source to dav2'):
        config.replace(depth_source='topic')
    topic = NodeConfig(dad_checkpoint='dad.pt')
    assert topic.use_depth and topic.subscribes_depth
    assert topic.depth_settings() == DepthSettings('sensor')
    # Without a DAD checkpoint depth feeds nothing: dav2 alone is allowed (a start-up note).
    assert not NodeConfig(depth_source='dav2').use_depth


# CachedDepth -------------------------------------------------------------------------------

class Counting:
    """A depth model stand-in: depth = mean colour + 1, counting its calls."""

    def __init__(self, key: str) -> None:
        self.key = key
        self.calls = 0

    def __call__(self, frame: Frame) -> np.ndarray:
        self.calls += 1
        return frame.rgb.mean(axis=2).astype(np.float32) + 1.0


def test_cached_depth_runs_the_model_once_per_image_and_model(tmp_path: Path) -> None:
    frames = revisit_frames(n_new=2, n_revisit=0)
    model = Counting('dav2:one')
    cache = CachedDepth(model, tmp_path)
    assert cache.key == 'dav2:one'
    first = cache(frames[0])
    again = CachedDepth(Counting('dav2:one'), tmp_path)(frames[0])  # a later run
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(first, model(frames[0]))
    cache(frames[1])
    assert (cache.computed, cache.reused, model.calls) == (2, 0, 3)
    assert cache(frames[1]) is not None and cache.reused == 1
    other = CachedDepth(Counting('dav2:two'), tmp_path)
    other(frames[0])
    assert other.computed == 1 and other.folder != cache.folder
    assert sorted(len(list(d.iterdir())) for d in tmp_path.iterdir()) == [1, 2]
    # A damaged file is computed again and replaced.
    cache.path(frames[0].rgb).write_bytes(b'not an array')
    fresh = CachedDepth(model, tmp_path)
    np.testing.assert_array_equal(fresh(frames[0]), first)
    assert fresh.computed == 1


# The recognizer with depth_source dav2 --------------------------------------------------------

def _config(files: dict[str, Path], tmp_path: Path, dad: str = 'dad', **extra: object
            ) -> NodeConfig:
    values: dict[str, object] = dict(
        base_checkpoint=str(files['base']), dad_checkpoint=str(files[dad]), device='cpu',
        map_path=str(tmp_path / 'map'), image_size=IMAGE_SIZE, depth_source='dav2',
        depth_checkpoint=str(files['dav2']))
    values.update(extra)
    return NodeConfig(**values)  # type: ignore[arg-type]


def test_recognizer_computes_depth_from_rgb_as_the_record_says(files, tmp_path: Path) -> None:
    import torch

    from dad_ros.depth import DepthEstimator

    # exact student numbers: fp32 (auto is bf16 on CPUs with AMX or AVX-512 BF16)
    rec = PlaceRecognizer.from_config(_config(files, tmp_path, precision='fp32'))
    try:
        assert rec.notes == []
        assert rec.depth_provider is not None
        # kind and input size were 'auto': taken from the DAD checkpoint's record
        estimator = DepthEstimator.load(files['dav2'], 'relative', None, DAV2_INPUT)
        assert rec.depth_provider.key == f'dav2:{estimator.fingerprint}'
        assert rec.map is not None and rec.map.fingerprint['depth'] == rec.depth_provider.key
        frame = revisit_frames(n_new=1, n_revisit=0)[0]
        frame.depth = None  # a camera-only robot
        query = rec.query(frame)
        assert query.kind == 'student' and not query.fallback and query.timings['depth'] > 0
        with torch.inference_mode():
            rgb = rec.preprocessor.rgb(frame.rgb)[None]
            depth = rec.preprocessor.depth(estimator.infer(frame.rgb))[None]
            expected = rec.model.student(rgb, depth)[0].numpy()
        np.testing.assert_allclose(query.descriptor, expected, atol=1e-6)
    finally:
        rec.close()


def test_depth_source_mismatch_stops_start_up_unless_allowed(files, tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match=r'trained on sensor depth.*source sensor vs dav2'):
        PlaceRecognizer.from_config(_config(files, tmp_path, dad='sensor',
                                            depth_kind='relative'))
    assert not (tmp_path / 'map').exists()  # checked before the map is opened
    with pytest.raises(CheckpointError, match='input_size 28 vs 42.*allow_depth_mismatch'):
        PlaceRecognizer.from_config(_config(files, tmp_path, depth_input_size=42))
    with pytest.raises(CheckpointError, match='source dav2 vs sensor'):  # a depth camera now
        PlaceRecognizer.from_config(_config(files, tmp_path, depth_source='topic'))
    rec = PlaceRecognizer.from_config(_config(files, tmp_path, dad='sensor',
                                              depth_kind='relative', allow_depth_mismatch=True))
    try:
        assert len(rec.notes) == 2 and 'running anyway' in rec.notes[1]
        assert 'depth_norm is metric: use depth_norm relative' in rec.notes[0]
    finally:
        rec.close()


def test_old_checkpoint_without_a_record_runs_with_a_note(files, tmp_path: Path) -> None:
    logged: list[str] = []
    rec = PlaceRecognizer.from_config(_config(files, tmp_path, dad='old',
                                              depth_kind='relative'), log=logged.append)
    try:
        assert any('records no depth source' in n for n in rec.notes)
        assert set(rec.notes) <= set(logged)
    finally:
        rec.close()


def test_depth_without_a_valid_pixel_falls_back_or_is_refused(files, tmp_path: Path) -> None:
    rec = PlaceRecognizer.from_config(_config(files, tmp_path, teacher_without_depth=True))
    frame = revisit_frames(n_new=1, n_revisit=0)[0]
    try:
        rec.depth_provider = lambda f: np.zeros(f.rgb.shape[:2], np.float32)  # type: ignore
        query = rec.query(frame)
        assert query.kind == 'teacher' and query.fallback
        rec.config = rec.config.replace(teacher_without_depth=False)
        with pytest.raises(ImageFormatError, match='no valid depth pixel'):
            rec.query(frame)
    finally:
        rec.close()


def test_dav2_without_a_dad_checkpoint_runs_the_teacher_with_a_note(files, tmp_path: Path
                                                                     ) -> None:
    rec = PlaceRecognizer.from_config(_config(files, tmp_path, dad_checkpoint='',
                                              depth_checkpoint=''))
    try:
        assert rec.depth_provider is None and not rec.use_depth
        assert len(rec.notes) == 1 and 'RGB teacher descriptors' in rec.notes[0]
        assert rec.query(revisit_frames(n_new=1, n_revisit=0)[0]).kind == 'teacher'
    finally:
        rec.close()


def test_a_dav2_map_built_in_fp32_serves_bf16(files, tmp_path: Path) -> None:
    """The node's precision reaches DAv2; the map names the DAv2 model, not its precision."""
    rec = PlaceRecognizer.from_config(_config(files, tmp_path, precision='fp32'))
    try:
        assert rec.depth_provider is not None and rec.map is not None
        assert rec.depth_provider.estimator.precision == 'fp32'
        fp32_key, fingerprint = rec.depth_provider.key, dict(rec.map.fingerprint)
        assert fingerprint['depth'] == fp32_key == rec.depth_provider.map_key
    finally:
        rec.close()
    rec = PlaceRecognizer.from_config(_config(files, tmp_path, precision='bf16'))
    try:
        assert rec.depth_provider is not None and rec.map is not None
        assert rec.depth_provider.estimator.precision == 'bf16'
        assert rec.depth_provider.key != fp32_key  # caches keep bf16 depth apart
        assert rec.depth_provider.map_key == fp32_key
        assert dict(rec.map.fingerprint) == fingerprint
    finally:
        rec.close()
