"""OpenVINO backend: the exported encoder heads compiled for the CPU, conversions cached.

OpenVINO (the `dad_ros[openvino]` extra) is imported only here, and this module only by
`Encoder` when the openvino backend is chosen, so the core runs without it. A conversion is
an IR file pair kept in a cache folder under a name derived from everything the graph
depends on: the weights (hashed in full, see `weights_key`), the kind (teacher/student),
the input size and the OpenVINO and torch versions. Different weights or another size never
find a stale graph; a damaged entry is converted again. Which graph is compiled (the heads,
the whole encoder or its INT8 form) follows the precision, see `openvino_graphs.py`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import secrets
import shutil
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from dad_ros.errors import ConfigError
from dad_ros.model.openvino_graphs import convert_graph, graph_for

if TYPE_CHECKING:
    from dad_ros.model.backend_types import OvEntryMeta, OvInferRequest, OvModel
    from dad_ros.model.calibration import CalibrationSource
    from dad_ros.model.dad import DadModel

LOG = logging.getLogger(__name__)
#: Bump when the exported graph or the cache layout changes: old entries are then ignored.
CACHE_FORMAT = 2
#: OpenVINO's names for the precisions (INFERENCE_PRECISION_HINT). INT8 graphs compute the
#: layers left unquantised (attention, norms, SALAD) in f32.
OV_PRECISION = {'fp32': 'f32', 'bf16': 'bf16', 'fp16': 'f16', 'int8': 'f32'}
#: Precision names of OpenVINO's element types (what a compiled graph reports).
OV_NAMES = {'f32': 'fp32', 'bf16': 'bf16', 'f16': 'fp16'}
XML, BIN, META = 'model.xml', 'model.bin', 'meta.json'
Log = Callable[[str], None]


def default_cache_dir() -> Path:
    """$XDG_CACHE_HOME/dad_ros/openvino, else ~/.cache/dad_ros/openvino."""
    root = os.environ.get('XDG_CACHE_HOME') or str(Path.home() / '.cache')
    return Path(root) / 'dad_ros' / 'openvino'


def weights_key(model: DadModel, kind: str) -> str:
    """sha256 over every tensor the kind's graph reads (name, dtype, shape, bytes).

    The whole state is hashed, not only `base_fingerprint`: an RGB fine-tune replaces the
    patch embedding yet keeps naming the original base, and a graph must never outlive the
    weights it was built from. The teacher leaves out F_d and alpha (it never reads them),
    so a new DAD checkpoint does not re-convert the teacher.
    """
    from dad_ros.model.checkpoint import fingerprint

    state = model.state_dict()
    if kind == 'teacher':
        state = {k: v for k, v in state.items()
                 if not k.startswith('depth_embed.') and k != 'alpha'}
    return fingerprint(state)


def entry_meta(model: DadModel, kind: str, size: tuple[int, int], graph: str = 'heads',
               calibration: CalibrationSource | None = None) -> OvEntryMeta:
    """Everything a conversion depends on; its hash names the cache entry.

    An INT8 entry also names NNCF's version and its calibration frames.
    """
    import openvino

    meta: OvEntryMeta = {
        'format': CACHE_FORMAT, 'kind': kind, 'size': list(size), 'graph': graph,
        'weights': weights_key(model, kind), 'openvino': openvino.__version__,
        'torch': torch.__version__}
    if graph == 'int8':
        from dad_ros.model.quantize import nncf_available, nncf_version

        meta['nncf'] = nncf_version() if nncf_available() else None
        meta['calibration'] = calibration.meta() if calibration is not None else None
    return meta


def entry_name(meta: OvEntryMeta) -> str:
    """Folder name of a cache entry: kind, size and a hash of the whole meta."""
    digest = hashlib.sha256(json.dumps(meta, sort_keys=True).encode()).hexdigest()[:24]
    h, w = meta['size']
    graph = meta.get('graph', 'heads')
    return f'{meta["kind"]}-{h}x{w}-{graph}-{digest}'


def _entry_valid(folder: Path, meta: OvEntryMeta) -> bool:
    try:
        stored = json.loads((folder / META).read_text())
    except (OSError, ValueError):
        return False
    return bool(stored == meta and (folder / XML).is_file() and (folder / BIN).is_file())


def _store(ov_model: OvModel, folder: Path, meta: OvEntryMeta) -> None:
    """Write an entry into a temporary sibling folder, then rename it into place.

    A reader sees no folder or a complete one. If another process stored the same entry
    first, its copy is kept and ours dropped (they are identical by construction).
    """
    import openvino as ov

    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = folder.with_name(f'.{folder.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp')
    try:
        tmp.mkdir()
        # Full-precision weights: compressing them to fp16 would cost fp32 inference accuracy.
        ov.save_model(ov_model, tmp / XML, compress_to_fp16=False)
        (tmp / META).write_text(json.dumps(meta, sort_keys=True, indent=1))
        if folder.exists():  # a damaged entry (the valid case never gets here)
            shutil.rmtree(folder, ignore_errors=True)
        try:
            os.replace(tmp, folder)
        except OSError:
            if not folder.is_dir():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def load_or_convert(model: DadModel, kind: str, size: tuple[int, int], cache_dir: Path,
                    log: Log, graph: str = 'heads',
                    calibration: CalibrationSource | None = None
                    ) -> tuple[OvModel, Path, bool]:
    """The openvino.Model for (weights, kind, size, graph): from the cache, else made and stored.

    Returns:
        (model, entry folder, whether it came from the cache).

    """
    import openvino as ov

    meta = entry_meta(model, kind, size, graph, calibration)
    folder = cache_dir / entry_name(meta)
    if _entry_valid(folder, meta):
        try:
            return ov.Core().read_model(folder / XML), folder, True
        except RuntimeError as err:
            log(f'openvino cache entry {folder} is unreadable ({str(err).splitlines()[0]}); '
                'converting again')
    start = time.perf_counter()
    ov_model = convert_graph(model, kind, size, graph, calibration)
    try:
        _store(ov_model, folder, meta)
    except OSError as err:
        log(f'cannot store the openvino conversion in {cache_dir} ({err}); it will be '
            'converted again next start')
    log(f'openvino: converted the {kind} ({graph} graph) for {size[0]}x{size[1]} in '
        f'{time.perf_counter() - start:.1f} s -> {folder}')
    return ov_model, folder, False


class OpenVinoRunner:
    """Compiled teacher/student graphs per input size; the heads graph's transport in torch.

    Args:
        model: The fp32 CPU model (kept: new sizes are converted from it on demand, and its
            aggregator runs the float32 `combine` after a heads graph).
        precision: fp32, bf16, fp16 (OpenVINO's inference precision hint) or int8 (the
            NNCF-quantised graph, the rest in f32).
        num_threads: OpenVINO inference threads; 0: every core of the affinity mask.
        cache_dir: Where conversions are kept (default `default_cache_dir()`).
        log: Receives one line per conversion or cache problem.
        properties: Extra compile_model properties (they override the defaults).
        graph: heads, whole or int8 (default `graph_for(precision)`: the whole encoder for
            fp32, its INT8 form for int8, the heads for bf16 / fp16).
        calibration: The INT8 calibration frames (needed for int8, e.g.
            `dad_ros.sim.quantise_frames.ForestCalibration()`).

    """

    def __init__(self, model: DadModel, precision: str, num_threads: int = 0,
                 cache_dir: str | os.PathLike[str] | None = None, log: Log | None = None,
                 properties: Mapping[str, object] | None = None, graph: str | None = None,
                 calibration: CalibrationSource | None = None) -> None:
        import openvino as ov

        if model.alpha.device.type != 'cpu':
            msg = f'the openvino backend runs on the CPU, the model is on {model.alpha.device}'
            raise ConfigError(msg)
        if model.alpha.dtype != torch.float32:
            msg = f'the openvino backend converts an fp32 model, got {model.alpha.dtype}'
            raise ConfigError(msg)
        self.model = model
        self.precision = precision
        self.graph = graph or graph_for(precision)
        if (self.graph == 'int8') != (precision == 'int8'):
            msg = f'the int8 graph runs precision int8 only, got {precision} with {self.graph}'
            raise ConfigError(msg)
        if self.graph == 'int8' and calibration is None:
            msg = ('precision int8 needs calibration frames: pass calibration='
                   'dad_ros.sim.quantise_frames.ForestCalibration() (or another source)')
            raise ConfigError(msg)
        self.calibration = calibration
        self.num_threads = num_threads
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self.log = log or LOG.info
        self.properties = dict(properties or {})
        self._core = ov.Core()
        self._compiled: dict[tuple[str, int, int], OvInferRequest] = {}
        self.entries: dict[tuple[str, int, int], tuple[Path, bool]] = {}

    def compile_config(self) -> dict[str, object]:
        """Properties passed to compile_model: precision, latency, one stream, unpinned threads.

        One stream on every core the process may use, counted as torch's thread policy
        counts them, so both runtimes size themselves alike. On a 2-core AVX2 CPU with the
        cores 5x oversubscribed it was 1.05x / 1.09x / 0.86x OpenVINO's own thread choice in
        three runs (docs/model.md): no measurable difference at that load; issue 25's
        quieter probe with these settings ran 1.5x its default. Threads are not pinned: a
        thread pinned to the core another process holds waits there while the other core
        idles (quiet AVX2 EPYC, one busy process: 1191 against 1325 ms, equal when quiet;
        bench/threads.py, docs/model.md). `properties` override these.
        """
        threads = self.num_threads if self.num_threads > 0 else usable_cores()
        config: dict[str, object] = {'INFERENCE_PRECISION_HINT': OV_PRECISION[self.precision],
                                  'PERFORMANCE_HINT': 'LATENCY', 'NUM_STREAMS': '1',
                                  'INFERENCE_NUM_THREADS': str(threads),
                                  'ENABLE_CPU_PINNING': 'NO'}
        return {**config, **self.properties}

    def prepare(self, kind: str, size: tuple[int, int]) -> OvInferRequest:
        """Load or convert, then compile, the graph for kind and size (idempotent)."""
        key = (kind, int(size[0]), int(size[1]))
        request = self._compiled.get(key)
        if request is None:
            ov_model, folder, cached = load_or_convert(self.model, kind, (key[1], key[2]),
                                                       self.cache_dir, self.log, self.graph,
                                                       self.calibration)
            compiled = self._core.compile_model(ov_model, 'CPU', self.compile_config())
            request = compiled.create_infer_request()
            self._compiled[key] = request
            self.entries[key] = (folder, cached)
            ran = self.runtime_precision(kind, (key[1], key[2]))
            # The CPU plugin falls back silently: say so.
            if ran != OV_NAMES[OV_PRECISION[self.precision]]:
                self.log(f'openvino: {self.precision} was asked for, the CPU plugin compiled '
                         f'the {kind} for {key[1]}x{key[2]} as {ran} (no {self.precision} '
                         f'units on this CPU)')
        return request

    def runtime_precision(self, kind: str, size: tuple[int, int]) -> str:
        """The precision the compiled graph runs in (fp32, bf16 or fp16), as OpenVINO reports.

        Not always the hint: on a CPU without bf16 (or fp16) units the plugin compiles fp32.
        """
        compiled = self.prepare(kind, size).get_compiled_model()
        ran = compiled.get_property('INFERENCE_PRECISION_HINT').get_type_name()
        return OV_NAMES.get(ran, ran)

    def __call__(self, kind: str, rgb: Tensor, depth: Tensor | None) -> Tensor:
        """Descriptors [B, D] float32 on the CPU."""
        request = self.prepare(kind, (rgb.shape[-2], rgb.shape[-1]))
        inputs = [_host(rgb)] + ([_host(depth)] if kind == 'student' and depth is not None
                                 else [])
        request.infer(inputs)
        if self.graph != 'heads':  # the descriptor itself
            return torch.from_numpy(np.array(request.get_output_tensor(0).data, copy=True))
        outs = [torch.from_numpy(np.array(request.get_output_tensor(i).data, copy=True))
                for i in range(3)]
        with torch.inference_mode():
            return self.model.aggregator.combine(*outs)


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask), as the torch thread policy counts."""
    if hasattr(os, 'sched_getaffinity'):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def _host(x: Tensor) -> NDArray[np.float32]:
    """A C-contiguous float32 numpy view (or copy) of a CPU tensor for OpenVINO."""
    return np.ascontiguousarray(x.detach().to('cpu', torch.float32).numpy())
