"""The `auto` policy: one decision per CPU-flag set and load, and how the Encoder applies it."""

from __future__ import annotations

import pytest
import torch

from dad_ros.errors import ConfigError
from dad_ros.model import policy, runtime
from dad_ros.model.policy import (
    BUSY_LOAD_PER_CORE,
    BUSY_THREADS_PER_CORE,
    CPU_KINDS,
    INT8_MEASURED_WINS,
    OPENVINO_ENV,
    auto_cpu_plan,
    cpu_busy,
    cpu_kind,
    int8_units,
    load_per_core,
    openvino_allowed,
    torch_threads,
)
from dad_ros.model.runtime import resolve_runtime

AVX2 = frozenset({'sse4_2', 'fma', 'avx2'})
AVX512 = AVX2 | {'avx512f', 'avx512bw'}
VNNI = AVX512 | {'avx512_vnni'}
AVX512_BF16 = VNNI | {'avx512_bf16'}
AMX = AVX512_BF16 | {'amx_tile', 'amx_bf16', 'amx_int8'}
OLD = frozenset({'sse4_2'})
FREE, BUSY = 0.0, 1.0
CPU = torch.device('cpu')

#: flags -> (kind, plan with free cores and openvino, plan with busy cores and openvino)
TABLE = [
    (AMX, 'amx', ('torch', 'bf16'), ('torch', 'bf16')),
    (AVX512_BF16, 'avx512_bf16', ('torch', 'bf16'), ('torch', 'bf16')),
    (VNNI, 'avx512_vnni', ('torch', 'fp32'), ('torch', 'fp32')),
    (AVX512, 'avx512', ('torch', 'fp32'), ('torch', 'fp32')),
    (AVX2, 'avx2', ('openvino', 'fp32'), ('torch', 'fp32')),
    (OLD, 'other', ('torch', 'fp32'), ('torch', 'fp32')),
]


@pytest.mark.parametrize(('flags', 'kind', 'free', 'busy'), TABLE)
def test_plan_per_cpu_kind_and_load(flags, kind, free, busy) -> None:
    assert cpu_kind(flags) == kind
    got_free = auto_cpu_plan(flags, FREE, openvino=True)
    got_busy = auto_cpu_plan(flags, BUSY, openvino=True)
    assert got_free[:2] == free and got_busy[:2] == busy
    assert got_free.reason.startswith(f'{kind} CPU') and '(free)' in got_free.reason
    assert '(busy)' in got_busy.reason


def test_every_kind_is_in_the_table() -> None:
    assert {kind for _f, kind, _a, _b in TABLE} == set(CPU_KINDS)


@pytest.mark.parametrize('flags', [flags for flags, *_ in TABLE])
def test_without_openvino_the_plan_is_torch(flags) -> None:
    plan = auto_cpu_plan(flags, FREE, openvino=False)
    assert plan.backend == 'torch'
    if cpu_kind(flags) == 'avx2':
        assert "pip install 'dad_ros[openvino]'" in plan.reason


def test_int8_is_never_chosen_while_no_cpu_measured_a_win() -> None:
    """INT8 is not measured to win anywhere yet (slower than fp32 without VNNI)."""
    assert not INT8_MEASURED_WINS
    assert all(auto_cpu_plan(f, load, True, int8=True).precision in ('fp32', 'bf16')
               for f, *_ in TABLE for load in (FREE, BUSY))


#: flags -> whether the CPU has int8 units (AMX-INT8, AVX-512 VNNI).
INT8_UNITS = [(AMX, True), (AVX512_BF16, True), (VNNI, True), (AVX512, False), (AVX2, False),
              (OLD, False), (AVX2 | {'amx_int8'}, True)]


