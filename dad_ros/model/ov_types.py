"""The parts of OpenVINO's objects this package uses, as Protocols (OpenVINO ships no types)."""

from __future__ import annotations

from typing import Protocol


class OvOutput(Protocol):
    """An op's output value (openvino.Output): who produced it."""

    def get_node(self) -> OvNode:
        """The op that produced the value."""


class OvNode(Protocol):
    """The part of an openvino.Node used here."""

    def get_type_name(self) -> str:
        """The op type, e.g. 'MatMul'."""

    def get_friendly_name(self) -> str:
        """The name the converter gave the op."""

    def input_value(self, index: int) -> OvOutput:
        """The value feeding input `index`."""

    def input_values(self) -> list[OvOutput]:
        """The values feeding every input."""


class OvModel(Protocol):
    """The part of openvino.Model used here (OpenVINO ships no type information)."""

    @property
    def inputs(self) -> list[object]:
        """The model's input ports."""

    def reshape(self, shapes: dict[object, object]) -> None:
        """Set the input shapes."""

    def get_ops(self) -> list[OvNode]:
        """Every op of the graph."""
