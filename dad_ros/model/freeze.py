"""Which parameters train in each mode, set with requires_grad_ only.

Never `no_grad`/`detach`: DAD's depth tokens enter before block 0, so the gradient must flow
back through every frozen block to reach F_d.
"""

from __future__ import annotations

from torch import nn

from dad_ros.errors import ConfigError
from dad_ros.model.dad import DadModel

MODES = ('dad', 'rgb-finetune', 'salad', 'none')


def set_trainable(model: DadModel, mode: str, num_blocks: int = 2) -> list[str]:
    """Freeze everything, then unfreeze the parameters `mode` trains.

    Args:
        model: The model to change in place.
        mode: 'dad' (depth_embed + alpha), 'rgb-finetune' (backbone.patch_embed),
            'salad' (last `num_blocks` ViT blocks + aggregator; final norm frozen, as
            WildCross trains SALAD) or 'none'.
        num_blocks: Trainable blocks in 'salad' mode.

    Returns:
        Names of the trainable parameters.

    """
    if mode not in MODES:
        msg = f'training mode must be one of {MODES}, got {mode!r}'
        raise ConfigError(msg)
    model.requires_grad_(False)
    parts: list[nn.Module | nn.Parameter] = []
    if mode == 'dad':
        parts = [model.depth_embed, model.alpha]
    elif mode == 'rgb-finetune':
        parts = [model.backbone.patch_embed]
    elif mode == 'salad':
        depth = len(model.backbone.blocks)
        if not 0 < num_blocks <= depth:
            msg = f'num_blocks must be in 1..{depth}, got {num_blocks}'
            raise ConfigError(msg)
        parts = [*model.backbone.blocks[depth - num_blocks:], model.aggregator]
    for part in parts:
        part.requires_grad_(True)
    return [name for name, p in model.named_parameters() if p.requires_grad]


def trainable_report(model: nn.Module) -> str:
    """One line: trainable / total parameter counts."""
    total = sum(p.numel() for p in model.parameters())
    train = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return f'{train:,} of {total:,} parameters trainable'
