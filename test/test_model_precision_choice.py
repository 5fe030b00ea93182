"""The precision and backend choices no other test reaches without an export or a GPU.

Which number format runs is invisible in the descriptors (bf16 is within 1e-5 cosine of
fp32), so a wrong choice shows only as speed: these pin the flag parsing, the fallback when
/proc/cpuinfo is unreadable, the onnxruntime refusals and the cached-descriptor format.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from dad_ros.errors import ConfigError
from dad_ros.model import policy, runtime
from dad_ros.model import precision as precision_mod
from dad_ros.model.precision import cpu_fast_dtype, cpu_flags, dtype_name, resolve_precision
from dad_ros.model.runtime import onnx_precision, resolve_backend, resolve_runtime
from dad_ros.train.precision import (
    StepPrecision,
    from_storage,
    resolve_step_precision,
    to_storage,
)

CPU = torch.device('cpu')


def _probes(monkeypatch: pytest.MonkeyPatch, **answers: bool) -> None:
    """torch.cpu's private bf16 / AMX probes answering as given (absent when not named)."""
    for name in ('_is_avx512_bf16_supported', '_is_amx_tile_supported',
                 '_is_amx_fp16_supported'):
        if name in answers:
            monkeypatch.setattr(torch.cpu, name, lambda v=answers[name]: v, raising=False)
        else:
            monkeypatch.delattr(torch.cpu, name, raising=False)


def test_without_cpuinfo_the_flags_come_from_torchs_probes(monkeypatch, tmp_path) -> None:
    _probes(monkeypatch, _is_avx512_bf16_supported=True, _is_amx_tile_supported=False,
            _is_amx_fp16_supported=True)
    assert cpu_flags(tmp_path / 'missing') == frozenset({'avx512_bf16', 'amx_fp16'})
    _probes(monkeypatch, _is_amx_tile_supported=True)  # the others absent in this torch
    assert cpu_flags(tmp_path / 'missing') == frozenset({'amx_bf16'})
    # a cpuinfo without a flags line (some containers) falls back too
    info = tmp_path / 'cpuinfo'
    info.write_text('processor\t: 0\nmodel name\t: x\n')
    assert cpu_flags(info) == frozenset({'amx_bf16'})


def test_cpuinfo_flags_of_the_first_cpu_and_arm_features(tmp_path) -> None:
    info = tmp_path / 'cpuinfo'
    info.write_text('processor\t: 0\nflags\t\t: fpu avx2 amx_bf16\n\n'
                    'processor\t: 1\nflags\t\t: fpu\n')
    assert cpu_flags(info) == frozenset({'fpu', 'avx2', 'amx_bf16'})
    info.write_text('processor\t: 0\nFeatures\t: fp asimd bf16\n')
    assert cpu_flags(info) == frozenset({'fp', 'asimd', 'bf16'})
    # a model name that is not UTF-8 (seen on some virtual CPUs) does not hide the flags
    info.write_bytes(b'model name\t: Virtual \xff CPU\nflags\t\t: fpu avx2\n')
    assert cpu_flags(info) == frozenset({'fpu', 'avx2'})


def test_fast_dtype_reasons_name_the_flags() -> None:
    assert cpu_fast_dtype('bf16', frozenset({'avx512_bf16', 'amx_bf16'})) == (
        True, 'CPU reports amx_bf16 and avx512_bf16')
    assert cpu_fast_dtype('bf16', frozenset({'avx2'})) == (
        False, 'CPU reports none of amx_bf16, avx512_bf16')
    assert cpu_fast_dtype('fp16', frozenset({'amx_bf16', 'avx512_fp16'})) == (
        False, 'CPU reports none of amx_fp16')
    assert cpu_fast_dtype('fp16', frozenset({'amx_fp16'}))[0]


def test_cuda_without_native_bf16_is_fp32_under_auto(monkeypatch) -> None:
    asked: list[object] = []

    def emulation_only(including_emulation: object = True) -> bool:
        asked.append(including_emulation)
        return including_emulation is not False

    monkeypatch.setattr(torch.cuda, 'is_bf16_supported', emulation_only)
    choice = resolve_precision('auto', torch.device('cuda', 0))
    assert asked == [False]  # native support only: emulated bf16 is slower than fp32
    assert (choice.name, choice.dtype) == ('fp32', torch.float32)
    assert 'no native bf16 (compute capability < 8.0)' in choice.reason
    explicit = resolve_precision('bf16', torch.device('cuda', 0))
    assert explicit.dtype == torch.bfloat16 and 'emulated' in explicit.reason


