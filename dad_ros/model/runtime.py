"""Inference front end: one `Encoder` per loaded model, with a precision and a backend.

Every caller (embed, eval, the node) hands preprocessed batches to `Encoder.teacher` or
`Encoder.student` and gets float32 unit descriptors on the CPU back, whichever way they
were computed:

* backend `torch`, precision `fp32`: the model itself under inference mode, bit for bit
  what `DadModel.teacher` / `.student` return.
* backend `torch`, `bf16`: a bf16 copy of the ViT's weights (so nothing is re-cast per call,
  as autocast would), the position-embedding table left in fp32, all of SALAD (its heads,
  the optimal transport and the normalisations) in fp32 on the widened ViT outputs: the
  heads are a few percent of the compute and most of bf16's error (see `reduced_copy`).
* backend `torch`, `fp16`: fp16 autocast over the fp32 weights (autocast keeps LayerNorm
  and the residual sums out of fp16's narrow range); the transport outside autocast in fp32.
* backend `openvino`: the heads exported and compiled by OpenVINO for the CPU
  (`openvino_backend.py`), the transport in fp32 torch.
* backend `onnxruntime`: the whole encoder as one ONNX graph (`onnx_export.py`, fp32 or fp16
  weights, the transport in fp32 inside the graph) on onnxruntime's execution providers
  (`onnx_backend.py`).
* backend `auto` on a CPU: `dad_ros.model.policy.auto_cpu_plan`, from the CPU's flags and
  load; torch on a GPU.

On CUDA, batches go through pinned host memory with non-blocking copies; the only wait is
reading the descriptors back.
"""

from __future__ import annotations

import contextlib
import copy
import importlib.util
import logging
import os
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from dad_ros.errors import ConfigError
from dad_ros.model import precision as precision_mod
from dad_ros.model.dad import DadModel
from dad_ros.model.export import KINDS
from dad_ros.model.policy import (
    Plan,
    auto_cpu_plan,
    load_per_core,
    openvino_allowed,
    torch_threads,
)
from dad_ros.model.precision import PrecisionChoice, resolve_precision

if TYPE_CHECKING:
    from dad_ros.model.calibration import CalibrationSource

LOG = logging.getLogger(__name__)
#: Values of every `--backend` flag and `backend` parameter.
BACKENDS = ('torch', 'openvino', 'onnxruntime', 'auto')
Log = Callable[[str], None]


def openvino_available() -> bool:
    """True when the `openvino` package can be imported (the `dad_ros[openvino]` extra)."""
    return importlib.util.find_spec('openvino') is not None


def onnxruntime_available() -> bool:
    """True when onnxruntime and the ONNX exporter's packages import (`dad_ros[onnx]`)."""
    from dad_ros.model.onnx_export import onnx_available

    return importlib.util.find_spec('onnxruntime') is not None and onnx_available()


def resolve_backend(name: str, device: torch.device) -> tuple[str, str]:
    """Torch | openvino | onnxruntime | auto -> (backend, reason), `auto` as on a busy CPU.

    This is the load-blind answer: `auto` is torch. On a 2-core CPU that other processes
    share (docs/model.md, bench/threads.py) torch with the passive OpenMP wait policy lost
    1.08x with one core busy, OpenVINO 1.9x (its TBB threads wait for the thread that lost
    its core). `resolve_runtime` refines `auto` by the CPU's flags and load.

    Raises:
        ConfigError: an unknown name, a backend without its package, or openvino /
            onnxruntime with a model on a GPU.

    """
    if name not in BACKENDS:
        msg = f'backend must be one of {", ".join(BACKENDS)}, got {name!r}'
        raise ConfigError(msg)
    if name == 'torch':
        return 'torch', 'torch was asked for'
    if name == 'auto':
        return 'torch', ('auto chose torch: it keeps its speed on a shared CPU (OpenVINO '
                         'is the explicit alternative)' if device.type == 'cpu'
                         else f'auto chose torch: the device is {device}')
    if name == 'onnxruntime':
        return _onnxruntime_backend(device)
    if device.type != 'cpu':
        msg = f'the openvino backend runs on the CPU, not on {device}; use backend torch'
        raise ConfigError(msg)
    if not openvino_available():
        msg = ("backend openvino needs the openvino package: pip install "
               "'dad_ros[openvino]' (or use backend torch)")
        raise ConfigError(msg)
    return 'openvino', 'openvino was asked for'


def _onnxruntime_backend(device: torch.device) -> tuple[str, str]:
    if device.type != 'cpu':
        msg = (f'the onnxruntime backend exports from a model on the CPU, not on {device} '
               '(its execution providers choose the GPU); use device cpu')
        raise ConfigError(msg)
    if not onnxruntime_available():
        msg = ("backend onnxruntime needs onnx, onnxscript and onnxruntime: pip install "
               "'dad_ros[onnx]' (or use backend torch)")
        raise ConfigError(msg)
    return 'onnxruntime', 'onnxruntime was asked for'


