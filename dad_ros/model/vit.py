"""A DINOv2-compatible vision transformer (no registers), parameter for parameter.

Names, key order and token order follow torch.hub's `dinov2_vit*14` models, so their state
dicts (and the `backbone.model.*` part of SALAD checkpoints) load with strict key checking.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from dad_ros.errors import ModelConfigError
from dad_ros.model.config import ModelConfig
from dad_ros.model.layers import LN_EPS, Block, PatchEmbed

#: DINOv2's `interpolate_offset`: the scale factor is (grid + 0.1) / M, not grid / M.
INTERPOLATE_OFFSET = 0.1


def graph_capture() -> bool:
    """True while torch.jit.trace, torch.export or torch.compile is recording the forward.

    Then sizes are symbolic (tracing even turns them into tensors) and parameters are fake
    tensors without storage, so the code takes plain integers from the config and skips the
    position-embedding cache (its check reads `data_ptr()`).
    """
    return bool(torch.jit.is_tracing() or torch.compiler.is_compiling())


def static_hw(x: Tensor) -> tuple[int, int]:
    """The spatial size of [..., H, W] as Python ints, also while tracing.

    `torch.jit.trace` hands out sizes as tensors; an exported graph is built for one input
    size (only the batch stays dynamic), so baking H and W in as constants is intended and
    the tracer's warning about it is silenced here only.
    """
    if not torch.jit.is_tracing():
        return int(x.shape[-2]), int(x.shape[-1])
    with warnings.catch_warnings():
        warnings.simplefilter('ignore', torch.jit.TracerWarning)
        return int(x.shape[-2]), int(x.shape[-1])


def interpolate_pos_embed(pos_embed: Tensor, h0: int, w0: int, square_native: bool,
                          side: int | None = None) -> Tensor:
    """Resample a [1, 1 + M*M, D] position embedding to an h0 x w0 patch grid as DINOv2 does.

    DINOv2 passes a *scale factor* ((h0 + 0.1) / M, (w0 + 0.1) / M) to a bicubic
    `F.interpolate` (align_corners False, no antialias) in float32. The coordinate mapping
    then uses that factor, which differs from asking for `size=(h0, w0)`; SALAD's weights were
    trained through this exact path, so it is reproduced rather than "fixed".

    Args:
        pos_embed: [1, 1 + M*M, D], CLS slot first.
        h0: Target grid rows (image height / patch).
        w0: Target grid columns (image width / patch).
        square_native: True when the image is square and h0 * w0 == M * M; then the
            embedding is returned unchanged, as DINOv2 does.
        side: M, when the caller knows it (the model passes its config's grid, so nothing
            is derived from a traced shape); else read from pos_embed's shape.

    Returns:
        [1, 1 + h0*w0, D] in pos_embed's dtype.

    """
    if side is None:
        n_native = int(pos_embed.shape[1]) - 1
        side = math.isqrt(n_native)
        if side * side != n_native:
            msg = f'position embedding has {n_native} patch slots, not a square grid'
            raise ModelConfigError(msg)
    if square_native and h0 * w0 == side * side:
        return pos_embed
    dim = pos_embed.shape[-1]
    pe = pos_embed.float()
    grid = pe[:, 1:].reshape(1, side, side, dim).permute(0, 3, 1, 2)
    scale = ((h0 + INTERPOLATE_OFFSET) / side, (w0 + INTERPOLATE_OFFSET) / side)
    grid = F.interpolate(grid, scale_factor=scale, mode='bicubic', align_corners=False,
                         antialias=False)
    if not graph_capture() and grid.shape[-2:] != (h0, w0):
        msg = f'position-embedding interpolation gave {tuple(grid.shape[-2:])}, not {(h0, w0)}'
        raise ModelConfigError(msg)
    grid = grid.permute(0, 2, 3, 1).reshape(1, h0 * w0, dim)
    return torch.cat([pe[:, :1], grid], dim=1).to(pos_embed.dtype)


class DinoVisionTransformer(nn.Module):
    """DINOv2 ViT with one CLS token; returns the normalised patch map and CLS token."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        dim = config.embed_dim
        self.config = config
        self.patch_size = config.patch_size
        # Parameter creation order fixes the state-dict order: cls, pos, mask, then modules.
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + config.pos_grid**2, dim))
        self.mask_token = nn.Parameter(torch.zeros(1, dim))
        self.patch_embed = PatchEmbed(3, dim, config.patch_size)
        self.blocks = nn.ModuleList(
            Block(dim, config.num_heads, config.mlp_hidden, config.ffn, config.layerscale_init)
            for _ in range(config.depth)
        )
        self.norm = nn.LayerNorm(dim, eps=LN_EPS)
        self._pe_cache: dict[tuple[object, ...], tuple[int, int, Tensor]] = {}
        #: Recompute each block in the backward pass instead of keeping its activations
        #: (training memory for time); only while autograd records, no effect on the outputs.
        self.grad_checkpointing = False
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """DINOv2's initialisation (only matters for random models; checkpoints overwrite it)."""
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        nn.init.zeros_(self.mask_token)
        for module in self.blocks.modules():
            if isinstance(module, nn.Linear):
                nn.init.trunc_normal_(module.weight, std=0.02)
                nn.init.zeros_(module.bias)
        self._pe_cache.clear()

    def grid_size(self, height: int, width: int) -> tuple[int, int]:
        """Patch grid of an input size; refuses sizes that are not patch multiples."""
        p = self.patch_size
        if height % p or width % p or height <= 0 or width <= 0:
            msg = f'input size {height}x{width} is not a positive multiple of the patch size {p}'
            raise ModelConfigError(msg)
        return height // p, width // p

    def position_embedding(self, height: int, width: int) -> Tensor:
        """[1, 1 + n, D] embedding for an input size, cached while the parameter is unchanged.

        The cache is bypassed whenever autograd could need the graph (grad enabled and
        pos_embed trainable), so training a position embedding stays correct, and while a
        graph is being captured (trace, export, compile), so the interpolation is recorded.
        """
        h0, w0 = self.grid_size(height, width)
        pe = self.pos_embed
        native = height == width
        side = self.config.pos_grid
        if graph_capture() or (torch.is_grad_enabled() and pe.requires_grad):
            return interpolate_pos_embed(pe, h0, w0, native, side)
        # Inference tensors must not leak into autograd graphs: they get their own entry.
        key = (h0, w0, native, pe.device, pe.dtype, torch.is_inference_mode_enabled())
        stamp = (pe._version, pe.data_ptr())
        hit = self._pe_cache.get(key)
        if hit is not None and hit[:2] == stamp:
            return hit[2]
        with torch.no_grad():
            value = interpolate_pos_embed(pe, h0, w0, native, side)
        self._pe_cache[key] = (*stamp, value)
        return value

    def prepare_tokens(self, x: Tensor, extra_patch_tokens: Tensor | None = None) -> Tensor:
        """Patch-embed, optionally add extra patch tokens, prepend CLS, add position embedding.

        Args:
            x: [B, 3, H, W] normalised RGB.
            extra_patch_tokens: Optional [B, n, D] added to the patch tokens before the CLS
                token and position embedding (DAD's scaled depth tokens).

        Returns:
            [B, 1 + n, D].

        """
        if x.dim() != 4 or (not torch.jit.is_tracing() and x.shape[1] != 3):
            msg = f'expected RGB input [B, 3, H, W], got {tuple(x.shape)}'
            raise ModelConfigError(msg)
        height, width = static_hw(x)
        pos = self.position_embedding(height, width)
        tokens = self.patch_embed(x)
        if extra_patch_tokens is not None:
            tokens = tokens + extra_patch_tokens
        cls = self.cls_token.expand(tokens.shape[0], -1, -1)
        return torch.cat([cls, tokens], dim=1) + pos.to(tokens.dtype)

    def forward_tokens(self, tokens: Tensor) -> Tensor:
        """Run the blocks and final norm over prepared tokens [B, 1 + n, D] -> [B, 1 + n, D]."""
        recompute = self.grad_checkpointing and torch.is_grad_enabled()
        for block in self.blocks:
            if recompute:
                tokens = checkpoint(block, tokens, use_reentrant=False)
            else:
                tokens = block(tokens)
        return self.norm(tokens)

    def intermediate_layers(self, x: Tensor, indices: Sequence[int]) -> list[Tensor]:
        """Patch tokens after the given blocks, each through the shared final norm.

        This is DINOv2's `get_intermediate_layers(x, indices, norm=True)` without the class
        token, the feature set Depth Anything V2's DPT head reads. Blocks after the last
        index are not run: nothing taken depends on them.

        Args:
            x: [B, 3, H, W] normalised RGB, H and W multiples of the patch size.
            indices: 0-based block indices, in the order the features are returned.

        Returns:
            One [B, (H/p)*(W/p), D] tensor per index, patch tokens in row-major order.

        """
        bad = [i for i in indices if not 0 <= i < len(self.blocks)]
        if bad or not indices:
            msg = f'block indices {list(indices)} are not within 0..{len(self.blocks) - 1}'
            raise ModelConfigError(msg)
        tokens = self.prepare_tokens(x)
        taken: dict[int, Tensor] = {}
        for i, block in enumerate(self.blocks[:max(indices) + 1]):
            tokens = block(tokens)
            if i in indices:
                taken[i] = tokens
        return [self.norm(taken[i])[:, 1:] for i in indices]

    def forward(self, x: Tensor, extra_patch_tokens: Tensor | None = None
                ) -> tuple[Tensor, Tensor]:
        """Encode an image into SALAD's inputs.

        Args:
            x: [B, 3, H, W] normalised RGB, H and W multiples of the patch size.
            extra_patch_tokens: Optional [B, n, D] (see `prepare_tokens`).

        Returns:
            (features [B, D, H/p, W/p], cls [B, D]), both after the final LayerNorm.

        """
        h0, w0 = self.grid_size(*static_hw(x))
        out = self.forward_tokens(self.prepare_tokens(x, extra_patch_tokens))
        cls = out[:, 0]
        feats = out[:, 1:].reshape(out.shape[0], h0, w0, -1).permute(0, 3, 1, 2)
        return feats, cls