@pytest.mark.parametrize(('flags', 'units'), INT8_UNITS)
def test_int8_only_where_units_and_a_measured_win(monkeypatch, flags, units) -> None:
    kind = cpu_kind(flags)
    assert int8_units(flags) == units
    # Every kind marked as measured: the units alone decide.
    monkeypatch.setattr(policy, 'INT8_MEASURED_WINS', frozenset(CPU_KINDS))
    plan = auto_cpu_plan(flags, FREE, openvino=True, int8=True)
    assert (plan.precision == 'int8') == units
    if units:
        assert plan.backend == 'openvino' and plan.reason.startswith(f'{kind} CPU')
    # Without NNCF or OpenVINO the kind's own row, as without the measurement.
    assert auto_cpu_plan(flags, FREE, True, int8=False) == auto_cpu_plan(flags, FREE, True)
    assert auto_cpu_plan(flags, FREE, False, int8=True).precision != 'int8'
    # Measured elsewhere only: this kind keeps its row.
    others = frozenset(CPU_KINDS) - {kind}
    monkeypatch.setattr(policy, 'INT8_MEASURED_WINS', others)
    assert auto_cpu_plan(flags, BUSY, True, int8=True).precision != 'int8'


def test_avx2_stays_fp32_even_if_int8_were_marked_measured(monkeypatch) -> None:
    monkeypatch.setattr(policy, 'INT8_MEASURED_WINS', frozenset({'avx2'}))
    assert auto_cpu_plan(AVX2, FREE, True, int8=True)[:2] == ('openvino', 'fp32')


def test_resolve_runtime_applies_an_int8_plan(monkeypatch) -> None:
    monkeypatch.setenv(OPENVINO_ENV, '1')
    monkeypatch.setattr(runtime, 'openvino_available', lambda: True)
    monkeypatch.setattr(runtime, 'nncf_available', lambda: True)
    monkeypatch.setattr(runtime.precision_mod, 'cpu_flags', lambda: VNNI)
    monkeypatch.setattr(policy, 'INT8_MEASURED_WINS', frozenset({'avx512_vnni'}))
    backend, choice, reason = resolve_runtime('auto', 'auto', CPU, VNNI, FREE, calibration=True)
    assert (backend, choice.name, choice.dtype) == ('openvino', 'int8', torch.float32)
    assert reason.startswith('auto chose openvino: avx512_vnni CPU')
    # Without calibration frames at hand auto does not quantise.
    assert resolve_runtime('auto', 'auto', CPU, VNNI, FREE)[1].name == 'fp32'
    # An explicit fp32 is kept (on torch: the plan runs int8, not fp32).
    assert resolve_runtime('fp32', 'auto', CPU, VNNI, FREE, calibration=True)[1].name == 'fp32'
    monkeypatch.setattr(runtime, 'nncf_available', lambda: False)
    assert resolve_runtime('auto', 'auto', CPU, VNNI, FREE, calibration=True)[1].name == 'fp32'


def test_busy_threshold() -> None:
    assert not cpu_busy(BUSY_LOAD_PER_CORE - 0.01) and cpu_busy(BUSY_LOAD_PER_CORE)


def test_openvino_can_be_kept_out_of_auto(monkeypatch) -> None:
    monkeypatch.setenv(OPENVINO_ENV, '0')
    assert not openvino_allowed()
    monkeypatch.setattr(runtime, 'openvino_available', lambda: True)
    assert resolve_runtime('auto', 'auto', CPU, AVX2, FREE)[0] == 'torch'
    monkeypatch.setenv(OPENVINO_ENV, '1')
    assert openvino_allowed()
    monkeypatch.setenv(OPENVINO_ENV, 'yes')
    with pytest.raises(ConfigError, match=OPENVINO_ENV):
        openvino_allowed()
    assert load_per_core() >= 0


@pytest.mark.parametrize(('flags', 'kind', 'free', 'busy'), TABLE)
def test_resolve_runtime_applies_the_plan(monkeypatch, flags, kind, free, busy) -> None:
    monkeypatch.setenv(OPENVINO_ENV, '1')
    monkeypatch.setattr(runtime, 'openvino_available', lambda: True)
    monkeypatch.setattr(runtime.precision_mod, 'cpu_flags', lambda: flags)
    for load, (backend, precision) in ((FREE, free), (BUSY, busy)):
        got, choice, reason = resolve_runtime('auto', 'auto', CPU, flags, load)
        assert (got, choice.name) == (backend, precision)
        assert reason.startswith(f'auto chose {backend}: {kind} CPU')


