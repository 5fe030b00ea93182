"""The `auto` choice of backend and precision on a CPU: one pure function of flags and load.

What wins depends on which matrix units the CPU has and on whether other processes share its
cores, so the choice is made from those two facts alone, by a table that measurements filled
(docs/model.md, "Auto policy"; `bench/encoder.py`, `bench/threads.py`):

| CPU kind | idle cores | busy cores |
| --- | --- | --- |
| AMX or AVX-512 BF16 | torch bf16 | torch bf16 |
| AVX-512 VNNI / AVX-512 (no bf16) | torch fp32 | torch fp32 |
| AVX2 | OpenVINO fp32 where installed | torch fp32, 2 threads per core |
| older | torch fp32 | torch fp32 |

bf16 where bf16 units exist (3.9x fp32 on an AMX CPU; there OpenVINO lost 1.9x on a busy core
and torch kept its speed), INT8 nowhere yet (slower than fp32 without VNNI, not measured
with it), fp32 otherwise, through OpenVINO on AVX2 (1.05x, 1.46x and 0.91x torch fp32 in
three runs on oversubscribed cores, geometric mean 1.12x; 1.5x in issue 25's quieter probe).
INT8 (NNCF, the ViT's Linear layers) is chosen only on a CPU with int8 units (`amx_int8`,
`avx512_vnni`) whose kind is in `INT8_MEASURED_WINS`, i.e. where bench/encoder.py measured it
faster than that kind's row with retrieval kept; on AVX2 it ran slower than fp32 (1347 ms
against 826 ms in issue 25's probe), and no CPU with int8 units was measured yet, so the set
is empty. The load decides one row: on busy AVX2 cores torch fp32 with twice as many threads as
cores (passive wait) lost the least (1.31x with one busy process of two cores, against 1.79x
for OpenVINO fp32; bench/threads.py), because the scheduler shares cores between runnable
threads. The load is read once, when the encoder starts. `$DAD_ROS_AUTO_OPENVINO=0` keeps
`auto` off OpenVINO (its first conversion of ViT-B took 17 s to 56 s here; the test suite
sets it).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import NamedTuple

from dad_ros.errors import ConfigError

#: CPU kinds, fastest matrix units first.
CPU_KINDS = ('amx', 'avx512_bf16', 'avx512_vnni', 'avx512', 'avx2', 'other')
#: Load per core (1-minute load average / usable cores) from which cores count as busy:
#: with one of two cores taken by another process the average is about 0.5 per core.
BUSY_LOAD_PER_CORE = 0.5
#: Environment variable: 0 keeps `auto` off OpenVINO (explicit `backend: openvino` still works).
OPENVINO_ENV = 'DAD_ROS_AUTO_OPENVINO'
#: CPU flags of int8 matrix units: AMX tiles, AVX-512 VNNI dot products.
INT8_CPU_FLAGS = ('amx_int8', 'avx512_vnni', 'avx512vnni')
#: CPU kinds where INT8 measured faster than the kind's other row, retrieval kept (none yet:
#: add a kind only with a bench/encoder.py table from such a CPU in docs/model.md).
INT8_MEASURED_WINS: frozenset[str] = frozenset()


#: torch threads per usable core where other processes hold cores of an AVX2 CPU: the
#: scheduler shares the cores between runnable threads, so 4 encoder threads against one busy
#: process get about 4/5 of 2 cores where 2 get 2/3 (bench/threads.py, docs/model.md).
BUSY_THREADS_PER_CORE = 2


class Plan(NamedTuple):
    """What `auto` runs: backend, precision, why (for the start-up log), threads per core.

    More than one torch thread per usable core only under the passive wait (`torch_threads`).
    """

    backend: str
    precision: str
    reason: str
    threads_per_core: int = 1


def cpu_kind(flags: frozenset[str]) -> str:
    """The CPU kind of a flag set (Linux /proc/cpuinfo names), see `CPU_KINDS`."""
    if 'amx_bf16' in flags:
        return 'amx'
    if 'avx512_bf16' in flags:
        return 'avx512_bf16'
    if 'avx512_vnni' in flags or 'avx512vnni' in flags:
        return 'avx512_vnni'
    if 'avx512f' in flags:
        return 'avx512'
    if 'avx2' in flags:
        return 'avx2'
    return 'other'


def int8_units(flags: frozenset[str]) -> bool:
    """Whether the CPU multiplies int8 natively (`INT8_CPU_FLAGS`); AVX2 emulates it."""
    return any(flag in flags for flag in INT8_CPU_FLAGS)


def cpu_busy(load_per_core: float) -> bool:
    """Whether other processes hold the cores (see `BUSY_LOAD_PER_CORE`)."""
    return load_per_core >= BUSY_LOAD_PER_CORE


def openvino_allowed() -> bool:
    """False when $DAD_ROS_AUTO_OPENVINO is 0 (a launcher or test suite opting out).

    Raises:
        ConfigError: a value other than 0 or 1.

    """
    value = os.environ.get(OPENVINO_ENV, '1').strip() or '1'
    if value not in ('0', '1'):
        msg = f'{OPENVINO_ENV} must be 0 or 1, got {value!r}'
        raise ConfigError(msg)
    return value == '1'


def load_per_core() -> float:
    """The 1-minute load average over the cores this process may use (0 where unknown)."""
    try:
        load = os.getloadavg()[0]
    except OSError:
        return 0.0
    cores = len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else os.cpu_count()
    return load / max(1, cores or 1)


def auto_cpu_plan(flags: frozenset[str], load: float, openvino: bool,
                  int8: bool = False) -> Plan:
    """Backend and precision for `auto` on a CPU with `flags`, `load` per core.

    Args:
        flags: CPU feature flags (`dad_ros.model.precision.cpu_flags`).
        load: Load per core when the encoder starts (`load_per_core`).
        openvino: Whether auto may use OpenVINO (installed, `openvino_allowed`).
        int8: Whether NNCF is installed (INT8 also needs `openvino`).

    Returns:
        The plan, its reason naming the CPU kind and the load that decided it.

    """
    kind = cpu_kind(flags)
    busy = cpu_busy(load)
    where = f'{kind} CPU, load {load:.2f} per core ({"busy" if busy else "free"})'
    if openvino and int8 and int8_units(flags) and kind in INT8_MEASURED_WINS:
        return Plan('openvino', 'int8', f'{where}: int8 units, INT8 measured faster here '
                    'with retrieval kept')
    if kind in ('amx', 'avx512_bf16'):
        return Plan('torch', 'bf16', f'{where}: bf16 units, torch keeps its speed under load')
    if kind == 'avx2' and busy:
        return Plan('torch', 'fp32', f'{where}: torch fp32 with {BUSY_THREADS_PER_CORE} '
                    'threads per core keeps the most of shared cores on AVX2',
                    BUSY_THREADS_PER_CORE)
    if kind == 'avx2' and openvino:
        return Plan('openvino', 'fp32', f'{where}: OpenVINO fp32 is the fastest fp32 path '
                    'measured on AVX2')
    if kind == 'avx2':
        return Plan('torch', 'fp32', f"{where}: no bf16 units; OpenVINO (faster here) is "
                    f"not installed or {OPENVINO_ENV}=0: pip install 'dad_ros[openvino]'")
    return Plan('torch', 'fp32', f'{where}: no bf16 units, fp32 (INT8 is not measured to win '
                'here)')


def torch_threads(plan: Plan, cores: int, environ: Mapping[str, str]) -> tuple[int, str]:
    """Torch's thread count for `plan` (0: keep the thread policy's) and why.

    More threads than cores only help under the passive OpenMP wait (spinning threads would
    fight over the cores) and never override a count the user set (OMP_NUM_THREADS, which
    `apply_thread_policy` sets for an explicit count).
    """
    if plan.backend != 'torch' or plan.threads_per_core <= 1:
        return 0, ''
    if environ.get('OMP_NUM_THREADS'):
        given = environ['OMP_NUM_THREADS']
        return 0, f'OMP_NUM_THREADS={given} kept over {plan.threads_per_core} threads per core'
    if environ.get('OMP_WAIT_POLICY', '').upper() != 'PASSIVE':
        return 0, 'one thread per core: more need OMP_WAIT_POLICY=PASSIVE'
    threads = cores * plan.threads_per_core
    return threads, f'{threads} torch threads ({plan.threads_per_core} per core: busy cores)'
