"""What the OpenVINO and onnxruntime backends use of those libraries' objects, as Protocols.

Neither library ships type information (mypy ignores their imports), so their objects would
otherwise cross the backends as `Any`. These Protocols name the few members the backends call;
nothing checks them against the libraries, so they are a record of what is relied on.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Protocol, TypedDict

import numpy as np
from numpy.typing import NDArray


class OvOutput(Protocol):
    """An op's output value (`openvino.Output`): who produced it."""

    def get_node(self) -> OvNode:
        """The op that produced the value."""
        ...


class OvNode(Protocol):
    """An `openvino.Node`: one op of a graph."""

    def get_type_name(self) -> str:
        """The op type, e.g. 'MatMul'."""
        ...

    def get_friendly_name(self) -> str:
        """The name the converter gave the op."""
        ...

    def input_value(self, index: int) -> OvOutput:
        """The value feeding input `index`."""
        ...

    def input_values(self) -> list[OvOutput]:
        """The values feeding every input."""
        ...


class OvModel(Protocol):
    """An `openvino.Model`: a converted or read graph, not yet compiled."""

    @property
    def inputs(self) -> Sequence[object]:
        """The graph's input ports, in order."""
        ...

    def reshape(self, shapes: Mapping[object, object]) -> None:
        """Give each input port (key) a new partial shape (value)."""
        ...

    def get_ops(self) -> list[OvNode]:
        """Every op of the graph (INT8 quantisation picks the ViT's Linear layers from them)."""
        ...


class OvProperty(Protocol):
    """A compiled model's property value (here: an element type)."""

    def get_type_name(self) -> str:
        """OpenVINO's name of the type, e.g. 'f32' or 'bf16'."""
        ...


class OvCompiledModel(Protocol):
    """An `openvino.CompiledModel`."""

    def create_infer_request(self) -> OvInferRequest:
        """A request that runs the compiled graph."""
        ...

    def get_property(self, name: str) -> OvProperty:
        """A property of the compiled graph (e.g. INFERENCE_PRECISION_HINT)."""
        ...


class OvTensor(Protocol):
    """An `openvino.Tensor` an infer request wrote."""

    @property
    def data(self) -> NDArray[np.float32]:
        """The tensor's memory as an array (a view: copy it before the next inference)."""
        ...


class OvInferRequest(Protocol):
    """An `openvino.InferRequest`."""

    def infer(self, inputs: Sequence[NDArray[np.float32]]) -> object:
        """Run the graph on the inputs (in port order); the outputs stay in the request."""
        ...

    def get_output_tensor(self, index: int) -> OvTensor:
        """Output `index` of the last inference."""
        ...

    def get_compiled_model(self) -> OvCompiledModel:
        """The compiled graph this request runs."""
        ...


class _OvEntryBase(TypedDict):
    format: int
    kind: str
    size: list[int]
    graph: str
    weights: str
    openvino: str
    torch: str


class OvEntryMeta(_OvEntryBase, total=False):
    """What an OpenVINO cache entry was converted from; its hash names the entry.

    An INT8 entry also names NNCF's version and its calibration frames.
    """

    nncf: str | None
    calibration: dict[str, int | str] | None


class OrtSessionOptions(Protocol):
    """An `onnxruntime.SessionOptions` (the two settings the backend makes)."""

    graph_optimization_level: object
    intra_op_num_threads: int


class OrtSession(Protocol):
    """An `onnxruntime.InferenceSession`."""

    def run(self, output_names: Sequence[str] | None,
            input_feed: Mapping[str, NDArray[np.float32]]) -> list[NDArray[np.float32]]:
        """The outputs (all when `output_names` is None) for the named inputs."""
        ...
