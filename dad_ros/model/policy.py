"""The `auto` choice of backend and precision on a CPU: one pure function of flags and load.

What wins depends on which matrix units the CPU has and on whether other processes share its
cores, so the choice is made from those two facts alone, by a table that measurements filled
(docs/model.md, "Auto policy"; `bench/encoder.py`, `bench/threads.py`):

| CPU kind | idle cores | busy cores |
| --- | --- | --- |
| AMX or AVX-512 BF16 | torch bf16 | torch bf16 |
| AVX-512 VNNI / AVX-512 (no bf16) | torch fp32 | torch fp32 |
| AVX2 | OpenVINO fp32 (tuned) where installed | torch fp32 |
| older | torch fp32 | torch fp32 |

bf16 where bf16 units exist (3.9x fp32 on an AMX CPU), INT8 nowhere yet (it was slower than
fp32 without VNNI and is not measured with it), fp32 otherwise, through OpenVINO on AVX2 only
while the cores are free: OpenVINO's TBB threads lose several times their speed when a core
is taken, torch with the passive wait policy does not.
"""

from __future__ import annotations

import os
from typing import NamedTuple

from dad_ros.errors import ConfigError

#: CPU kinds, fastest matrix units first.
CPU_KINDS = ('amx', 'avx512_bf16', 'avx512_vnni', 'avx512', 'avx2', 'other')
#: Load per core (1-minute load average / usable cores) from which cores count as busy:
#: with one of two cores taken by another process the average is about 0.5 per core.
BUSY_LOAD_PER_CORE = 0.5
#: Environment variable that overrides the measured load per core.
LOAD_ENV = 'DAD_ROS_CPU_LOAD'


class Plan(NamedTuple):
    """What `auto` runs: backend, precision name, and why (for the start-up log)."""

    backend: str
    precision: str
    reason: str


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


def cpu_busy(load_per_core: float) -> bool:
    """Whether other processes hold the cores (see `BUSY_LOAD_PER_CORE`)."""
    return load_per_core >= BUSY_LOAD_PER_CORE


def load_per_core() -> float:
    """Load per core: $DAD_ROS_CPU_LOAD if set, else the 1-minute load average / cores.

    The variable lets a launcher state what it knows (the rest of a robot's stack starts
    with the node, after the average was read) and keeps test suites on one path.

    Raises:
        ConfigError: a DAD_ROS_CPU_LOAD that is not a number >= 0.

    """
    given = os.environ.get(LOAD_ENV, '').strip()
    if given:
        try:
            value = float(given)
        except ValueError:
            value = -1.0
        if not value >= 0:
            msg = f'{LOAD_ENV} must be a load per core >= 0 (e.g. 0 or 1), got {given!r}'
            raise ConfigError(msg)
        return value
    try:
        load = os.getloadavg()[0]
    except OSError:
        return 0.0
    cores = len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else os.cpu_count()
    return load / max(1, cores or 1)


def auto_cpu_plan(flags: frozenset[str], load: float, openvino: bool) -> Plan:
    """Backend and precision for `auto` on a CPU with `flags`, `load` per core.

    Args:
        flags: CPU feature flags (`dad_ros.model.precision.cpu_flags`).
        load: Load per core when the encoder starts (`load_per_core`).
        openvino: Whether the openvino package is importable.

    Returns:
        The plan, its reason naming the CPU kind and the load that decided it.

    """
    kind = cpu_kind(flags)
    busy = cpu_busy(load)
    where = f'{kind} CPU, load {load:.2f} per core ({"busy" if busy else "free"})'
    if kind in ('amx', 'avx512_bf16'):
        return Plan('torch', 'bf16', f'{where}: bf16 units, torch keeps its speed under load')
    if kind == 'avx2' and openvino and not busy:
        return Plan('openvino', 'fp32', f'{where}: OpenVINO fp32 is the fastest fp32 path '
                    'measured on AVX2')
    if kind == 'avx2' and not busy:
        return Plan('torch', 'fp32', f"{where}: no bf16 units; OpenVINO (faster here) is "
                    "not installed: pip install 'dad_ros[openvino]'")
    if kind == 'avx2':
        return Plan('torch', 'fp32', f'{where}: no bf16 units, torch keeps its speed on busy '
                    'cores')
    return Plan('torch', 'fp32', f'{where}: no bf16 units, fp32 (INT8 is not measured to win '
                'here)')
