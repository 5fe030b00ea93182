"""Encoder runtime: precisions, backends, `auto` choices, the OpenVINO conversion cache."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch
from model_support import student_batch, tiny_student

from dad_ros.commands.runtime_args import BACKEND_CHOICES, PRECISION_CHOICES
from dad_ros.errors import ConfigError
from dad_ros.model import precision as precision_mod
from dad_ros.model import runtime
from dad_ros.model.precision import PRECISIONS, cpu_flags, resolve_precision
from dad_ros.model.runtime import BACKENDS, Encoder, resolve_backend

#: Lowest cosine to fp32 accepted for bf16 and OpenVINO-bf16 descriptors of these tiny random
#: test models: measured >= 0.99999 here, so the bound leaves 50x that distance to 1. (Other
#: models move differently: ViT-B/14 at 322 px 0.99998, the trained demo SALAD 0.99945, see
#: bench/fidelity.py; this bound is for the test models only.)
BF16_MIN_COSINE = 0.9995
#: fp32 OpenVINO against fp32 torch (different kernels, same precision): measured >= 0.9999998.
FP32_MIN_COSINE = 0.99999
CPU = torch.device('cpu')
NO_BF16 = frozenset({'avx2', 'avx512f'})
BF16 = frozenset({'avx512f', 'avx512_bf16', 'amx_bf16'})


@pytest.fixture(scope='module')
def model():
    return tiny_student()


@pytest.fixture(scope='module')
def batch() -> tuple[torch.Tensor, torch.Tensor]:
    return student_batch()


def cosine(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a.double() * b.double()).sum(-1)


def reference(model, batch):
    rgb, depth = batch
    with torch.inference_mode():
        return model.teacher(rgb), model.student(rgb, depth)


# --------------------------------------------------------------------------- precision


def test_flag_choices_match_the_runtime() -> None:
    assert PRECISION_CHOICES == PRECISIONS
    assert BACKEND_CHOICES == BACKENDS


def test_cpu_flags_are_read_from_cpuinfo(tmp_path: Path) -> None:
    info = tmp_path / 'cpuinfo'
    info.write_text('processor\t: 0\nflags\t\t: fpu avx2 avx512_bf16 amx_bf16\n')
    assert {'avx2', 'avx512_bf16', 'amx_bf16'} <= cpu_flags(info)


@pytest.mark.parametrize(('flags', 'expected'), [(BF16, torch.bfloat16),
                                                 (NO_BF16, torch.float32)])
def test_auto_precision_on_cpu_follows_the_bf16_flags(monkeypatch, flags, expected) -> None:
    monkeypatch.setattr(precision_mod, 'cpu_flags', lambda: flags)
    choice = resolve_precision('auto', 'cpu')
    assert choice.dtype == expected
    assert choice.reason.startswith(f'auto chose {choice.name}')
    assert ('reports none of' in choice.reason) == (expected == torch.float32)


@pytest.mark.parametrize('bf16', [True, False])
def test_auto_precision_on_cuda_follows_bf16_support(monkeypatch, bf16: bool) -> None:
    monkeypatch.setattr(torch.cuda, 'is_bf16_supported', lambda including_emulation=True: bf16)
    choice = resolve_precision('auto', torch.device('cuda', 0))
    assert choice.dtype == (torch.bfloat16 if bf16 else torch.float32)
    assert resolve_precision('fp16', 'cuda').dtype == torch.float16


def test_fp16_needs_fast_fp16_and_unknown_names_are_refused(monkeypatch) -> None:
    monkeypatch.setattr(precision_mod, 'cpu_flags', lambda: BF16 | {'avx512_fp16'})
    with pytest.raises(ConfigError, match='fp16 needs fast fp16'):
        resolve_precision('fp16', 'cpu')
    monkeypatch.setattr(precision_mod, 'cpu_flags', lambda: BF16 | {'amx_fp16'})
    assert resolve_precision('fp16', 'cpu').dtype == torch.float16
    with pytest.raises(ConfigError, match='precision must be one of'):
        resolve_precision('int8', 'cpu')


def test_explicit_bf16_without_bf16_units_says_it_is_emulated(monkeypatch) -> None:
    monkeypatch.setattr(precision_mod, 'cpu_flags', lambda: NO_BF16)
    choice = resolve_precision('bf16', 'cpu')
    assert choice.dtype == torch.bfloat16 and 'emulated' in choice.reason


# ----------------------------------------------------------------------------- backend


@pytest.mark.parametrize('installed', [True, False])
def test_auto_backend_is_torch_with_or_without_openvino(monkeypatch, installed: bool) -> None:
    monkeypatch.setattr(runtime, 'openvino_available', lambda: installed)
    name, reason = resolve_backend('auto', CPU)
    assert name == 'torch' and reason.startswith('auto chose torch')
    assert resolve_backend('auto', torch.device('cuda'))[0] == 'torch'
    if installed:
        assert resolve_backend('openvino', CPU)[0] == 'openvino'


def test_openvino_is_refused_without_the_package_or_on_a_gpu(monkeypatch) -> None:
    monkeypatch.setattr(runtime, 'openvino_available', lambda: False)
    with pytest.raises(ConfigError, match=r"pip install 'dad_ros\[openvino\]'"):
        resolve_backend('openvino', CPU)
    monkeypatch.setattr(runtime, 'openvino_available', lambda: True)
    with pytest.raises(ConfigError, match='runs on the CPU'):
        resolve_backend('openvino', torch.device('cuda'))
    with pytest.raises(ConfigError, match='backend must be one of'):
        resolve_backend('onnx', CPU)


def test_encoder_without_openvino_and_bf16_is_torch_fp32(monkeypatch, model, batch) -> None:
    monkeypatch.setattr(runtime, 'openvino_available', lambda: False)
    monkeypatch.setattr(precision_mod, 'cpu_flags', lambda: NO_BF16)
    enc = Encoder(model, log=lambda _line: None)
    assert enc.tag == 'torch-fp32'
    assert 'auto chose fp32' in enc.describe() and 'auto chose torch' in enc.describe()
    assert torch.equal(enc.teacher(batch[0]), reference(model, batch)[0])


# ---------------------------------------------------------------------- torch backend


def test_fp32_torch_is_bit_exact(model, batch) -> None:
    enc = Encoder(model, 'fp32', 'torch', log=lambda _line: None)
    teacher, student = reference(model, batch)
    assert torch.equal(enc.teacher(batch[0]), teacher)
    assert torch.equal(enc.student(*batch), student)
    assert torch.equal(enc(*batch), student)
    # The heads/combine split the other paths use is the same computation, bit for bit.
    with torch.inference_mode():
        assert torch.equal(model.aggregator.combine(*model.head_outputs(*batch)), student)


def test_bf16_torch_keeps_bf16_vit_weights_fp32_salad_and_fp32_outputs(model, batch) -> None:
    before = copy.deepcopy(model.state_dict())
    enc = Encoder(model, 'bf16', 'torch', log=lambda _line: None)
    net = enc._runner.model
    assert net.backbone.blocks[0].attn.qkv.weight.dtype == torch.bfloat16
    assert net.depth_embed.weight.dtype == torch.bfloat16
    # SALAD's heads read the widened ViT outputs: most of bf16's error sat in them
    assert all(p.dtype == torch.float32 for p in net.aggregator.parameters())
    assert net.backbone.pos_embed.dtype == torch.float32
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in before.items())
    assert model.alpha.dtype == torch.float32  # the caller's model is untouched
    teacher, student = reference(model, batch)
    got_t, got_s = enc.teacher(batch[0]), enc.student(*batch)
    for got, ref in ((got_t, teacher), (got_s, student)):
        assert got.dtype == torch.float32 and got.device.type == 'cpu'
        torch.testing.assert_close(got.norm(dim=-1), torch.ones(len(got)), atol=1e-6, rtol=0)
        assert cosine(got, ref).min() >= BF16_MIN_COSINE
        assert not torch.equal(got, ref)  # it did run in bf16


def test_fp16_autocast_runs_where_allowed(monkeypatch, model, batch) -> None:
    monkeypatch.setattr(precision_mod, 'cpu_flags', lambda: frozenset({'amx_fp16'}))
    enc = Encoder(model, 'fp16', 'torch', log=lambda _line: None)
    got = enc.student(*batch)
    assert got.dtype == torch.float32
    assert cosine(got, reference(model, batch)[1]).min() >= BF16_MIN_COSINE


def test_student_needs_depth_and_an_fp32_model(model, batch) -> None:
    enc = Encoder(model, 'fp32', 'torch', log=lambda _line: None)
    with pytest.raises(ConfigError, match='needs a depth batch'):
        enc.student(batch[0], None)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match='fp32 model'):
        Encoder(copy.deepcopy(model).double(), 'fp32', 'torch')


# ------------------------------------------------------------------- openvino backend


@pytest.fixture(scope='module')
def ov_cache(tmp_path_factory) -> Path:
    pytest.importorskip('openvino')
    return tmp_path_factory.mktemp('ov')


@pytest.fixture(scope='module')
def ov_fp32(model, ov_cache):
    enc = Encoder(model, 'fp32', 'openvino', cache_dir=ov_cache, log=lambda _line: None)
    enc.prepare(['teacher', 'student'], [126, 154])
    return enc


@pytest.mark.slow  # an OpenVINO conversion (seconds)
def test_openvino_agrees_with_torch_and_batch_is_dynamic(model, batch, ov_fp32) -> None:
    teacher, student = reference(model, batch)
    assert cosine(ov_fp32.teacher(batch[0]), teacher).min() >= FP32_MIN_COSINE
    assert cosine(ov_fp32.student(*batch), student).min() >= FP32_MIN_COSINE
    one = ov_fp32.student(batch[0][1:2], batch[1][1:2])  # batch 1 through the same graph
    torch.testing.assert_close(one[0], ov_fp32.student(*batch)[1], atol=1e-5, rtol=0)
    assert len(ov_fp32._runner.entries) == 2
    # fp32 compiles the whole encoder: one graph, the descriptor its only output.
    assert all('-whole-' in folder.name for folder, _ in ov_fp32._runner.entries.values())
    request = ov_fp32._runner.prepare('student', (126, 154))
    assert len(request.get_compiled_model().outputs) == 1


@pytest.mark.slow  # an OpenVINO conversion (seconds)
def test_openvino_fp32_heads_graph_matches_the_whole_graph(model, batch, ov_cache,
                                                           ov_fp32) -> None:
    heads = Encoder(model, 'fp32', 'openvino', cache_dir=ov_cache, log=lambda _line: None,
                    openvino_graph='heads')
    got = heads.teacher(batch[0])
    assert len(heads._runner.prepare('teacher', (126, 154)).get_compiled_model().outputs) == 3
    assert cosine(got, ov_fp32.teacher(batch[0])).min() >= FP32_MIN_COSINE
    with pytest.raises(ConfigError, match='int8'):
        Encoder(model, 'fp32', 'openvino', cache_dir=ov_cache, openvino_graph='int8')


@pytest.mark.slow  # an OpenVINO conversion (seconds)
def test_openvino_bf16_within_the_measured_bound(model, batch, ov_cache, ov_fp32) -> None:
    enc = Encoder(model, 'bf16', 'openvino', cache_dir=ov_cache, log=lambda _line: None)
    teacher, student = reference(model, batch)
    got_t, got_s = enc.teacher(batch[0]), enc.student(*batch)
    assert cosine(got_t, teacher).min() >= BF16_MIN_COSINE
    assert cosine(got_s, student).min() >= BF16_MIN_COSINE
    torch.testing.assert_close(got_s.norm(dim=-1), torch.ones(3), atol=1e-6, rtol=0)
    # bf16 compiles the heads (the transport stays fp32 torch): not fp32's whole graph.
    assert all('-heads-' in folder.name for folder, _ in enc._runner.entries.values())


def test_openvino_cache_key_follows_weights_kind_and_size(model) -> None:
    pytest.importorskip('openvino')
    from dad_ros.model.openvino_backend import entry_meta, entry_name

    def name(m, kind='teacher', size=(126, 154)) -> str:
        return entry_name(entry_meta(m, kind, size))

    dad = copy.deepcopy(model)
    with torch.no_grad():
        dad.alpha.fill_(0.25)
    # Another DAD checkpoint (alpha, F_d) keeps the teacher's graph, not the student's.
    assert name(dad) == name(model)
    assert name(dad, 'student') != name(model, 'student')
    # An RGB fine-tune changes the patch embedding but keeps base_fingerprint: new graph.
    tuned = copy.deepcopy(model)
    with torch.no_grad():
        tuned.backbone.patch_embed.proj.weight.mul_(1.5)
    assert tuned.base_fingerprint == model.base_fingerprint
    assert name(tuned) != name(model)
    assert name(model, size=(126, 126)) != name(model)
    assert name(model, 'student') != name(model)
    assert name(copy.deepcopy(model)) == name(model)


@pytest.mark.slow  # an OpenVINO conversion (seconds)
def test_openvino_never_reuses_a_stale_conversion(model, batch, ov_cache, ov_fp32) -> None:
    folder, _ = ov_fp32._runner.entries[('teacher', 126, 154)]
    dad = copy.deepcopy(model)
    with torch.no_grad():
        dad.alpha.fill_(0.25)
    enc = Encoder(dad, 'fp32', 'openvino', cache_dir=ov_cache, log=lambda _line: None)
    enc.prepare(['teacher', 'student'], [126, 154])
    assert enc._runner.entries[('teacher', 126, 154)] == (folder, True)
    new_student, cached = enc._runner.entries[('student', 126, 154)]
    assert not cached and new_student != ov_fp32._runner.entries[('student', 126, 154)][0]
    with torch.inference_mode():
        expected = dad.student(*batch)
    assert cosine(enc.student(*batch), expected).min() >= FP32_MIN_COSINE
    assert cosine(expected, reference(model, batch)[1]).min() < 0.999  # alpha mattered


@pytest.mark.slow  # an OpenVINO conversion (seconds)
def test_damaged_cache_entry_is_converted_again(model, batch, ov_cache, ov_fp32) -> None:
    folder, _ = ov_fp32._runner.entries[('teacher', 126, 154)]
    (folder / 'model.xml').write_text('<net broken')
    lines: list[str] = []
    enc = Encoder(model, 'fp32', 'openvino', cache_dir=ov_cache, log=lines.append)
    got = enc.teacher(batch[0])
    assert cosine(got, reference(model, batch)[0]).min() >= FP32_MIN_COSINE
    assert any('unreadable' in line for line in lines)
    assert enc._runner.entries[('teacher', 126, 154)] == (folder, False)
    assert (folder / 'model.xml').read_text().startswith('<?xml')


#: CPU flags with which OpenVINO's CPU plugin runs bf16 kernels (else it compiles fp32).
OV_BF16_FLAGS = ('amx_bf16', 'avx512_bf16')


def _ov_has_bf16() -> bool:
    import openvino as ov

    return 'BF16' in ov.Core().get_property('CPU', 'OPTIMIZATION_CAPABILITIES')


def _graph_precisions(enc: Encoder, kind: str) -> set[str]:
    """runtimePrecision of every node of the compiled (execution) graph."""
    request = enc._runner.prepare(kind, (126, 154))
    graph = request.get_compiled_model().get_runtime_model()
    return {op.get_rt_info()['runtimePrecision'].astype(str) for op in graph.get_ops()}


@pytest.mark.slow  # an OpenVINO conversion (seconds)
def test_openvino_fp32_execution_graph_runs_fp32(ov_fp32) -> None:
    assert ov_fp32._runner.runtime_precision('teacher', (126, 154)) == 'fp32'
    ran = _graph_precisions(ov_fp32, 'student')
    assert 'f32' in ran and not ran & {'bf16', 'f16'}


@pytest.mark.slow  # an OpenVINO conversion (seconds)
def test_openvino_bf16_execution_graph_runs_bf16(model, batch, ov_cache, ov_fp32) -> None:
    if not _ov_has_bf16():
        present = sorted(cpu_flags() & set(OV_BF16_FLAGS))
        why = (f'has {", ".join(present)} yet OpenVINO reports no BF16' if present
               else 'has neither')
        pytest.skip(f'OpenVINO runs bf16 only with {" or ".join(OV_BF16_FLAGS)}; this CPU {why}')
    enc = Encoder(model, 'bf16', 'openvino', cache_dir=ov_cache, log=lambda _line: None)
    enc.student(*batch)
    assert enc._runner.runtime_precision('student', (126, 154)) == 'bf16'
    assert 'bf16' in _graph_precisions(enc, 'student')


@pytest.mark.slow  # an OpenVINO conversion (seconds)
def test_openvino_bf16_without_the_units_says_it_compiled_fp32(model, batch, ov_cache,
                                                               ov_fp32) -> None:
    if _ov_has_bf16():
        pytest.skip('this CPU runs OpenVINO bf16 (amx_bf16 / avx512_bf16): no fallback to see')
    lines: list[str] = []
    enc = Encoder(model, 'bf16', 'openvino', cache_dir=ov_cache, log=lines.append)
    enc.teacher(batch[0])
    assert enc._runner.runtime_precision('teacher', (126, 154)) == 'fp32'
    assert not _graph_precisions(enc, 'teacher') & {'bf16', 'f16'}
    assert any('bf16 was asked for, the CPU plugin compiled the teacher for 126x154 as fp32'
               in line for line in lines), lines

def test_openvino_compiles_one_stream_on_every_usable_core(model) -> None:
    pytest.importorskip('openvino')
    from dad_ros.model.openvino_backend import OpenVinoRunner, usable_cores

    config = OpenVinoRunner(model, 'fp32').compile_config()
    assert config['NUM_STREAMS'] == '1'
    assert config['INFERENCE_NUM_THREADS'] == str(usable_cores())
    assert OpenVinoRunner(model, 'fp32', 1).compile_config()['INFERENCE_NUM_THREADS'] == '1'
    own = OpenVinoRunner(model, 'fp32', properties={'INFERENCE_NUM_THREADS': '0'})
    assert own.compile_config()['INFERENCE_NUM_THREADS'] == '0'  # properties win


def test_openvino_threads_are_not_pinned_unless_asked(model, ov_cache, batch) -> None:
    """A pinned thread waits on the core another process holds (docs/model.md, busy cores)."""
    pytest.importorskip('openvino')
    from dad_ros.model.openvino_backend import OpenVinoRunner

    def pinned(runner: OpenVinoRunner) -> bool:
        runner.prepare('teacher', (126, 154))
        compiled = runner.prepare('teacher', (126, 154)).get_compiled_model()
        return bool(compiled.get_property('ENABLE_CPU_PINNING'))

    assert not pinned(OpenVinoRunner(model, 'fp32', cache_dir=ov_cache))
    assert pinned(OpenVinoRunner(model, 'fp32', cache_dir=ov_cache,
                                 properties={'ENABLE_CPU_PINNING': 'YES'}))
