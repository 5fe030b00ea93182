"""The whole encoder as one ONNX graph: RGB (and depth) in, the unit descriptor out.

For deployment where torch is not the runtime (onnxruntime here; TensorRT on Jetson-class
GPUs through `trtexec`, docs/model.md): the teacher takes `rgb` [B, 3, H, W], the student
`rgb` and `depth` [B, 1, H, W]; the output `descriptor` [B, D] is float32 and L2-normalised.
The batch is dynamic, H x W fixed at export (the position table is interpolated inside the
graph). Opset 18 so LayerNorm is one LayerNormalization node, which TensorRT computes without
fp16 overflow. The fp16 variant holds fp16 weights and computes the ViT and SALAD's heads in
fp16, but its inputs and output stay float32 and SALAD's optimal transport and normalisations
stay float32 inside the graph: that step is small and the numerically delicate one.
"""

from __future__ import annotations

import contextlib
import copy
import importlib.util
import io
import logging
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from dad_ros.errors import ConfigError
from dad_ros.model.export import KINDS, MAX_BATCH, example_inputs

if TYPE_CHECKING:
    from dad_ros.model.dad import DadModel

#: ONNX opset of every export: >= 17 gives LayerNormalization.
OPSET = 18
#: Weight formats an export can have.
ONNX_PRECISIONS = ('fp32', 'fp16')
INPUT_NAMES = {'teacher': ['rgb'], 'student': ['rgb', 'depth']}
OUTPUT_NAME = 'descriptor'


def onnx_available() -> bool:
    """True when the exporter's packages (onnx, onnxscript) can be imported."""
    return all(importlib.util.find_spec(name) is not None for name in ('onnx', 'onnxscript'))


class DescriptorNet(nn.Module):
    """Teacher or student descriptor, with the network in `dtype` and the transport in fp32.

    Args:
        model: The fp32 model (its aggregator's transport parameters are read in fp32).
        kind: teacher or student.
        dtype: float32, or float16 for a half copy of the network before the transport.

    """

    def __init__(self, model: DadModel, kind: str, dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        if kind not in KINDS:
            msg = f'encoder kind must be one of {KINDS}, got {kind!r}'
            raise ConfigError(msg)
        self.kind = kind
        self.dtype = dtype
        self.net = model if dtype == torch.float32 else copy.deepcopy(model).to(dtype)
        self.combine_model = model

    def forward(self, rgb: Tensor, depth: Tensor | None = None) -> Tensor:
        """[B, D] float32 unit descriptors from float32 inputs."""
        low = None if self.kind == 'teacher' or depth is None else depth.to(self.dtype)
        heads = self.net.head_outputs(rgb.to(self.dtype), low)
        return self.combine_model.aggregator.combine(*(h.float() for h in heads))


def export_onnx(model: DadModel, kind: str, size: tuple[int, int], path: str | Path,
                precision: str = 'fp32') -> Path:
    """Write the teacher or student of a CPU fp32 model as an ONNX file (dynamic batch).

    Raises:
        ConfigError: an unknown kind or precision, a model not on the CPU or not fp32, or
            the exporter's packages missing.

    """
    if precision not in ONNX_PRECISIONS:
        msg = f'ONNX precision must be one of {", ".join(ONNX_PRECISIONS)}, got {precision!r}'
        raise ConfigError(msg)
    if not onnx_available():
        msg = "ONNX export needs the onnx and onnxscript packages: pip install 'dad_ros[onnx]'"
        raise ConfigError(msg)
    if model.alpha.device.type != 'cpu' or model.alpha.dtype != torch.float32:
        msg = (f'ONNX export needs the fp32 model on the CPU, got {model.alpha.dtype} on '
               f'{model.alpha.device}')
        raise ConfigError(msg)
    dtype = torch.float16 if precision == 'fp16' else torch.float32
    net = DescriptorNet(model.eval(), kind, dtype).eval()
    args = example_inputs(kind, size)
    batch = torch.export.Dim('batch', min=1, max=MAX_BATCH)
    with torch.no_grad():
        program = torch.export.export(net, args, dynamic_shapes=tuple({0: batch} for _ in args))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with _quiet_exporter():
        onnx_program = torch.onnx.export(program, args, dynamo=True, opset_version=OPSET,
                                         input_names=INPUT_NAMES[kind],
                                         output_names=[OUTPUT_NAME], external_data=False)
    if onnx_program is None:  # only the legacy exporter returns None
        msg = 'torch.onnx.export returned no program; torch >= 2.6 is needed for ONNX export'
        raise ConfigError(msg)
    onnx_program.save(str(path), external_data=False)
    return path


@contextlib.contextmanager
def _quiet_exporter() -> Iterator[None]:
    """Hide the exporter's progress lines, deprecations and torchvision notes (not errors)."""
    logger = logging.getLogger('torch.onnx')
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter('ignore')
            yield
    finally:
        logger.setLevel(level)
