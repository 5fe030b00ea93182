"""INT8 (NNCF over OpenVINO): which layers are quantised, fidelity, cache, calibration frames."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch
from model_support import SIZE, student_batch, tiny_student

from dad_ros.errors import ConfigError
from dad_ros.model import Preprocessor
from dad_ros.model import runtime as runtime_mod
from dad_ros.model.calibration import calibration_batches
from dad_ros.model.fidelity import compare
from dad_ros.model.runtime import Encoder, resolve_runtime
from dad_ros.sim.quantise_frames import ForestCalibration

#: INT8 against fp32 on the tiny test model (random weights, 8 ViT Linears quantised, 16
#: calibration frames): measured min cosine 0.9996 on `student_batch` (AMD EPYC, AVX2); the
#: bound leaves 17x that distance to 1, for CPUs whose int8 kernels round otherwise (VNNI,
#: AMX). (ViT-B/14 at 322 px: docs/model.md, bench/encoder.py.)
INT8_MIN_COSINE = 0.993
#: The same over 16 forest frames of another seed: measured min 0.9940 (median 0.9989).
INT8_MIN_COSINE_FOREST = 0.98
#: Top-1 agreement of 8 forest queries against 8 database frames, INT8 vs fp32: measured 7 of
#: 8 (the changed one a near-tie, 3.4e-4 apart in fp32); the bound allows two.
INT8_MIN_TOP1 = 0.75
CPU = torch.device('cpu')
AVX2 = frozenset({'avx2', 'fma'})
VNNI = AVX2 | {'avx512f', 'avx512_vnni'}


@pytest.fixture(scope='module')
def model():
    return tiny_student()


def test_calibration_frames_are_seeded_forest_views() -> None:
    spec = ForestCalibration(count=5, seed=3)
    first, again = spec.views((42, 56)), spec.views((42, 56))
    assert len(first) == 5
    for (rgb, depth), (rgb2, depth2) in zip(first, again, strict=True):
        assert rgb.shape == (42, 56, 3) and rgb.dtype == np.uint8 and depth.shape == (42, 56)
        np.testing.assert_array_equal(rgb, rgb2)
        np.testing.assert_array_equal(depth, depth2)
        assert np.isfinite(depth).mean() > 0.2  # the view sees the forest, not only sky
    assert not np.array_equal(first[0][0], first[1][0])  # different places and looks
    other = ForestCalibration(count=5, seed=4).views((42, 56))
    assert not np.array_equal(first[0][0], other[0][0])
    assert spec.meta() != ForestCalibration(count=6, seed=3).meta()


def test_calibration_batches_are_preprocessed_network_inputs() -> None:
    pre = Preprocessor(image_size=SIZE, num_clusters=16)
    batches = calibration_batches(ForestCalibration(count=3), pre, batch=2)
    assert [tuple(rgb.shape) for rgb, _ in batches] == [(2, 3, *SIZE), (1, 3, *SIZE)]
    depth = torch.cat([d for _, d in batches])
    assert depth.shape == (3, 1, *SIZE) and 0 <= depth.min() and depth.max() <= 1


def test_only_the_vit_block_linears_are_chosen(model) -> None:
    from dad_ros.model.openvino_graphs import export_descriptor
    from dad_ros.model.quantize import block_linear_nodes

    program = export_descriptor(model, 'student', SIZE)
    names = block_linear_nodes(program)
    assert len(names) == 4 * model.config.depth  # qkv, proj, fc1, fc2 per block
    linears = [n for n in program.graph.nodes if n.target is torch.ops.aten.linear.default]
    assert len(linears) > len(names)  # SALAD's token MLP (and more) are left out


def test_int8_needs_openvino_and_is_refused_on_torch(monkeypatch) -> None:
    with pytest.raises(ConfigError, match='openvino backend'):
        resolve_runtime('int8', 'torch', CPU, AVX2, 0.0)
    monkeypatch.setattr(runtime_mod, 'openvino_available', lambda: True)
    monkeypatch.setattr(runtime_mod, 'nncf_available', lambda: False)
    with pytest.raises(ConfigError, match=r"dad_ros\[int8\]"):
        resolve_runtime('int8', 'openvino', CPU, AVX2, 0.0)
    monkeypatch.setattr(runtime_mod, 'nncf_available', lambda: True)
    backend, choice, _ = resolve_runtime('int8', 'auto', CPU, AVX2, 0.0)
    assert (backend, choice.name, choice.dtype) == ('openvino', 'int8', torch.float32)
    assert 'emulated and slower than fp32' in choice.reason
    assert 'avx512_vnni' in resolve_runtime('int8', 'openvino', CPU, VNNI, 0.0)[1].reason
    with pytest.raises(ConfigError, match='CPU'):
        resolve_runtime('int8', 'openvino', torch.device('cuda'), VNNI, 0.0)


# --------------------------------------------------------------------- quantised graphs


@pytest.fixture(scope='module')
def int8_cache(tmp_path_factory) -> Path:
    pytest.importorskip('openvino')
    pytest.importorskip('nncf')
    return tmp_path_factory.mktemp('int8')


@pytest.fixture(scope='module')
def int8_encoder(model, int8_cache) -> Encoder:
    lines: list[str] = []
    enc = Encoder(model, 'int8', 'openvino', cache_dir=int8_cache, log=lines.append,
                  calibration=ForestCalibration())
    enc.prepare(['student'], list(SIZE))
    assert any('int8 graph' in line for line in lines), lines
    return enc


def _cosines(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a.double() * b.double()).sum(-1)


@pytest.mark.slow  # an OpenVINO conversion and an NNCF calibration (tens of seconds)
def test_int8_graph_quantises_exactly_the_vit_linears(int8_encoder, model) -> None:
    from dad_ros.model.quantize import quantised_ops

    folder, cached = int8_encoder._runner.entries[('student', *SIZE)]
    assert not cached and '-int8-' in folder.name
    import openvino as ov

    ops = quantised_ops(ov.Core().read_model(folder / 'model.xml'))
    assert len(ops) == 4 * model.config.depth
    assert all(op.endswith('/aten.linear.default/MatMul') for op in ops)
    compiled = int8_encoder._runner.prepare('student', SIZE).get_compiled_model()
    ran = {op.get_rt_info()['runtimePrecision'].astype(str)
           for op in compiled.get_runtime_model().get_ops()}
    assert {'u8', 'i8'} & ran and 'f32' in ran  # INT8 kernels, the rest fp32


@pytest.mark.slow  # an OpenVINO conversion and an NNCF calibration (tens of seconds)
def test_int8_fidelity_against_fp32(int8_encoder, model) -> None:
    rgb, depth = student_batch()
    with torch.inference_mode():
        expected = model.student(rgb, depth)
    got = int8_encoder.student(rgb, depth)
    cos = _cosines(got, expected)
    assert cos.min() >= INT8_MIN_COSINE
    assert cos.min() < 1 - 1e-6  # it is quantised: not the fp32 graph
    torch.testing.assert_close(got.norm(dim=-1), torch.ones(3), atol=1e-5, rtol=0)
    # Retrieval: queries from one forest traversal against a database from another.
    pre = Preprocessor(image_size=SIZE, num_clusters=model.config.num_clusters)
    frames = calibration_batches(ForestCalibration(count=16, seed=9), pre, batch=16)[0]
    with torch.inference_mode():
        ref = model.student(*frames).numpy()
    out = int8_encoder.student(*frames).numpy()
    fid = compare(ref[::2], ref[1::2], out[::2], out[1::2])
    assert fid.min_cosine >= INT8_MIN_COSINE_FOREST and fid.top1_agreement >= INT8_MIN_TOP1


@pytest.mark.slow  # an OpenVINO conversion and an NNCF calibration (tens of seconds)
def test_int8_is_cached_per_weights_and_calibration(int8_encoder, model, int8_cache) -> None:
    from dad_ros.model.openvino_backend import entry_meta, entry_name

    folder, _ = int8_encoder._runner.entries[('student', *SIZE)]
    again = Encoder(model, 'int8', 'openvino', cache_dir=int8_cache, log=lambda _m: None,
                    calibration=ForestCalibration())
    again.prepare(['student'], list(SIZE))
    assert again._runner.entries[('student', *SIZE)] == (folder, True)
    name = entry_name(entry_meta(model, 'student', SIZE, 'int8', ForestCalibration()))
    assert name == folder.name
    assert entry_name(entry_meta(model, 'student', SIZE, 'int8', ForestCalibration(8))) != name
    assert entry_name(entry_meta(model, 'student', SIZE, 'whole')) != name
    tuned = copy.deepcopy(model)
    with torch.no_grad():
        tuned.depth_embed.weight.mul_(1.5)
    assert entry_name(entry_meta(tuned, 'student', SIZE, 'int8', ForestCalibration())) != name
    with pytest.raises(ConfigError, match='calibration frames'):
        Encoder(model, 'int8', 'openvino', cache_dir=int8_cache)
