"""ONNX export and the onnxruntime backend: parity with torch, dynamic batch, cache, CLI."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch
from model_support import student_batch, tiny_student

from dad_ros.errors import ConfigError
from dad_ros.model import runtime
from dad_ros.model.onnx_backend import PREFERRED_PROVIDERS, choose_providers
from dad_ros.model.runtime import Encoder, onnx_precision, resolve_backend

#: The issue's bars: fp32 ONNX on onnxruntime against torch fp32, and the fp16 export.
FP32_MIN_COSINE = 0.99999
FP16_MIN_COSINE = 0.9999
SIZE = (126, 154)
CPU = torch.device('cpu')
CPU_ONLY = ['CPUExecutionProvider']


@pytest.fixture(scope='module')
def model():
    return tiny_student()


@pytest.fixture(scope='module')
def batch() -> tuple[torch.Tensor, torch.Tensor]:
    return student_batch()


@pytest.fixture(scope='module')
def reference(model, batch):
    with torch.inference_mode():
        return model.teacher(batch[0]), model.student(*batch)


@pytest.fixture(scope='module')
def ort_cache(tmp_path_factory) -> Path:
    pytest.importorskip('onnxruntime')
    pytest.importorskip('onnxscript')
    return tmp_path_factory.mktemp('onnx')


@pytest.fixture(scope='module')
def ort_fp32(model, ort_cache):
    enc = Encoder(model, 'fp32', 'onnxruntime', cache_dir=ort_cache, log=lambda _line: None,
                  providers=CPU_ONLY)
    enc.prepare(['teacher', 'student'], list(SIZE))
    return enc


def cosine(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a.double() * b.double()).sum(-1)


# ------------------------------------------------------------------------- pure parts


def test_providers_pass_through_or_default_to_the_best() -> None:
    available = ['AzureExecutionProvider', 'CUDAExecutionProvider', 'CPUExecutionProvider']
    assert choose_providers([], available) == ['CUDAExecutionProvider', 'CPUExecutionProvider']
    assert choose_providers(['CPUExecutionProvider'], available) == ['CPUExecutionProvider']
    with pytest.raises(ConfigError, match='no TensorrtExecutionProvider'):
        choose_providers(['TensorrtExecutionProvider'], available)
    assert choose_providers([], ['OnlyThis']) == ['OnlyThis']
    assert PREFERRED_PROVIDERS[-1] == 'CPUExecutionProvider'


def test_onnxruntime_precisions_and_refusals(monkeypatch) -> None:
    assert onnx_precision('auto').name == 'fp32'
    assert onnx_precision('fp16').dtype == torch.float16
    with pytest.raises(ConfigError, match='fp32 or fp16 exports'):
        onnx_precision('bf16')
    monkeypatch.setattr(runtime, 'onnxruntime_available', lambda: False)
    with pytest.raises(ConfigError, match=r"pip install 'dad_ros\[onnx\]'"):
        resolve_backend('onnxruntime', CPU)
    monkeypatch.setattr(runtime, 'onnxruntime_available', lambda: True)
    with pytest.raises(ConfigError, match='use device cpu'):
        resolve_backend('onnxruntime', torch.device('cuda'))
    assert resolve_backend('onnxruntime', CPU)[0] == 'onnxruntime'


# --------------------------------------------------------------------- exports (slow)


@pytest.mark.slow  # two ONNX exports (seconds each)
def test_fp32_onnx_matches_torch_with_a_dynamic_batch(model, batch, reference, ort_fp32) -> None:
    teacher, student = reference
    assert ort_fp32.tag == 'onnxruntime-fp32'
    assert cosine(ort_fp32.teacher(batch[0]), teacher).min() >= FP32_MIN_COSINE
    got = ort_fp32.student(*batch)
    assert cosine(got, student).min() >= FP32_MIN_COSINE
    torch.testing.assert_close(got.norm(dim=-1), torch.ones(3), atol=1e-5, rtol=0)
    one = ort_fp32.student(batch[0][1:2], batch[1][1:2])
    torch.testing.assert_close(one[0], got[1], atol=1e-5, rtol=0)


@pytest.mark.slow
def test_export_uses_opset_18_layer_normalization_and_named_io(ort_fp32) -> None:
    onnx = pytest.importorskip('onnx')
    path, _ = ort_fp32._runner.entries[('student', *SIZE)]
    proto = onnx.load(str(path))
    assert max(o.version for o in proto.opset_import if o.domain in ('', 'ai.onnx')) >= 17
    ops = {node.op_type for node in proto.graph.node}
    assert 'LayerNormalization' in ops and 'ReduceMean' not in ops
    assert [i.name for i in proto.graph.input] == ['rgb', 'depth']
    assert [o.name for o in proto.graph.output] == ['descriptor']
    dim = proto.graph.input[0].type.tensor_type.shape.dim[0]
    assert dim.dim_param and not dim.dim_value  # the batch is symbolic


@pytest.mark.slow
def test_a_second_encoder_reuses_the_export_and_new_weights_do_not(model, batch, ort_cache,
                                                                   ort_fp32) -> None:
    again = Encoder(model, 'fp32', 'onnxruntime', cache_dir=ort_cache, log=lambda _l: None,
                    providers=CPU_ONLY)
    again.prepare(['teacher'], list(SIZE))
    assert again._runner.entries[('teacher', *SIZE)] == (
        ort_fp32._runner.entries[('teacher', *SIZE)][0], True)
    dad = copy.deepcopy(model)
    with torch.no_grad():
        dad.alpha.fill_(0.25)
    from dad_ros.model.onnx_backend import entry_path

    for kind, same in (('teacher', True), ('student', False)):
        paths = [entry_path(m, kind, SIZE, 'fp32', ort_cache) for m in (model, dad)]
        assert (paths[0] == paths[1]) == same


@pytest.mark.slow  # one ONNX export
def test_fp16_export_keeps_fp32_io_and_matches_torch(model, batch, reference, tmp_path) -> None:
    ort = pytest.importorskip('onnxruntime')
    onnx = pytest.importorskip('onnx')
    from dad_ros.model.onnx_export import export_onnx

    path = export_onnx(model, 'student', SIZE, tmp_path / 'student-fp16.onnx', 'fp16')
    proto = onnx.load(str(path))
    kinds = {init.data_type for init in proto.graph.initializer if len(init.dims) == 2}
    assert kinds == {onnx.TensorProto.FLOAT16}  # the matrices are stored in fp16
    assert proto.graph.input[0].type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    session = ort.InferenceSession(str(path), providers=CPU_ONLY)
    rgb, depth = batch
    (got,) = session.run(None, {'rgb': rgb.numpy(), 'depth': depth.numpy()})
    assert got.dtype == np.float32
    assert cosine(torch.from_numpy(got), reference[1]).min() >= FP16_MIN_COSINE


@pytest.mark.slow  # one ONNX export through the CLI
def test_export_command_writes_the_teacher(tmp_path, model, batch, reference) -> None:
    ort = pytest.importorskip('onnxruntime')
    from dad_ros.cli import main
    from dad_ros.model import save_salad

    ckpt = save_salad(model, tmp_path / 'salad.ckpt')
    out = tmp_path / 'out'
    code = main(['export', '--format', 'onnx', '--checkpoint', str(ckpt), '--kind', 'teacher',
                 '--image-size', str(SIZE[0]), str(SIZE[1]), '--out', str(out)])
    assert code == 0
    (path,) = out.glob('*.onnx')
    assert path.name == f'teacher-{SIZE[0]}x{SIZE[1]}-fp32.onnx'
    (got,) = ort.InferenceSession(str(path), providers=CPU_ONLY).run(None,
                                                                     {'rgb': batch[0].numpy()})
    assert cosine(torch.from_numpy(got), reference[0]).min() >= FP32_MIN_COSINE


def test_export_command_refuses_a_student_without_dad(tmp_path, model, capsys) -> None:
    from dad_ros.cli import main
    from dad_ros.model import save_salad

    ckpt = save_salad(model, tmp_path / 'salad.ckpt')
    code = main(['export', '--checkpoint', str(ckpt), '--kind', 'student', '--out',
                 str(tmp_path)])
    assert code == 2 and '--dad' in capsys.readouterr().err
