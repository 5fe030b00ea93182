"""SALAD/DAD encoder: DINOv2 ViT + SALAD aggregator, with DAD's depth patch embedding.

Heavy (torch) imports happen when this package is imported, not at `import dad_ros`.
"""

from dad_ros.model.base import load_base
from dad_ros.model.checkpoint import (
    fingerprint,
    load_dad,
    load_rgb_finetune,
    load_salad,
    preprocessor_from_config,
    save_dad,
    save_rgb_finetune,
    save_salad,
)
from dad_ros.model.config import ModelConfig
from dad_ros.model.dad import DadModel, ModelOutput, make_depth_embed
from dad_ros.model.freeze import set_trainable
from dad_ros.model.preprocess import Preprocessor, resolve_preprocessing
from dad_ros.model.presets import PRESETS, build_model
from dad_ros.model.salad import Salad, log_sinkhorn_dustbin
from dad_ros.model.vit import DinoVisionTransformer, interpolate_pos_embed

__all__ = [
    'PRESETS',
    'DadModel',
    'DinoVisionTransformer',
    'ModelConfig',
    'ModelOutput',
    'Preprocessor',
    'Salad',
    'build_model',
    'fingerprint',
    'interpolate_pos_embed',
    'load_base',
    'load_dad',
    'load_rgb_finetune',
    'load_salad',
    'log_sinkhorn_dustbin',
    'make_depth_embed',
    'preprocessor_from_config',
    'resolve_preprocessing',
    'save_dad',
    'save_rgb_finetune',
    'save_salad',
    'set_trainable',
]
