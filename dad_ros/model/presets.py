"""Named architectures (a registry dict) and the model factory."""

from __future__ import annotations

import torch

from dad_ros.errors import ModelConfigError
from dad_ros.model.config import ModelConfig
from dad_ros.model.dad import DadModel, assemble

#: Official backbones with the released SALAD head (64 x 128 + 256 = 8448-d), the two smaller
#: released heads on ViT-B, and tiny random models for tests (they run at 126x126 on a CPU).
PRESETS: dict[str, ModelConfig] = {
    'vits14': ModelConfig(embed_dim=384, depth=12),
    'vitb14': ModelConfig(embed_dim=768, depth=12),
    'vitl14': ModelConfig(embed_dim=1024, depth=24),
    'vitg14': ModelConfig(embed_dim=1536, depth=40, ffn='swiglu'),
    'vitb14-2048-64': ModelConfig(num_clusters=32, cluster_dim=64, token_dim=64),
    'vitb14-512-32': ModelConfig(num_clusters=16, cluster_dim=32, token_dim=32),
    'tiny': ModelConfig(embed_dim=128, depth=2, num_clusters=8, cluster_dim=16, token_dim=32,
                        hidden=64),
    'tiny-swiglu': ModelConfig(embed_dim=128, depth=2, ffn='swiglu', num_clusters=8,
                               cluster_dim=16, token_dim=32, hidden=64),
}


def resolve_config(preset_or_config: str | ModelConfig) -> ModelConfig:
    """Return a ModelConfig for a preset name or config; unknown names list valid ones."""
    if isinstance(preset_or_config, ModelConfig):
        return preset_or_config
    try:
        return PRESETS[preset_or_config]
    except KeyError:
        msg = f'unknown model preset {preset_or_config!r}; choose one of {", ".join(PRESETS)}'
        raise ModelConfigError(msg) from None


def build_model(preset_or_config: str | ModelConfig, seed: int | None = None,
                depth_init: str = 'rgb_sum') -> DadModel:
    """Build a randomly initialised model, in eval mode (SALAD's dropout off).

    Builds on torch's current default device, so `with torch.device('meta'):` gives a
    weightless model for shape checks. A seed makes the random weights reproducible without
    touching the global RNG.

    Args:
        preset_or_config: A `PRESETS` name or a ModelConfig.
        seed: Seed of the random initialisation (None: global RNG).
        depth_init: F_d initialisation, see `make_depth_embed`.

    Returns:
        The model; `base_fingerprint` is set unless it lives on the meta device.

    """
    config = resolve_config(preset_or_config)
    if seed is None:
        model = assemble(config, depth_init)
    else:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = assemble(config, depth_init)
    model.eval()
    if model.alpha.device.type != 'meta':
        from dad_ros.model.checkpoint import fingerprint

        model.base_fingerprint = fingerprint(model)
    return model