def onnx_precision(name: str) -> PrecisionChoice:
    """fp32 | fp16 | auto (fp32) for the onnxruntime backend: the export's weight format.

    fp16 is meant for GPU providers (TensorRT, CUDA); on the CPU provider onnxruntime
    computes it through casts, so it is allowed (for parity checks) but not fast.

    Raises:
        ConfigError: bf16 or an unknown name.

    """
    if name in ('auto', 'fp32'):
        why = 'fp32 was asked for' if name == 'fp32' else 'auto chose fp32 for onnxruntime'
        return PrecisionChoice(torch.float32, why, 'fp32')
    if name == 'fp16':
        return PrecisionChoice(torch.float16, 'fp16 export was asked for', 'fp16')
    msg = (f'the onnxruntime backend runs fp32 or fp16 exports, not {name!r}; use fp32, fp16 '
           'or auto')
    raise ConfigError(msg)


def resolve_runtime(precision: str, backend: str, device: torch.device,
                    flags: frozenset[str] | None = None, load: float | None = None,
                    calibration: bool = False) -> tuple[str, PrecisionChoice, str]:
    """(backend, precision choice, backend reason) for the flags, with `auto` by policy.

    See `resolve_runtime_plan`, which also returns the plan behind an `auto` choice.
    """
    name, choice, reason, _plan = resolve_runtime_plan(precision, backend, device, flags, load,
                                                       calibration)
    return name, choice, reason


def resolve_runtime_plan(precision: str, backend: str, device: torch.device,
                         flags: frozenset[str] | None = None, load: float | None = None,
                         calibration: bool = False
                         ) -> tuple[str, PrecisionChoice, str, Plan | None]:
    """(backend, precision choice, backend reason, the auto plan taken or None).

    On a CPU `auto` follows `auto_cpu_plan` (CPU flags and load per core, read now unless
    given; INT8 only with NNCF and `calibration` frames at hand); an explicit precision
    keeps the plan's backend only where the plan runs that precision, else torch.

    Raises:
        ConfigError: see `resolve_backend`, `resolve_precision` and `onnx_precision`.

    """
    if precision == 'int8':
        return (*int8_runtime(backend, device, flags), None)
    name, reason = resolve_backend(backend, device)
    if name == 'onnxruntime':
        return name, onnx_precision(precision), reason, None
    choice = resolve_precision(precision, device)
    if backend != 'auto' or device.type != 'cpu':
        return name, choice, reason, None
    flags = precision_mod.cpu_flags() if flags is None else flags
    openvino = openvino_available() and openvino_allowed()
    plan = auto_cpu_plan(flags, load_per_core() if load is None else load, openvino,
                         openvino and calibration and nncf_available())
    if plan.precision == 'int8' and precision == 'auto':
        return 'openvino', PrecisionChoice(torch.float32, f'auto chose int8: {plan.reason}',
                                           'int8'), f'auto chose openvino: {plan.reason}', plan
    if precision == 'auto':  # the plan's flags decide, not the running CPU's (they may differ)
        dtype = torch.bfloat16 if plan.precision == 'bf16' else torch.float32
        choice = PrecisionChoice(dtype, f'auto chose {plan.precision}: {plan.reason}',
                                 plan.precision)
    if plan.precision != choice.name:
        return ('torch', choice, f'auto chose torch: {choice.name} was asked for '
                f'({plan.reason})', None)
    return plan.backend, choice, f'auto chose {plan.backend}: {plan.reason}', plan


def nncf_available() -> bool:
    """True when NNCF can be imported (`dad_ros[int8]`), which INT8 quantisation needs."""
    return importlib.util.find_spec('nncf') is not None


def int8_runtime(backend: str, device: torch.device, flags: frozenset[str] | None = None
                 ) -> tuple[str, PrecisionChoice, str]:
    """(openvino, int8 choice, reason) for an explicit int8: OpenVINO + NNCF on the CPU.

    Runs anywhere OpenVINO does; the reason says whether the CPU has int8 units (without
    them INT8 measured slower than fp32).

    Raises:
        ConfigError: a backend other than openvino / auto, a GPU, or a package missing.

    """
    from dad_ros.model.policy import INT8_CPU_FLAGS, int8_units

    if backend not in ('openvino', 'auto'):
        msg = f'precision int8 runs on the openvino backend, not {backend}; use openvino or auto'
        raise ConfigError(msg)
    name, _ = resolve_backend('openvino', device)
    if not nncf_available():
        msg = "precision int8 needs NNCF: pip install 'dad_ros[int8]' (or use fp32)"
        raise ConfigError(msg)
    flags = precision_mod.cpu_flags() if flags is None else flags
    units = (f'CPU reports {", ".join(f for f in INT8_CPU_FLAGS if f in flags)}'
             if int8_units(flags) else
             f'CPU reports none of {", ".join(INT8_CPU_FLAGS)}: INT8 is emulated and slower '
             'than fp32 here')
    choice = PrecisionChoice(torch.float32, f'int8 was asked for ({units}; ViT Linear layers '
                             'INT8, the rest fp32)', 'int8')
    why = ('openvino was asked for' if backend == 'openvino'
           else 'auto chose openvino: int8 runs there only')
    return name, choice, why


