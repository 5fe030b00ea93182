"""Which number format the encoder computes in: fp32, bf16, fp16, or `auto` for the device.

bf16 halves the bytes each weight moves and runs on the bf16 matrix units of recent CPUs
(AVX-512 BF16, AMX) and GPUs at several times the fp32 rate, with descriptors within about
1e-5 cosine of fp32 (docs/model.md has the measured figures). fp16 is offered only where the
device has fast fp16 matrix instructions (CUDA GPUs, CPUs with AMX-FP16): elsewhere it is
slower than fp32 (measured 0.8x on a CPU with AVX-512 FP16 but no AMX-FP16), so asking for it
there is refused instead of quietly running slow.
"""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

from dad_ros.errors import ConfigError

if TYPE_CHECKING:
    import torch

LOG = logging.getLogger(__name__)

#: Values of every `--precision` flag and `precision` parameter.
PRECISIONS = ('fp32', 'bf16', 'fp16', 'auto')
#: CPU flags (Linux /proc/cpuinfo names) that make bf16 matrix products fast.
BF16_CPU_FLAGS = ('amx_bf16', 'avx512_bf16')
#: CPU flags that make fp16 matrix products fast (AVX-512 FP16 alone is not enough).
FP16_CPU_FLAGS = ('amx_fp16',)
CPUINFO = Path('/proc/cpuinfo')


class PrecisionChoice(NamedTuple):
    """A resolved precision: its torch dtype, short name and why it was chosen."""

    dtype: torch.dtype
    reason: str
    name: str


def cpu_flags(path: Path = CPUINFO) -> frozenset[str]:
    """The CPU feature flags the kernel reports, or torch's view when /proc is unavailable.

    torch's checks (`torch.cpu._is_*_supported`) are private API, so they are the fallback
    for systems without /proc/cpuinfo, not the first source.
    """
    try:
        text = path.read_text(errors='replace')
    except OSError:
        return _torch_cpu_flags()
    for line in text.splitlines():
        key, _, value = line.partition(':')
        if key.strip() in ('flags', 'Features'):
            return frozenset(value.split())
    return _torch_cpu_flags()


def _torch_cpu_flags() -> frozenset[str]:
    import torch

    probes = {'avx512_bf16': '_is_avx512_bf16_supported', 'amx_bf16': '_is_amx_tile_supported',
              'amx_fp16': '_is_amx_fp16_supported'}
    found = set()
    for flag, name in probes.items():
        probe = getattr(torch.cpu, name, None)
        if probe is not None and probe():
            found.add(flag)
    return frozenset(found)


def cpu_fast_dtype(kind: str, flags: frozenset[str] | None = None) -> tuple[bool, str]:
    """Whether this CPU multiplies `kind` ('bf16' or 'fp16') matrices natively, and why."""
    flags = cpu_flags() if flags is None else flags
    wanted = BF16_CPU_FLAGS if kind == 'bf16' else FP16_CPU_FLAGS
    have = [f for f in wanted if f in flags]
    if have:
        return True, f'CPU reports {" and ".join(have)}'
    return False, f'CPU reports none of {", ".join(wanted)}'


def cuda_fast_dtype(kind: str, device: torch.device) -> tuple[bool, str]:
    """Whether a CUDA device computes `kind` natively (bf16 needs compute capability 8.0+)."""
    import torch

    if kind == 'fp16':
        return True, f'CUDA device {device} has fp16 tensor cores or units'
    if torch.cuda.is_bf16_supported(including_emulation=False):
        return True, f'CUDA device {device} supports bf16'
    return False, f'CUDA device {device} has no native bf16 (compute capability < 8.0)'


def _dtype(name: str) -> torch.dtype:
    import torch

    return {'fp32': torch.float32, 'bf16': torch.bfloat16, 'fp16': torch.float16}[name]


def resolve_precision(name: str, device: torch.device | str) -> PrecisionChoice:
    """Map fp32 | bf16 | fp16 | auto to a dtype for `device`, with the reason (also logged).

    `auto` is bf16 where the device has bf16 matrix units (CPU: AVX-512 BF16 or AMX; CUDA:
    compute capability 8.0 or newer) and fp32 elsewhere. An explicit bf16 is honoured on
    any device (it is emulated, slowly, without the units); fp16 is refused where the device
    lacks fast fp16 (see the module docstring).

    Raises:
        ConfigError: an unknown name, or fp16 on a device without fast fp16.

    """
    import torch

    if name not in PRECISIONS:
        msg = f'precision must be one of {", ".join(PRECISIONS)}, got {name!r}'
        raise ConfigError(msg)
    device = torch.device(device)
    probe = cuda_fast_dtype if device.type == 'cuda' else (
        lambda kind, _dev: cpu_fast_dtype(kind))
    if name == 'fp32':
        choice = PrecisionChoice(torch.float32, 'fp32 was asked for', 'fp32')
    elif name == 'fp16':
        fast, why = probe('fp16', device)
        if not fast:
            msg = (f'precision fp16 needs fast fp16 matrix units ({why}); use bf16, fp32 or '
                   'auto')
            raise ConfigError(msg)
        choice = PrecisionChoice(torch.float16, f'fp16 was asked for ({why})', 'fp16')
    elif name == 'bf16':
        fast, why = probe('bf16', device)
        note = why if fast else f'{why}: bf16 is emulated and slower than fp32 here'
        choice = PrecisionChoice(torch.bfloat16, f'bf16 was asked for ({note})', 'bf16')
    else:
        fast, why = probe('bf16', device)
        if fast:
            choice = PrecisionChoice(torch.bfloat16, f'auto chose bf16: {why}', 'bf16')
        else:
            choice = PrecisionChoice(torch.float32, f'auto chose fp32: {why}', 'fp32')
    LOG.info('precision %s on %s: %s', choice.name, device, choice.reason)
    return choice


def dtype_name(dtype: torch.dtype) -> str:
    """fp32 / bf16 / fp16 for a torch dtype (the names the flags use)."""
    for name in ('fp32', 'bf16', 'fp16'):
        if _dtype(name) == dtype:
            return name
    msg = f'no precision name for {dtype}'
    raise ConfigError(msg)


def without_autocast(device_type: str) -> contextlib.AbstractContextManager[object]:
    """Leave autocast for a block that must compute in its inputs' dtype (no-op outside it).

    SALAD's transport and normalisations use it, so a training step under bf16 autocast keeps
    them in float32 as the encoder does. Entered only while autocast is on: traced and
    exported graphs hold no autocast region.
    """
    import torch

    if torch.is_autocast_enabled(device_type):
        return torch.autocast(device_type, enabled=False)
    return contextlib.nullcontext()