def test_dtype_names_round_trip_and_others_are_refused() -> None:
    for name, dtype in (('fp32', torch.float32), ('bf16', torch.bfloat16),
                        ('fp16', torch.float16)):
        assert dtype_name(dtype) == name
    with pytest.raises(ConfigError, match='no precision name for torch.float64'):
        dtype_name(torch.float64)


def test_onnxruntime_backend_choices_and_refusals(monkeypatch) -> None:
    monkeypatch.setattr(runtime, 'onnxruntime_available', lambda: True)
    assert resolve_backend('onnxruntime', CPU) == ('onnxruntime', 'onnxruntime was asked for')
    backend, choice, _ = resolve_runtime('fp16', 'onnxruntime', CPU)
    assert (backend, choice.name, choice.reason) == ('onnxruntime', 'fp16',
                                                     'fp16 export was asked for')
    assert onnx_precision('auto') == (torch.float32, 'auto chose fp32 for onnxruntime', 'fp32')
    assert onnx_precision('fp32') == (torch.float32, 'fp32 was asked for', 'fp32')
    assert onnx_precision('fp16') == (torch.float16, 'fp16 export was asked for', 'fp16')
    with pytest.raises(ConfigError) as err:
        onnx_precision('bf16')
    assert str(err.value) == ("the onnxruntime backend runs fp32 or fp16 exports, not 'bf16'; "
                              'use fp32, fp16 or auto')
    with pytest.raises(ConfigError) as err:
        resolve_backend('onnxruntime', torch.device('cuda'))
    assert str(err.value) == ('the onnxruntime backend exports from a model on the CPU, not on '
                              'cuda (its execution providers choose the GPU); use device cpu')
    monkeypatch.setattr(runtime, 'onnxruntime_available', lambda: False)
    with pytest.raises(ConfigError, match=r"pip install 'dad_ros\[onnx\]'"):
        resolve_backend('onnxruntime', CPU)


def test_step_precision_follows_the_resolver_and_stores_bf16_bits(monkeypatch) -> None:
    monkeypatch.setattr(precision_mod, 'cpu_flags', lambda: frozenset({'amx_bf16'}))
    step = resolve_step_precision('auto', CPU)
    assert step == StepPrecision('cpu', 'bf16', 'auto chose bf16: CPU reports amx_bf16')
    assert step.dtype == torch.bfloat16 and step.storage_dtype == torch.bfloat16
    z = torch.tensor([[1.0, -2.5, 3.140625]])
    stored = to_storage(z, step)
    assert stored.dtype == np.int16
    # bf16 is the top half of the float32 bit pattern: exact for these values
    expected = (z.numpy().view(np.uint32) >> 16).astype(np.uint16).view(np.int16)
    np.testing.assert_array_equal(stored, expected)
    back = from_storage(stored, step)
    assert back.dtype == torch.bfloat16 and torch.equal(back.float(), z)
    with pytest.raises(ValueError, match='cached descriptors are float32, expected int16'):
        from_storage(z.numpy(), step)
    fp32 = resolve_step_precision('fp32', CPU)
    assert fp32.dtype is None and fp32.storage_dtype == torch.float32
    assert to_storage(z, fp32).dtype == np.float32
    with pytest.raises(ValueError, match='cached descriptors are int16, expected float32'):
        from_storage(stored, fp32)


def test_without_flags_the_cpus_own_are_read(monkeypatch) -> None:
    monkeypatch.setattr(precision_mod, 'cpu_flags', lambda: frozenset({'avx2'}))
    assert cpu_fast_dtype('bf16') == (False, 'CPU reports none of amx_bf16, avx512_bf16')
    monkeypatch.setattr(precision_mod, 'cpu_flags', lambda: frozenset({'avx512_bf16'}))
    assert cpu_fast_dtype('bf16') == (True, 'CPU reports avx512_bf16')


def test_openvino_is_allowed_unless_the_variable_says_0(monkeypatch) -> None:
    monkeypatch.delenv(policy.OPENVINO_ENV, raising=False)
    assert policy.openvino_allowed()
    for value, allowed in (('', True), (' 1 ', True), (' 0\n', False)):
        monkeypatch.setenv(policy.OPENVINO_ENV, value)
        assert policy.openvino_allowed() is allowed


