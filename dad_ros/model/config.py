"""The architecture of one SALAD/DAD encoder as a frozen, serialisable value."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from dad_ros.errors import ModelConfigError

FFN_KINDS = ('mlp', 'swiglu')


def swiglu_hidden(embed_dim: int) -> int:
    """DINOv2's SwiGLU width: 2/3 of 4x the embedding, rounded up to a multiple of 8."""
    return (int(4 * embed_dim * 2 / 3) + 7) // 8 * 8


@dataclass(frozen=True)
class ModelConfig:
    """Shape of a DINOv2 ViT plus SALAD aggregator; everything a checkpoint's tensors imply.

    Attributes:
        embed_dim: Token width D of the ViT.
        depth: Number of transformer blocks.
        num_heads: Attention heads; DINOv2 always uses 64-wide heads, so D // 64 by default.
        mlp_hidden: Hidden width of each block's FFN (4 D for 'mlp', DINOv2's rule for 'swiglu').
        ffn: 'mlp' (GELU, ViT-S/B/L) or 'swiglu' (ViT-g).
        patch_size: Patch (and conv kernel/stride) size in pixels.
        img_size: Image size the position embedding was trained for (grid = img_size / patch).
        num_clusters: SALAD clusters m.
        cluster_dim: SALAD cluster feature width l.
        token_dim: SALAD global-token width g.
        hidden: Hidden width of SALAD's three MLPs (512 in every released model).
        dropout: Dropout inside SALAD's score and cluster MLPs (active in train mode only).
        layerscale_init: LayerScale gamma at construction (checkpoints overwrite it).

    """

    embed_dim: int = 768
    depth: int = 12
    num_heads: int = 0
    mlp_hidden: int = 0
    ffn: str = 'mlp'
    patch_size: int = 14
    img_size: int = 518
    num_clusters: int = 64
    cluster_dim: int = 128
    token_dim: int = 256
    hidden: int = 512
    dropout: float = 0.3
    layerscale_init: float = 1.0

    def __post_init__(self) -> None:
        if self.ffn not in FFN_KINDS:
            msg = f'ffn must be one of {FFN_KINDS}, got {self.ffn!r}'
            raise ModelConfigError(msg)
        if self.num_heads <= 0:
            object.__setattr__(self, 'num_heads', max(1, self.embed_dim // 64))
        if self.mlp_hidden <= 0:
            width = 4 * self.embed_dim if self.ffn == 'mlp' else swiglu_hidden(self.embed_dim)
            object.__setattr__(self, 'mlp_hidden', width)
        for name in ('embed_dim', 'depth', 'patch_size', 'img_size', 'num_clusters',
                     'cluster_dim', 'token_dim', 'hidden'):
            if int(getattr(self, name)) <= 0:
                msg = f'{name} must be positive, got {getattr(self, name)}'
                raise ModelConfigError(msg)
        if self.embed_dim % self.num_heads:
            msg = f'embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}'
            raise ModelConfigError(msg)
        if self.img_size % self.patch_size:
            msg = f'img_size {self.img_size} is not a multiple of patch_size {self.patch_size}'
            raise ModelConfigError(msg)
        if not 0.0 <= self.dropout < 1.0:
            msg = f'dropout must be in [0, 1), got {self.dropout}'
            raise ModelConfigError(msg)

    @property
    def pos_grid(self) -> int:
        """Side of the square patch grid the position embedding holds (37 for DINOv2)."""
        return self.img_size // self.patch_size

    @property
    def head_dim(self) -> int:
        """Width of one attention head."""
        return self.embed_dim // self.num_heads

    @property
    def descriptor_dim(self) -> int:
        """Length of the SALAD descriptor: token_dim + num_clusters * cluster_dim."""
        return self.token_dim + self.num_clusters * self.cluster_dim

    def to_dict(self) -> dict[str, int | float | str]:
        """Plain dict (JSON- and weights_only-safe) for checkpoints and manifests."""
        return asdict(self)

    @classmethod
    # Any: keyword values of the constructor (unknown keys refused here, the values checked by
    # __post_init__), as a stored architecture record holds them.
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Inverse of `to_dict`; unknown keys are refused so typos do not pass silently."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            msg = f'unknown model config keys: {", ".join(unknown)}'
            raise ModelConfigError(msg)
        return cls(**data)
