"""The recognizer's encoder: precision and backend from the node's parameters, without ROS.

fp32 torch is bit for bit the model's own forward (as before the Encoder); bf16 agrees with it
within the tiny test models' bound; `auto` follows the CPU's bf16 units; a map built at one
precision serves the others; OpenVINO is converted at start-up, not on the first keyframe.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from node_support import IMAGE_SIZE, revisit_frames, tiny_checkpoints

from dad_ros.defaults import BACKENDS, PRECISIONS
from dad_ros.model import precision as precision_mod
from dad_ros.model.runtime import openvino_available
from dad_ros.pipeline.node_config import SPECS, NodeConfig
from dad_ros.pipeline.recognizer import PlaceRecognizer

#: Lowest cosine of a bf16 descriptor to fp32 on the tiny test models (test_model_runtime's
#: bound: 50x their measured distance).
BF16_MIN_COSINE = 0.9995
#: fp32 OpenVINO against fp32 torch (test_model_runtime's bound).
FP32_MIN_COSINE = 0.99999
NO_BF16 = frozenset({'avx2', 'avx512f'})
BF16 = frozenset({'avx512f', 'avx512_bf16', 'amx_bf16'})


@pytest.fixture(scope='module')
def checkpoints(tmp_path_factory):
    return tiny_checkpoints(tmp_path_factory.mktemp('ckpt'))


@pytest.fixture(scope='module')
def frames():
    return revisit_frames(n_new=4, n_revisit=2)


def _config(checkpoints, tmp_path, **overrides) -> NodeConfig:
    base, dad = checkpoints
    values = dict(base_checkpoint=str(base), dad_checkpoint=str(dad),
                  map_path=str(tmp_path / 'map'), device='cpu', image_size=IMAGE_SIZE,
                  keyframe_min_interval_s=0.0, exclude_recent_s=2.5, min_score=-1.0)
    values.update(overrides)
    return NodeConfig(**values)


def _descriptors(rec: PlaceRecognizer, frames, teacher: bool = False) -> np.ndarray:
    out = []
    for frame in frames:
        if teacher:
            frame = dataclasses.replace(frame, depth=None)
        z, kind = rec.encode(frame)
        assert kind == ('teacher' if teacher else 'student')
        out.append(z)
    return np.stack(out)


def test_runtime_parameters_are_read_only_choices() -> None:
    assert SPECS['precision'].choices == PRECISIONS and SPECS['precision'].default == 'auto'
    assert SPECS['backend'].choices == BACKENDS and SPECS['backend'].default == 'auto'
    assert SPECS['qos_reliability'].choices == ('best_effort', 'reliable')
    assert SPECS['qos_reliability'].default == 'best_effort'
    assert SPECS['num_threads'].default == 0
    for name in ('precision', 'backend', 'qos_reliability', 'num_threads'):
        assert SPECS[name].read_only, name


def test_fp32_is_the_models_own_forward_bit_for_bit(checkpoints, frames, tmp_path) -> None:
    rec = PlaceRecognizer.from_config(_config(checkpoints, tmp_path, precision='fp32',
                                              backend='torch', teacher_without_depth=True))
    try:
        assert rec.encoder is not None and rec.encoder.tag == 'torch-fp32'
        pre, model = rec.preprocessor, rec.model
        with torch.inference_mode():
            for frame in frames[:2]:
                rgb = pre.rgb(frame.rgb)[None]
                student = model.student(rgb, pre.depth(frame.depth)[None])[0].numpy()
                teacher = model.teacher(rgb)[0].numpy()
                np.testing.assert_array_equal(rec.encode(frame)[0], student)
                no_depth = dataclasses.replace(frame, depth=None)
                np.testing.assert_array_equal(rec.encode(no_depth)[0], teacher)
    finally:
        rec.close()


def test_bf16_agrees_with_fp32_within_the_bound(checkpoints, frames, tmp_path) -> None:
    found = {}
    for precision in ('fp32', 'bf16'):
        rec = PlaceRecognizer.from_config(_config(
            checkpoints, tmp_path, map_path=str(tmp_path / precision), precision=precision,
            teacher_without_depth=True))
        try:
            assert rec.encoder is not None and rec.encoder.tag == f'torch-{precision}'
            found[precision] = (_descriptors(rec, frames), _descriptors(rec, frames, True))
        finally:
            rec.close()
    for fp32, bf16 in zip(found['fp32'], found['bf16'], strict=True):
        cosine = np.sum(fp32.astype(np.float64) * bf16, axis=1)
        assert cosine.min() >= BF16_MIN_COSINE, cosine
        assert not np.array_equal(fp32, bf16)  # bf16 did run
        np.testing.assert_allclose(np.linalg.norm(bf16, axis=1), 1.0, atol=1e-5)


@pytest.mark.parametrize(('flags', 'expected'), [(BF16, 'bf16'), (NO_BF16, 'fp32')])
def test_auto_precision_follows_the_cpu(monkeypatch, checkpoints, tmp_path, flags,
                                        expected) -> None:
    monkeypatch.setattr(precision_mod, 'cpu_flags', lambda: flags)
    logged: list[str] = []
    rec = PlaceRecognizer.from_config(_config(checkpoints, tmp_path), log=logged.append)
    try:
        assert rec.encoder is not None
        assert rec.encoder.precision == expected and rec.encoder.backend == 'torch'
        line = next(text for text in logged if text.startswith('encoder:'))
        assert f'auto chose {expected}' in line and 'auto chose torch' in line
    finally:
        rec.close()


def test_a_map_built_in_fp32_serves_bf16(checkpoints, frames, tmp_path) -> None:
    """Same fingerprint at every precision: the bf16 node reopens the fp32 map and finds the
    same revisits (the descriptors agree within the bound, far closer than places do)."""
    n_new = 4
    first = PlaceRecognizer.from_config(_config(checkpoints, tmp_path, precision='fp32'))
    try:
        fingerprint = first.map.fingerprint if first.map is not None else None
        for frame in frames[:n_new]:
            first.process(frame)
        fp32_best = [first.query(frame).candidates[0].match_id for frame in frames[n_new:]]
    finally:
        first.close()
    second = PlaceRecognizer.from_config(_config(checkpoints, tmp_path, precision='bf16',
                                                 insert_keyframes=False))
    try:
        assert second.map is not None and second.map.fingerprint == fingerprint
        assert len(second.map) == n_new
        bf16_best = [second.query(frame).candidates[0].match_id for frame in frames[n_new:]]
    finally:
        second.close()
    assert bf16_best == fp32_best


@pytest.mark.parametrize(('overrides', 'kinds'), [
    ({}, ['student']),
    ({'teacher_without_depth': True}, ['student', 'teacher']),
    ({'dad_checkpoint': ''}, ['teacher']),
])
def test_start_up_prepares_the_descriptors_the_node_will_compute(monkeypatch, checkpoints,
                                                                 tmp_path, overrides,
                                                                 kinds) -> None:
    from dad_ros.model.runtime import Encoder

    calls: list[tuple[list[str], tuple[int, int]]] = []
    monkeypatch.setattr(Encoder, 'prepare',
                        lambda self, k, size: calls.append((list(k), tuple(size))))
    PlaceRecognizer.from_config(_config(checkpoints, tmp_path, **overrides)).close()
    assert calls == [(kinds, (IMAGE_SIZE, IMAGE_SIZE))]


@pytest.mark.slow
@pytest.mark.skipif(not openvino_available(), reason='openvino is not installed')
def test_openvino_backend_is_converted_at_start_up(checkpoints, frames, tmp_path) -> None:
    ref = PlaceRecognizer.from_config(_config(checkpoints, tmp_path,
                                              map_path=str(tmp_path / 'torch'),
                                              precision='fp32'))
    try:
        expected = _descriptors(ref, frames[:2])
    finally:
        ref.close()
    rec = PlaceRecognizer.from_config(_config(checkpoints, tmp_path, precision='fp32',
                                              backend='openvino'))
    try:
        assert rec.encoder is not None and rec.encoder.tag == 'openvino-fp32'
        runner = rec.encoder._runner  # noqa: SLF001 - what was compiled before any frame
        assert set(runner.entries) == {('student', IMAGE_SIZE, IMAGE_SIZE)}
        got = _descriptors(rec, frames[:2])
    finally:
        rec.close()
    cosine = np.sum(expected.astype(np.float64) * got, axis=1)
    assert cosine.min() >= FP32_MIN_COSINE, cosine


def test_bf16_keeps_one_copy_of_the_weights(checkpoints, frames, tmp_path, monkeypatch) -> None:
    """The encoder's bf16 copy computes; the loaded fp32 model is released, not held twice."""
    import gc
    import weakref

    import dad_ros.model as model_pkg

    loaded: list[weakref.ref] = []
    real = model_pkg.load_salad

    def recording(*args, **kwargs):  # type: ignore[no-untyped-def]
        model = real(*args, **kwargs)
        loaded.append(weakref.ref(model.backbone.blocks[0].attn.qkv.weight))
        return model

    monkeypatch.setattr(model_pkg, 'load_salad', recording)
    for precision, kept in (('bf16', False), ('fp32', True)):
        rec = PlaceRecognizer.from_config(_config(
            checkpoints, tmp_path, map_path=str(tmp_path / precision), precision=precision,
            backend='torch'))
        try:
            gc.collect()
            assert rec.encoder is not None and rec.encoder.holds_copy is not kept
            assert (rec.model is not None) is kept
            assert (loaded[-1]() is not None) is kept  # the fp32 weights are gone in bf16
            rec.encode(frames[0])  # and the encoder still computes
        finally:
            rec.close()