@pytest.mark.parametrize(('flags', 'kind', 'free', 'busy'), TABLE)
def test_given_flags_decide_the_precision_on_any_cpu(monkeypatch, flags, kind, free, busy) -> None:
    """Flags handed in (a plan for another robot's CPU) win over the CPU running the call."""
    monkeypatch.setenv(OPENVINO_ENV, '1')
    monkeypatch.setattr(runtime, 'openvino_available', lambda: True)
    for load, (backend, precision) in ((FREE, free), (BUSY, busy)):
        got, choice, reason = resolve_runtime('auto', 'auto', CPU, flags, load)
        assert (got, choice.name) == (backend, precision), kind
        assert choice.dtype == {'bf16': torch.bfloat16, 'fp32': torch.float32}[precision]
        assert f'{kind} CPU' in choice.reason


def test_an_explicit_precision_keeps_torch_unless_the_plan_runs_it(monkeypatch) -> None:
    monkeypatch.setenv(OPENVINO_ENV, '1')
    monkeypatch.setattr(runtime, 'openvino_available', lambda: True)
    monkeypatch.setattr(runtime.precision_mod, 'cpu_flags', lambda: AVX2)
    assert resolve_runtime('fp32', 'auto', CPU, AVX2, FREE)[0] == 'openvino'
    backend, choice, reason = resolve_runtime('bf16', 'auto', CPU, AVX2, FREE)
    assert (backend, choice.name) == ('torch', 'bf16') and 'bf16 was asked for' in reason
    # An explicit backend is never overridden.
    assert resolve_runtime('auto', 'torch', CPU, AVX2, FREE)[0] == 'torch'


def test_auto_on_a_gpu_is_torch(monkeypatch) -> None:
    monkeypatch.setattr(torch.cuda, 'is_bf16_supported', lambda including_emulation=True: True)
    backend, choice, _ = resolve_runtime('auto', 'auto', torch.device('cuda'), AVX2, FREE)
    assert (backend, choice.name) == ('torch', 'bf16')


def test_only_busy_avx2_cores_get_more_torch_threads_than_cores() -> None:
    passive = {'OMP_WAIT_POLICY': 'PASSIVE'}
    busy = auto_cpu_plan(AVX2, BUSY, openvino=True)
    assert busy.threads_per_core == BUSY_THREADS_PER_CORE > 1
    assert torch_threads(busy, 2, passive)[0] == 2 * BUSY_THREADS_PER_CORE
    for flags, *_ in TABLE:
        for load in (FREE, BUSY):
            plan = auto_cpu_plan(flags, load, openvino=True)
            if (cpu_kind(flags), load) != ('avx2', BUSY):
                assert plan.threads_per_core == 1 and torch_threads(plan, 2, passive) == (0, '')


def test_more_threads_than_cores_need_the_passive_wait_and_no_user_count() -> None:
    busy = auto_cpu_plan(AVX2, BUSY, openvino=True)
    threads, why = torch_threads(busy, 2, {'OMP_WAIT_POLICY': 'ACTIVE'})
    assert threads == 0 and 'PASSIVE' in why
    threads, why = torch_threads(busy, 2, {'OMP_WAIT_POLICY': 'passive', 'OMP_NUM_THREADS': '1'})
    assert threads == 0 and 'OMP_NUM_THREADS=1 kept' in why


def test_the_encoder_gives_torch_the_busy_plans_threads(monkeypatch) -> None:
    from dad_ros.model import build_model
    from dad_ros.model.runtime import Encoder
    from dad_ros.util.threads import available_cores

    monkeypatch.setattr(runtime.precision_mod, 'cpu_flags', lambda: AVX2)
    monkeypatch.setattr(runtime, 'load_per_core', lambda: BUSY)
    monkeypatch.delenv('OMP_NUM_THREADS', raising=False)
    monkeypatch.setenv('OMP_WAIT_POLICY', 'PASSIVE')
    before = torch.get_num_threads()
    try:
        enc = Encoder(build_model('tiny', seed=0), 'auto', 'auto', log=lambda _m: None)
        assert (enc.backend, enc.precision) == ('torch', 'fp32')
        assert torch.get_num_threads() == available_cores() * BUSY_THREADS_PER_CORE
        assert 'per core: busy cores' in enc.describe()
        torch.set_num_threads(before)
        monkeypatch.setattr(runtime, 'load_per_core', lambda: FREE)
        Encoder(build_model('tiny', seed=0), 'auto', 'auto', log=lambda _m: None)
        assert torch.get_num_threads() == before
    finally:
        torch.set_num_threads(before)