def test_load_per_core_is_the_one_minute_load_over_the_usable_cores(monkeypatch) -> None:
    monkeypatch.setattr(os, 'getloadavg', lambda: (3.0, 2.0, 1.0))
    monkeypatch.setattr(os, 'sched_getaffinity', lambda pid: {0, 1, 2, 3}, raising=False)
    monkeypatch.setattr(os, 'cpu_count', lambda: 8)
    assert policy.load_per_core() == 0.75  # the affinity mask, not every core of the host
    monkeypatch.setattr(os, 'sched_getaffinity', lambda pid: {3})
    assert policy.load_per_core() == 3.0  # pinned to one core
    monkeypatch.delattr(os, 'sched_getaffinity')
    assert policy.load_per_core() == 3.0 / 8
    monkeypatch.setattr(os, 'cpu_count', lambda: None)
    assert policy.load_per_core() == 3.0

    def unknown() -> tuple[float, float, float]:
        raise OSError('no load average here')

    monkeypatch.setattr(os, 'getloadavg', unknown)
    assert policy.load_per_core() == 0.0


def test_the_auto_plan_names_avx512_vnni_either_way_and_avx2_without_openvino_is_fp32() -> None:
    avx512 = frozenset({'avx2', 'avx512f'})
    for vnni in ('avx512_vnni', 'avx512vnni'):  # the kernel's name, and older kernels'
        assert policy.cpu_kind(avx512 | {vnni}) == 'avx512_vnni'
    avx2 = frozenset({'avx2'})
    plan = policy.auto_cpu_plan(avx2, 0.0, openvino=False)
    assert (plan.backend, plan.precision) == ('torch', 'fp32')
    plan = policy.auto_cpu_plan(avx2, 0.0, openvino=True)
    assert (plan.backend, plan.precision) == ('openvino', 'fp32')
    assert plan.reason == ('avx2 CPU, load 0.00 per core (free): OpenVINO fp32 is the fastest '
                           'fp32 path measured on AVX2')


def test_a_reduced_step_precision_computes_under_autocast_and_fp32_does_not() -> None:
    a = torch.ones(2, 3)
    with StepPrecision('cpu', 'bf16', 'x').autocast():
        assert torch.is_autocast_enabled('cpu')
        assert (a @ a.T).dtype == torch.bfloat16
    with StepPrecision('cpu', 'fp32', 'x').autocast():
        assert not torch.is_autocast_enabled('cpu')
        assert (a @ a.T).dtype == torch.float32


def test_each_precision_resolves_to_its_dtype_and_is_logged_with_its_reason(
        monkeypatch, caplog) -> None:
    monkeypatch.setattr(precision_mod, 'cpu_flags', lambda: frozenset({'avx2'}))
    caplog.set_level('INFO', logger=precision_mod.LOG.name)
    assert resolve_precision('fp32', CPU) == (torch.float32, 'fp32 was asked for', 'fp32')
    assert resolve_precision('auto', CPU) == (
        torch.float32, 'auto chose fp32: CPU reports none of amx_bf16, avx512_bf16', 'fp32')
    assert resolve_precision('bf16', CPU) == (
        torch.bfloat16, 'bf16 was asked for (CPU reports none of amx_bf16, avx512_bf16: bf16 '
        'is emulated and slower than fp32 here)', 'bf16')
    assert caplog.messages[0] == 'precision fp32 on cpu: fp32 was asked for'
    with pytest.raises(ConfigError) as err:
        resolve_precision('fp16', CPU)
    assert str(err.value) == ('precision fp16 needs fast fp16 matrix units (CPU reports none '
                              'of amx_fp16); use bf16, fp32 or auto')
    with pytest.raises(ConfigError) as err:
        resolve_precision('int8', CPU)
    assert str(err.value) == "precision must be one of fp32, bf16, fp16, auto, got 'int8'"
    monkeypatch.setattr(precision_mod, 'cpu_flags', lambda: frozenset({'amx_bf16', 'amx_fp16'}))
    assert resolve_precision('auto', CPU) == (
        torch.bfloat16, 'auto chose bf16: CPU reports amx_bf16', 'bf16')
    assert resolve_precision('fp16', CPU) == (
        torch.float16, 'fp16 was asked for (CPU reports amx_fp16)', 'fp16')


