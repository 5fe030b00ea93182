"""The encoder as a graph: `torch.export` of everything before SALAD's optimal transport.

The exported part is the teacher (RGB in) or the student (RGB and depth in), for one input
size and any batch size. It returns SALAD's three head outputs; the optimal transport and
the normalisations (`Salad.combine`) stay in eager float32 PyTorch, so a backend that runs
the graph in bf16 never rounds the transport step.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from dad_ros.errors import ConfigError

if TYPE_CHECKING:
    from dad_ros.model.dad import DadModel

#: What an encoder computes: z_t from RGB, or z_s from RGB and depth.
KINDS = ('teacher', 'student')
#: Largest batch an exported graph accepts (the dynamic dimension needs a bound).
MAX_BATCH = 4096


class HeadsNet(nn.Module):
    """`DadModel.head_outputs` as a module whose inputs match the kind (for export)."""

    def __init__(self, model: DadModel, kind: str) -> None:
        super().__init__()
        if kind not in KINDS:
            msg = f'encoder kind must be one of {KINDS}, got {kind!r}'
            raise ConfigError(msg)
        self.model = model
        self.kind = kind

    def forward(self, rgb: Tensor, depth: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """(local [B, l, n], scores [B, m, n], glob [B, g]) for RGB (and depth)."""
        return self.model.head_outputs(rgb, depth if self.kind == 'student' else None)


def example_inputs(kind: str, size: tuple[int, int], batch: int = 2) -> tuple[Tensor, ...]:
    """Deterministic example inputs of the right shapes (values do not matter to export)."""
    gen = torch.Generator().manual_seed(0)
    rgb = torch.randn(batch, 3, *size, generator=gen)
    if kind == 'teacher':
        return (rgb,)
    return rgb, torch.rand(batch, 1, *size, generator=gen)


def export_heads(model: DadModel, kind: str, size: tuple[int, int]
                 ) -> torch.export.ExportedProgram:
    """torch.export the teacher or student heads of a CPU model for one H x W, dynamic batch.

    Raises:
        ConfigError: an unknown kind or a model that is not on the CPU.

    """
    if model.alpha.device.type != 'cpu':
        msg = f'exporting needs the model on the CPU, it is on {model.alpha.device}'
        raise ConfigError(msg)
    net = HeadsNet(model, kind).eval()
    args = example_inputs(kind, size)
    batch = torch.export.Dim('batch', min=1, max=MAX_BATCH)
    shapes = tuple({0: batch} for _ in args)
    with torch.no_grad():
        return torch.export.export(net, args, dynamic_shapes=shapes)
