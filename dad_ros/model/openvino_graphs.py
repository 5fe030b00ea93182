"""Which graph OpenVINO compiles: the ViT + SALAD heads, the whole encoder, or its INT8 form.

* `heads`: everything before SALAD's optimal transport (`export.export_heads`); the transport
  and normalisations run in fp32 torch afterwards. Used for bf16 and fp16, whose inference
  precision would otherwise round the transport too.
* `whole`: the whole encoder (ViT, SALAD's heads, transport and normalisations; for the
  student F_d and alpha too) as one graph, descriptor out, so nothing runs in torch per frame.
  The fp32 path: the transport is computed in fp32 either way.
* `int8`: the `whole` graph after NNCF post-training quantisation of the ViT blocks' Linear
  layers (`quantize.py`), everything else (patch and depth embedding, attention, SALAD)
  left in fp32.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from dad_ros.errors import ConfigError
from dad_ros.model.backend_types import OvModel
from dad_ros.model.export import MAX_BATCH, example_inputs, export_heads

if TYPE_CHECKING:
    from dad_ros.model.calibration import CalibrationSource
    from dad_ros.model.dad import DadModel

#: Graph forms, see the module docstring.
GRAPHS = ('heads', 'whole', 'int8')


def graph_for(precision: str) -> str:
    """The graph a precision compiles: int8 its own, fp32 the whole encoder, else the heads."""
    if precision == 'int8':
        return 'int8'
    return 'whole' if precision == 'fp32' else 'heads'


def export_descriptor(model: DadModel, kind: str, size: tuple[int, int]
                      ) -> torch.export.ExportedProgram:
    """torch.export the whole fp32 encoder (descriptor out) for one H x W, dynamic batch."""
    from dad_ros.model.onnx_export import DescriptorNet

    if model.alpha.device.type != 'cpu':
        msg = f'exporting needs the model on the CPU, it is on {model.alpha.device}'
        raise ConfigError(msg)
    net = DescriptorNet(model.eval(), kind).eval()
    args = example_inputs(kind, size)
    batch = torch.export.Dim('batch', min=1, max=MAX_BATCH)
    with torch.no_grad():
        return torch.export.export(net, args, dynamic_shapes=tuple({0: batch} for _ in args))


def convert_graph(model: DadModel, kind: str, size: tuple[int, int], graph: str,
                  calibration: CalibrationSource | None = None) -> OvModel:
    """The openvino.Model of one graph form, inputs [?, C, H, W].

    Raises:
        ConfigError: an unknown graph form, or int8 without NNCF or calibration frames.

    """
    import openvino as ov

    if graph not in GRAPHS:
        msg = f'openvino graph must be one of {GRAPHS}, got {graph!r}'
        raise ConfigError(msg)
    program = (export_heads(model, kind, size) if graph == 'heads'
               else export_descriptor(model, kind, size))
    ov_model: OvModel = ov.convert_model(program)
    shapes: dict[object, object] = {
        inp: ov.PartialShape([-1, 3 if i == 0 else 1, *size])
        for i, inp in enumerate(ov_model.inputs)}
    ov_model.reshape(shapes)
    if graph == 'int8':
        from dad_ros.model.quantize import block_linear_nodes, quantize_int8

        if calibration is None:
            msg = 'the int8 graph needs calibration frames (a CalibrationSource)'
            raise ConfigError(msg)
        return quantize_int8(ov_model, model, kind, size, calibration,
                             block_linear_nodes(program))
    return ov_model