def test_backend_reasons_and_refusals_name_the_choice_and_the_fix(monkeypatch) -> None:
    """The start-up log says why a backend runs; a refusal names the device or the extra."""
    cuda = torch.device('cuda', 0)
    assert resolve_backend('torch', CPU) == ('torch', 'torch was asked for')
    assert resolve_backend('auto', CPU) == (  # the load-blind answer, and the option
        'torch', 'auto chose torch: it keeps its speed on a shared CPU (OpenVINO is the explicit '
        'alternative)')
    assert resolve_backend('auto', cuda) == ('torch', 'auto chose torch: the device is cuda:0')
    with pytest.raises(ConfigError) as err:
        resolve_backend('tpu', CPU)
    assert "torch, openvino, onnxruntime, auto, got 'tpu'" in str(err.value)
    monkeypatch.setattr(runtime, 'openvino_available', lambda: True)
    assert resolve_backend('openvino', CPU) == ('openvino', 'openvino was asked for')
    with pytest.raises(ConfigError) as err:
        resolve_backend('openvino', cuda)
    assert 'the CPU, not on cuda:0' in str(err.value) and 'use backend torch' in str(err.value)
    monkeypatch.setattr(runtime, 'openvino_available', lambda: False)
    with pytest.raises(ConfigError) as err:
        resolve_backend('openvino', CPU)
    assert "needs the openvino package: pip install 'dad_ros[openvino]'" in str(err.value)
    assert 'use backend torch' in str(err.value)


def test_auto_plan_reasons_say_which_units_decided() -> None:
    """Each row's reason names the CPU kind, the load and what made the choice."""
    amx = frozenset({'avx2', 'avx512f', 'avx512_bf16', 'amx_bf16'})
    plan = policy.auto_cpu_plan(amx, 1.0, openvino=True)
    assert plan.reason == ('amx CPU, load 1.00 per core (busy): bf16 units, torch keeps its '
                           'speed under load')
    old = policy.auto_cpu_plan(frozenset({'sse4_2'}), 0.25, openvino=True)
    assert old.reason == ('other CPU, load 0.25 per core (free): no bf16 units, fp32 (INT8 is '
                          'not measured to win here)')
    avx2 = policy.auto_cpu_plan(frozenset({'avx2'}), 0.0, openvino=False)
    assert 'no bf16 units' in avx2.reason and f'{policy.OPENVINO_ENV}=0' in avx2.reason
    assert 'not installed' in avx2.reason


def test_int8_plan_reason_names_the_units_and_the_measurement(monkeypatch) -> None:
    monkeypatch.setattr(policy, 'INT8_MEASURED_WINS', frozenset({'avx512_vnni'}))
    plan = policy.auto_cpu_plan(frozenset({'avx512f', 'avx512_vnni'}), 0.0, True, int8=True)
    assert plan[:2] == ('openvino', 'int8')
    assert plan.reason == ('avx512_vnni CPU, load 0.00 per core (free): int8 units, INT8 '
                           'measured faster here with retrieval kept')


def test_explicit_bf16_on_a_bf16_cpu_is_not_called_emulated(monkeypatch) -> None:
    monkeypatch.setattr(precision_mod, 'cpu_flags', lambda: frozenset({'avx512_bf16'}))
    assert resolve_precision('bf16', CPU) == (
        torch.bfloat16, 'bf16 was asked for (CPU reports avx512_bf16)', 'bf16')


def test_cuda_reasons_name_the_device(monkeypatch) -> None:
    monkeypatch.setattr(torch.cuda, 'is_bf16_supported', lambda including_emulation=True: True)
    gpu = torch.device('cuda', 1)
    assert resolve_precision('fp16', gpu).reason == (
        'fp16 was asked for (CUDA device cuda:1 has fp16 tensor cores or units)')
    assert resolve_precision('bf16', gpu).reason == (
        'bf16 was asked for (CUDA device cuda:1 supports bf16)')
    assert resolve_precision('auto', gpu).reason == (
        'auto chose bf16: CUDA device cuda:1 supports bf16')