def reduced_copy(model: DadModel, dtype: torch.dtype) -> DadModel:
    """A copy of the model with the ViT in `dtype`; position table and SALAD stay fp32.

    The table is interpolated to the input size (in fp32 anyway) and added once per call,
    so keeping it exact costs nothing. SALAD's heads take the widened ViT outputs: on the
    bundled demo model bf16 heads moved the descriptors to a min cosine of 0.99948 against
    fp32, the bf16 ViT alone to 0.99999 (98 forest frames), for a few percent of a ViT-B's
    FLOPs. Every other weight is read in `dtype` directly.
    """
    low = copy.deepcopy(model)
    table = low.backbone.pos_embed.detach().clone()
    low.to(dtype)
    low.aggregator.float()
    low.backbone.pos_embed = torch.nn.Parameter(table, requires_grad=False)
    low.requires_grad_(False)
    return low.eval()


class TorchRunner:
    """Eager PyTorch at one precision on the model's device."""

    def __init__(self, model: DadModel, dtype: torch.dtype) -> None:
        self.device = model.alpha.device
        self.dtype = dtype
        self.autocast = dtype == torch.float16
        if dtype == torch.float32 or self.autocast:
            self.model = model
        else:
            self.model = reduced_copy(model, dtype)
        self._pinned = self.device.type == 'cuda'

    def _to_device(self, x: Tensor) -> Tensor:
        if x.device == self.device:
            return x
        if self._pinned and x.device.type == 'cpu':
            return x.pin_memory().to(self.device, non_blocking=True)
        return x.to(self.device)

    def __call__(self, kind: str, rgb: Tensor, depth: Tensor | None) -> Tensor:
        """Descriptors [B, D] float32 on the CPU."""
        rgb = self._to_device(rgb)
        depth = self._to_device(depth) if kind == 'student' and depth is not None else None
        model = self.model
        with torch.inference_mode():
            if self.dtype == torch.float32:
                desc = model.teacher(rgb) if depth is None else model.student(rgb, depth)
            else:
                amp = (torch.autocast(self.device.type, dtype=self.dtype) if self.autocast
                       else contextlib.nullcontext())
                with amp:
                    heads = model.head_outputs(rgb, depth)
                desc = model.aggregator.combine(*heads)  # fp32, outside autocast
            return desc.to('cpu', torch.float32)


