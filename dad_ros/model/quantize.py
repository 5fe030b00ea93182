"""INT8 post-training quantisation of the frozen ViT's Linear layers (NNCF over OpenVINO).

Only the Linear layers inside the ViT blocks (qkv, proj, fc1, fc2; SwiGLU's too) get INT8
weights and activations: they are most of a ViT's FLOPs. The patch and depth embeddings,
attention itself, LayerNorm and all of SALAD (heads, transport, normalisations) stay fp32:
SALAD's heads held most of bf16's error (docs/model.md) and F_d is what DAD trains. Which
nodes are the block Linears is read from torch.export's module stack, not guessed from
names, so the choice holds for any architecture preset. NNCF (`nncf`, the `dad_ros[int8]`
extra) is imported only here. Calibration frames come from a `CalibrationSource`.
"""

from __future__ import annotations

import importlib.util
import logging
import re
from collections.abc import Iterable
from typing import TYPE_CHECKING

import numpy as np
import torch

from dad_ros.errors import ConfigError

if TYPE_CHECKING:
    from dad_ros.model.backend_types import OvModel, OvNode
    from dad_ros.model.calibration import CalibrationSource
    from dad_ros.model.dad import DadModel

#: Module paths (as torch.export records them) whose Linear layers are quantised.
BLOCK_LINEAR = re.compile(r'(^|\.)backbone\.blocks\.\d+\.')
#: OpenVINO op types NNCF would quantise by default; every one not chosen is ignored.
QUANTISABLE_TYPES = ('MatMul', 'Convolution', 'ScaledDotProductAttention', 'Add', 'Multiply',
                     'GroupConvolution', 'ConvolutionBackpropData', 'MVN')


def nncf_available() -> bool:
    """True when NNCF can be imported (the `dad_ros[int8]` extra)."""
    return importlib.util.find_spec('nncf') is not None


def nncf_version() -> str:
    """NNCF's version (part of an INT8 cache key)."""
    import nncf

    return str(nncf.__version__)


def block_linear_nodes(program: torch.export.ExportedProgram) -> list[str]:
    """FX names of the aten.linear nodes inside the ViT blocks of an exported encoder."""
    names = []
    for node in program.graph.nodes:
        if node.op != 'call_function' or node.target is not torch.ops.aten.linear.default:
            continue
        stack = node.meta.get('nn_module_stack') or {}
        paths = [str(path) for path, _cls in stack.values()]
        if paths and BLOCK_LINEAR.search(paths[-1]):
            names.append(node.name)
    return names


def ignored_ops(ov_model: OvModel, keep: Iterable[str]) -> list[str]:
    """Friendly names of every quantisable op except the MatMuls of the `keep` FX nodes.

    OpenVINO names the MatMul of FX node `linear_3` 'linear_3/aten.linear.default/MatMul'.
    """
    prefixes = tuple(f'{name}/' for name in keep)
    ignored = []
    for op in ov_model.get_ops():
        kind, name = op.get_type_name(), op.get_friendly_name()
        if kind in QUANTISABLE_TYPES and not (kind == 'MatMul' and name.startswith(prefixes)):
            ignored.append(name)
    return ignored


def quantize_int8(ov_model: OvModel, model: DadModel, kind: str, size: tuple[int, int],
                  source: CalibrationSource, keep: Iterable[str]) -> OvModel:
    """The INT8 form of a whole-encoder graph, calibrated on `source`'s frames.

    Args:
        ov_model: The fp32 whole-encoder openvino.Model (`openvino_graphs.convert_graph`).
        model: The model it came from (its preprocessing limits: clusters, patch size).
        kind: teacher or student (the student also gets the depth frames).
        size: Network input (H, W) the frames are preprocessed to.
        source: The calibration frames (`dad_ros.sim.quantise_frames.ForestCalibration`).
        keep: FX names of the Linear nodes to quantise (`block_linear_nodes`).

    Raises:
        ConfigError: NNCF is not installed, or no Linear node was chosen.

    """
    if not nncf_available():
        msg = "INT8 needs NNCF: pip install 'dad_ros[int8]' (or use precision fp32)"
        raise ConfigError(msg)
    import nncf

    from dad_ros.model.calibration import calibration_batches
    from dad_ros.model.preprocess import Preprocessor

    keep = list(keep)
    if not keep:
        msg = 'no ViT block Linear layer found to quantise'
        raise ConfigError(msg)
    pre = Preprocessor(image_size=size, patch_size=model.config.patch_size,
                       num_clusters=model.config.num_clusters)
    items = [[np.ascontiguousarray(rgb.numpy())] + ([np.ascontiguousarray(depth.numpy())]
                                                      if kind == 'student' else [])
             for rgb, depth in calibration_batches(source, pre)]
    scope = nncf.IgnoredScope(names=ignored_ops(ov_model, keep), validate=False)
    logger = logging.getLogger('nncf')
    level = logger.level
    logger.setLevel(logging.ERROR)  # NNCF logs every op it leaves out
    try:
        return nncf.quantize(ov_model, nncf.Dataset(items), subset_size=len(items),
                             model_type=nncf.ModelType.TRANSFORMER, ignored_scope=scope,
                             preset=nncf.QuantizationPreset.PERFORMANCE)
    finally:
        logger.setLevel(level)


def quantised_ops(ov_model: OvModel) -> list[str]:
    """Friendly names of the ops fed by a FakeQuantize (what runs in INT8), for checks."""
    names = []
    for op in ov_model.get_ops():
        if op.get_type_name() == 'FakeQuantize':
            continue
        if any(_through_converts(value.get_node()).get_type_name() == 'FakeQuantize'
               for value in op.input_values()):
            names.append(op.get_friendly_name())
    return names


def _through_converts(node: OvNode) -> OvNode:
    """The producer of a value, looking through weight Convert ops (compressed constants)."""
    while node.get_type_name() == 'Convert':
        node = node.input_value(0).get_node()
    return node