def test_without_flags_or_load_resolve_runtime_reads_the_cpus_own(monkeypatch) -> None:
    """The node and the CLIs pass neither: the CPU's flags and load decide."""
    monkeypatch.setenv(policy.OPENVINO_ENV, '1')
    monkeypatch.setattr(runtime, 'openvino_available', lambda: True)
    monkeypatch.setattr(runtime, 'load_per_core', lambda: 2.0)
    monkeypatch.setattr(precision_mod, 'cpu_flags', lambda: frozenset({'amx_bf16'}))
    backend, choice, why = resolve_runtime('auto', 'auto', CPU)
    assert (backend, choice.name) == ('torch', 'bf16')
    assert why.startswith('auto chose torch: amx CPU, load 2.00 per core (busy)')
    monkeypatch.setattr(precision_mod, 'cpu_flags', lambda: frozenset({'avx2'}))
    monkeypatch.setattr(runtime, 'load_per_core', lambda: 0.0)
    backend, choice, why = resolve_runtime('auto', 'auto', CPU)
    assert (backend, choice.name) == ('openvino', 'fp32')
    assert why.startswith('auto chose openvino: avx2 CPU, load 0.00 per core (free)')


def test_an_fp16_step_computes_in_fp16() -> None:
    """CPU autocast defaults to bf16: fp16 runs only if the step passes its own dtype."""
    a = torch.ones(2, 3)
    with StepPrecision('cpu', 'fp16', 'x').autocast():
        assert (a @ a.T).dtype == torch.float16


def test_an_fp32_cache_reads_back_as_the_same_float32_descriptors() -> None:
    fp32 = StepPrecision('cpu')
    z = torch.tensor([[1.0, -2.5, 3.140625], [0.1, 0.2, 0.3]])
    back = from_storage(to_storage(z, fp32), fp32)
    assert back.dtype == torch.float32 and torch.equal(back, z)


def test_an_explicit_int8_goes_to_openvino_whatever_backend_the_rest_would_use() -> None:
    """int8 is OpenVINO + NNCF only: asked for on torch, the refusal says so (not 'unknown')."""
    with pytest.raises(ConfigError) as err:
        resolve_runtime('int8', 'torch', CPU)
    assert str(err.value) == ('precision int8 runs on the openvino backend, not torch; use '
                              'openvino or auto')


def test_int8_and_auto_plans_read_the_flags_they_are_given(monkeypatch) -> None:
    """Flags passed in (a recorded CPU, a test) decide, not the flags of the CPU running this."""
    monkeypatch.setattr(precision_mod, 'cpu_flags', lambda: frozenset({'avx2'}))
    monkeypatch.setattr(runtime, 'openvino_available', lambda: True)
    monkeypatch.setattr(runtime, 'nncf_available', lambda: True)
    monkeypatch.setenv(policy.OPENVINO_ENV, '1')
    vnni = frozenset({'avx2', 'avx512f', 'avx512_vnni'})
    assert resolve_runtime('int8', 'openvino', CPU, vnni, 0.0) == (
        'openvino', (torch.float32, 'int8 was asked for (CPU reports avx512_vnni; ViT Linear '
                     'layers INT8, the rest fp32)', 'int8'), 'openvino was asked for')
    assert resolve_runtime('int8', 'auto', CPU, vnni, 0.0)[2] == (
        'auto chose openvino: int8 runs there only')
    monkeypatch.setattr(runtime, 'load_per_core', lambda: 5.0)  # the load given wins too
    backend, choice, why = resolve_runtime('fp32', 'auto', CPU, frozenset({'sse4_2'}), 0.0)
    assert (backend, choice.name) == ('torch', 'fp32')  # an old CPU: OpenVINO is for AVX2
    assert why.startswith('auto chose torch: other CPU, load 0.00 per core (free)')


def test_an_int8_plan_says_why_in_the_precision_reason_too(monkeypatch) -> None:
    monkeypatch.setattr(precision_mod, 'cpu_flags', lambda: frozenset({'avx2'}))
    monkeypatch.setattr(runtime, 'openvino_available', lambda: True)
    monkeypatch.setattr(runtime, 'nncf_available', lambda: True)
    monkeypatch.setenv(policy.OPENVINO_ENV, '1')
    monkeypatch.setattr(policy, 'INT8_MEASURED_WINS', frozenset({'avx512_vnni'}))
    vnni = frozenset({'avx2', 'avx512f', 'avx512_vnni'})
    plan = ('avx512_vnni CPU, load 0.00 per core (free): int8 units, INT8 measured faster here '
            'with retrieval kept')
    assert resolve_runtime('auto', 'auto', CPU, vnni, 0.0, calibration=True) == (
        'openvino', (torch.float32, f'auto chose int8: {plan}', 'int8'),
        f'auto chose openvino: {plan}')