class Encoder:
    """Teacher and student descriptors from a loaded DadModel, at a precision, on a backend.

    Args:
        model: The loaded model (fp32, eval mode). It is moved to `device` if one is given;
            with bf16 on torch the encoder keeps its own bf16 copy, so the caller can drop
            the fp32 model.
        precision: fp32 | bf16 | fp16 | auto (see `resolve_precision`).
        backend: torch | openvino | onnxruntime | auto (see `resolve_runtime`).
        device: Where torch runs (None: where the model is). openvino needs the CPU.
        num_threads: OpenVINO / onnxruntime threads (0: every usable core for OpenVINO,
            onnxruntime's choice); torch's thread count is process-wide, set by
            `dad_ros.util.threads.apply_thread_policy`.
        cache_dir: Conversion cache of openvino and onnxruntime (default
            $XDG_CACHE_HOME/dad_ros/openvino and .../onnx).
        log: Receives the start-up choices and conversion messages (default: logging).
        openvino_properties: Extra OpenVINO compile properties (e.g. ENABLE_CPU_PINNING).
        providers: onnxruntime execution providers in order, a sequence or one
            comma-separated string (empty: the best installed).
        openvino_graph: heads | whole | int8 (default: the precision's, see
            `dad_ros.model.openvino_graphs.graph_for`), for measuring one against another.
        calibration: INT8 calibration frames (`dad_ros.sim.quantise_frames.ForestCalibration`):
            precision int8 needs them, and `auto` considers INT8 only with them.

    Not thread-safe: one thread owns an encoder.
    """

    def __init__(self, model: DadModel, precision: str = 'auto', backend: str = 'auto',
                 device: str | torch.device | None = None, num_threads: int = 0,
                 cache_dir: str | os.PathLike[str] | None = None,
                 log: Log | None = None,
                 openvino_properties: Mapping[str, object] | None = None,
                 providers: str | Sequence[str] = (),
                 openvino_graph: str | None = None,
                 calibration: CalibrationSource | None = None) -> None:
        self.log = log or LOG.info
        if device is not None:
            from dad_ros.util.device import resolve_device

            target = device if isinstance(device, torch.device) else resolve_device(device)
            model.to(target)
        if model.alpha.dtype != torch.float32:
            msg = f'Encoder takes an fp32 model, got {model.alpha.dtype}'
            raise ConfigError(msg)
        model.eval()
        self.device = model.alpha.device
        self.descriptor_dim = model.descriptor_dim
        self.backend, choice, backend_reason, plan = resolve_runtime_plan(
            precision, backend, self.device, calibration=calibration is not None)
        self.dtype = choice.dtype
        self.precision = choice.name
        self.reasons: tuple[str, ...] = (choice.reason, backend_reason)
        if plan is not None:
            self._apply_threads(plan)
        # Any: TorchRunner, OpenVinoRunner or OnnxRuntimeRunner; only the last two have
        # `prepare`, which is called when `self.backend` names one of them.
        self._runner: Any
        if self.backend == 'openvino':
            from dad_ros.model.openvino_backend import OpenVinoRunner

            self._runner = OpenVinoRunner(model, self.precision, num_threads, cache_dir,
                                          self.log, openvino_properties, openvino_graph,
                                          calibration)
        elif self.backend == 'onnxruntime':
            from dad_ros.model.onnx_backend import OnnxRuntimeRunner

            self._runner = OnnxRuntimeRunner(model, self.precision, num_threads, cache_dir,
                                             self.log, split_providers(providers))
        else:
            self._runner = TorchRunner(model, self.dtype)
        #: Whether descriptors come from the encoder's own copy of the weights (torch bf16):
        #: then the caller's fp32 model can be dropped (336 MiB for ViT-B/14 with SALAD). The
        #: encoder keeps no reference to it.
        self.holds_copy = (isinstance(self._runner, TorchRunner)
                           and self._runner.model is not model)
        self.log(self.describe())

    def _apply_threads(self, plan: Plan) -> None:
        """Give torch the plan's threads (busy AVX2 cores) unless the user chose a count."""
        from dad_ros.util.threads import available_cores

        threads, why = torch_threads(plan, available_cores(), os.environ)
        if threads:
            torch.set_num_threads(threads)
        if why:
            self.reasons = (*self.reasons, why)

    @property
    def tag(self) -> str:
        """Short name of the numerics, e.g. 'openvino-bf16' (for cache keys and tables)."""
        return f'{self.backend}-{self.precision}'

    def describe(self) -> str:
        """One line saying what runs where, and why."""
        return (f'encoder: {self.backend} {self.precision} on {self.device} '
                f'({"; ".join(self.reasons)})')

    def prepare(self, kinds: Sequence[str], image_size: Sequence[int]) -> None:
        """Do the start-up work now (OpenVINO: convert or load, compile) for kinds and size."""
        size = _size(image_size)
        for kind in kinds:
            _check_kind(kind)
            if self.backend in ('openvino', 'onnxruntime'):
                self._runner.prepare(kind, size)

    def teacher(self, rgb: Tensor) -> Tensor:
        """z_t: [B, 3, H, W] normalised RGB -> [B, D] float32 unit descriptors (CPU)."""
        return self._runner('teacher', rgb, None)

    def student(self, rgb: Tensor, depth: Tensor) -> Tensor:
        """z_s: RGB [B, 3, H, W] and scaled depth [B, 1, H, W] -> [B, D] float32 (CPU)."""
        if depth is None:
            msg = 'the student needs a depth batch'
            raise ConfigError(msg)
        return self._runner('student', rgb, depth)

    def __call__(self, rgb: Tensor, depth: Tensor | None = None) -> Tensor:
        """The student when depth is given, else the teacher (like `DadModel.forward`)."""
        return self.teacher(rgb) if depth is None else self.student(rgb, depth)


def split_providers(providers: str | Sequence[str]) -> list[str]:
    """Provider names from a comma-separated string (node parameter, flag) or a sequence."""
    items = providers.split(',') if isinstance(providers, str) else list(providers)
    return [name.strip() for name in items if name.strip()]


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        msg = f'encoder kind must be one of {KINDS}, got {kind!r}'
        raise ConfigError(msg)


def _size(image_size: Sequence[int]) -> tuple[int, int]:
    values = [int(v) for v in image_size]
    if len(values) == 1:
        values *= 2
    if len(values) != 2:
        msg = f'image size takes one or two values, got {list(image_size)}'
        raise ConfigError(msg)
    return values[0], values[1]
