"""onnxruntime backend: the exported encoder (one ONNX graph per kind and size), cached.

onnxruntime (the `dad_ros[onnx]` extra) is imported only here, and this module only by
`Encoder` when the onnxruntime backend is chosen. Execution providers are passed through:
by default the best that the installed onnxruntime offers (TensorRT, then CUDA, then the
CPU). An export is kept under a name derived from the weights (hashed in full, like the
OpenVINO cache), kind, size, precision and torch version, so other weights never find a
stale graph; the file is written to a temporary name and renamed.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import secrets
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from dad_ros.errors import ConfigError
from dad_ros.model.onnx_export import INPUT_NAMES, export_onnx
from dad_ros.model.openvino_backend import weights_key

if TYPE_CHECKING:
    from dad_ros.model.backend_types import OrtSession, OrtSessionOptions
    from dad_ros.model.dad import DadModel

LOG = logging.getLogger(__name__)
#: Bump when the exported graph changes: old entries are then ignored.
CACHE_FORMAT = 1
#: Providers tried in this order when none are named.
PREFERRED_PROVIDERS = ('TensorrtExecutionProvider', 'CUDAExecutionProvider',
                       'CPUExecutionProvider')
Log = Callable[[str], None]


def default_cache_dir() -> Path:
    """$XDG_CACHE_HOME/dad_ros/onnx, else ~/.cache/dad_ros/onnx."""
    root = os.environ.get('XDG_CACHE_HOME') or str(Path.home() / '.cache')
    return Path(root) / 'dad_ros' / 'onnx'


def choose_providers(requested: Sequence[str], available: Sequence[str]) -> list[str]:
    """The providers a session gets: the requested ones (all must exist), else the best.

    Raises:
        ConfigError: a requested provider that this onnxruntime build lacks.

    """
    if requested:
        missing = [p for p in requested if p not in available]
        if missing:
            msg = (f'onnxruntime has no {", ".join(missing)} (available: '
                   f'{", ".join(available)})')
            raise ConfigError(msg)
        return list(requested)
    return [p for p in PREFERRED_PROVIDERS if p in available] or list(available)


def entry_path(model: DadModel, kind: str, size: tuple[int, int], precision: str,
               cache_dir: Path) -> Path:
    """Where the export for (weights, kind, size, precision, torch) is kept."""
    meta = {'format': CACHE_FORMAT, 'kind': kind, 'size': list(size), 'precision': precision,
            'weights': weights_key(model, kind), 'torch': torch.__version__}
    digest = hashlib.sha256(json.dumps(meta, sort_keys=True).encode()).hexdigest()[:24]
    return cache_dir / f'{kind}-{size[0]}x{size[1]}-{precision}-{digest}.onnx'


def load_or_export(model: DadModel, kind: str, size: tuple[int, int], precision: str,
                   cache_dir: Path, log: Log) -> tuple[Path, bool]:
    """The ONNX file for the model: from the cache, else exported and renamed into place."""
    path = entry_path(model, kind, size, precision, cache_dir)
    if path.is_file():
        return path, True
    start = time.perf_counter()
    tmp = path.with_name(f'.{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp')
    try:
        export_onnx(model, kind, size, tmp, precision)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    log(f'onnxruntime: exported the {kind} ({precision}) for {size[0]}x{size[1]} in '
        f'{time.perf_counter() - start:.1f} s -> {path}')
    return path, False


class OnnxRuntimeRunner:
    """One onnxruntime session per (kind, size), descriptors straight from the graph.

    Args:
        model: The fp32 CPU model (kept: new sizes are exported from it on demand).
        precision: fp32 or fp16 (the export's weight format).
        num_threads: Intra-op threads of the CPU provider; 0 lets onnxruntime choose.
        cache_dir: Where exports are kept (default `default_cache_dir()`).
        log: Receives one line per export.
        providers: Execution providers in order (empty: `choose_providers`' default).
        provider_options: Options per provider, in the same order (e.g. trt_fp16_enable).

    """

    def __init__(self, model: DadModel, precision: str, num_threads: int = 0,
                 cache_dir: str | os.PathLike[str] | None = None, log: Log | None = None,
                 providers: Sequence[str] = (),
                 provider_options: Sequence[Mapping[str, object]] | None = None) -> None:
        import onnxruntime as ort

        if model.alpha.device.type != 'cpu':
            msg = (f'the onnxruntime backend exports from a CPU model, the model is on '
                   f'{model.alpha.device}; load it with device cpu')
            raise ConfigError(msg)
        self.model = model
        self.precision = precision
        self.num_threads = num_threads
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self.log = log or LOG.info
        self.providers = choose_providers(providers, ort.get_available_providers())
        self.provider_options = list(provider_options) if provider_options else None
        self._sessions: dict[tuple[str, int, int], OrtSession] = {}
        self.entries: dict[tuple[str, int, int], tuple[Path, bool]] = {}

    def session_options(self) -> OrtSessionOptions:
        """Sessions use every graph optimisation and the configured thread count."""
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if self.num_threads > 0:
            options.intra_op_num_threads = self.num_threads
        return options

    def prepare(self, kind: str, size: tuple[int, int]) -> OrtSession:
        """Load or export the graph for kind and size, then open its session (idempotent)."""
        import onnxruntime as ort

        key = (kind, int(size[0]), int(size[1]))
        session = self._sessions.get(key)
        if session is None:
            self.cache_dir.mkdir(parents=True, exist_ok=True)
            path, cached = load_or_export(self.model, kind, (key[1], key[2]), self.precision,
                                          self.cache_dir, self.log)
            session = ort.InferenceSession(str(path), self.session_options(),
                                           providers=self.providers,
                                           provider_options=self.provider_options)
            self._sessions[key] = session
            self.entries[key] = (path, cached)
        return session

    def __call__(self, kind: str, rgb: Tensor, depth: Tensor | None) -> Tensor:
        """Descriptors [B, D] float32 on the CPU."""
        session = self.prepare(kind, (rgb.shape[-2], rgb.shape[-1]))
        feeds = {'rgb': _host(rgb)}
        if kind == 'student' and depth is not None:
            feeds['depth'] = _host(depth)
        names = INPUT_NAMES[kind]
        (desc,) = session.run(None, {name: feeds[name] for name in names})
        return torch.from_numpy(np.asarray(desc, dtype=np.float32))


def _host(x: Tensor) -> NDArray[np.float32]:
    """A C-contiguous float32 numpy array of a tensor for onnxruntime."""
    return np.ascontiguousarray(x.detach().to('cpu', torch.float32).numpy())
