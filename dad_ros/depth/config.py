"""Depth Anything V2 architectures: the ViT, the DPT head widths and the blocks it reads.

The released encoders use the values of the authors' `model_configs` (run.py, app.py,
metric_depth/*.py) and `intermediate_layer_idx` (dpt.py). Nothing here is stored in a
checkpoint file: `dad_ros.depth.checkpoint` infers every field from the tensor shapes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from dad_ros.errors import ModelConfigError
from dad_ros.model.config import ModelConfig
from dad_ros.util.jsontypes import JsonObject

#: The authors' defaults: the Hypersim (indoor) and Virtual KITTI (outdoor) metric models.
MAX_DEPTH_HYPERSIM = 20.0
MAX_DEPTH_VKITTI = 80.0
#: Channels of the first output convolution's result; hard-coded in the authors' DPTHead.
HEAD_FEATURES_2 = 32
#: The intermediate blocks each released depth takes (`intermediate_layer_idx`, 0-based).
OFFICIAL_LAYERS: dict[int, tuple[int, int, int, int]] = {
    12: (2, 5, 8, 11),
    24: (4, 11, 17, 23),
    40: (9, 19, 29, 39),
}


def default_layers(depth: int) -> tuple[int, int, int, int]:
    """Blocks the DPT head reads for a ViT of `depth` blocks.

    The released depths (12, 24, 40) use the authors' table. Other depths exist only for test
    models; they take the last block of each quarter, the rule the 12- and 40-block tables
    follow (the 24-block one does not, hence the table).
    """
    if depth in OFFICIAL_LAYERS:
        return OFFICIAL_LAYERS[depth]
    if depth < 4:
        msg = f'a Depth Anything V2 ViT needs at least 4 blocks, got {depth}'
        raise ModelConfigError(msg)
    first, second, third, fourth = (round(depth * (k + 1) / 4) - 1 for k in range(4))
    return first, second, third, fourth


@dataclass(frozen=True)
class Dav2Config:
    """Shape of one Depth Anything V2 network.

    Attributes:
        vit: The DINOv2 backbone (patch 14, 37 x 37 position grid, LayerScale).
        features: Width of the DPT head's fusion path (`features` in the authors' configs).
        out_channels: Widths of the four projections of the intermediate features.
        layers: 0-based indices of the blocks whose (normalised) tokens the head reads.
        head_features_2: Channels of the last 3x3 convolution before the 1-channel output.
        encoder: 'vits', 'vitb', 'vitl', 'vitg' for the released shapes, else 'custom'.

    """

    vit: ModelConfig
    features: int
    out_channels: tuple[int, int, int, int]
    layers: tuple[int, int, int, int] = field(default=(2, 5, 8, 11))
    head_features_2: int = HEAD_FEATURES_2
    encoder: str = 'custom'

    def __post_init__(self) -> None:
        if len(self.out_channels) != 4 or min(self.out_channels) <= 0:
            msg = f'out_channels must be four positive widths, got {list(self.out_channels)}'
            raise ModelConfigError(msg)
        if self.features < 2 or self.features % 2 or self.head_features_2 <= 0:
            msg = (f'features must be a positive even width and head_features_2 positive, got '
                   f'{self.features} and {self.head_features_2}')
            raise ModelConfigError(msg)
        if len(self.layers) != 4 or not all(0 <= i < self.vit.depth for i in self.layers):
            msg = f'layers {list(self.layers)} must be four block indices below {self.vit.depth}'
            raise ModelConfigError(msg)

    def to_dict(self) -> JsonObject:
        """Plain dict for reports and manifests."""
        return {'encoder': self.encoder, 'vit': self.vit.to_dict(), 'features': self.features,
                'out_channels': list(self.out_channels), 'layers': list(self.layers),
                'head_features_2': self.head_features_2}


def _official(encoder: str, dim: int, depth: int, features: int,
              out_channels: tuple[int, int, int, int], ffn: str = 'mlp') -> Dav2Config:
    return Dav2Config(vit=ModelConfig(embed_dim=dim, depth=depth, ffn=ffn), features=features,
                      out_channels=out_channels, layers=OFFICIAL_LAYERS[depth], encoder=encoder)


#: The four architectures of the paper (vitg was never released) and a tiny one for tests
#: (12 blocks, so it takes the official block indices; 16 wide, one head).
ENCODERS: dict[str, Dav2Config] = {
    'vits': _official('vits', 384, 12, 64, (48, 96, 192, 384)),
    'vitb': _official('vitb', 768, 12, 128, (96, 192, 384, 768)),
    'vitl': _official('vitl', 1024, 24, 256, (256, 512, 1024, 1024)),
    'vitg': _official('vitg', 1536, 40, 384, (1536, 1536, 1536, 1536), ffn='swiglu'),
    'tiny': Dav2Config(vit=ModelConfig(embed_dim=16, depth=12, num_heads=1), features=8,
                       out_channels=(8, 8, 16, 16), encoder='custom'),
}


def resolve_config(name_or_config: str | Dav2Config) -> Dav2Config:
    """Return the config of an `ENCODERS` name, or the config itself."""
    if isinstance(name_or_config, Dav2Config):
        return name_or_config
    try:
        return ENCODERS[name_or_config]
    except KeyError:
        msg = (f'unknown Depth Anything V2 encoder {name_or_config!r}; choose one of '
               f'{", ".join(ENCODERS)}')
        raise ModelConfigError(msg) from None


def encoder_name(vit: ModelConfig, features: int,
                 out_channels: tuple[int, int, int, int]) -> str:
    """'vits' ... 'vitg' when the shapes are a released architecture's, else 'custom'."""
    for name, config in ENCODERS.items():
        if (config.encoder != 'custom' and config.vit == vit and config.features == features
                and config.out_channels == out_channels):
            return name
    return 'custom'
