"""Depth Anything V2 as a built-in depth source: the network, its files and its transforms.

ROS-free. The ViT is the package's DINOv2 (`dad_ros.model.vit`), shared with SALAD; the DPT
head, loading of the released and training checkpoints, and the authors' exact pre- and
postprocessing live here. Setting names are light; everything else (torch, OpenCV) loads on
first use, so `dad_ros --help` stays fast.
"""

from __future__ import annotations

import importlib
from typing import Any

from dad_ros.depth.names import DEFAULT_DEPTH_TOPIC, KINDS, PRECISIONS

_LAZY = {
    'ENCODERS': 'dad_ros.depth.config',
    'Dav2Config': 'dad_ros.depth.config',
    'default_layers': 'dad_ros.depth.config',
    'DepthAnythingV2': 'dad_ros.depth.model',
    'build_dav2': 'dad_ros.depth.model',
    'FileHint': 'dad_ros.depth.checkpoint',
    'LoadedDav2': 'dad_ros.depth.checkpoint',
    'file_hint': 'dad_ros.depth.checkpoint',
    'infer_config': 'dad_ros.depth.checkpoint',
    'load_dav2': 'dad_ros.depth.checkpoint',
    'load_dav2_file': 'dad_ros.depth.checkpoint',
    'resolve_kind': 'dad_ros.depth.checkpoint',
    'save_dav2': 'dad_ros.depth.checkpoint',
    'DepthEstimator': 'dad_ros.depth.estimator',
    'network_size': 'dad_ros.depth.preprocess',
    'prepare': 'dad_ros.depth.preprocess',
    'depth_bag': 'dad_ros.depth.datasets',
    'depth_image_files': 'dad_ros.depth.datasets',
    'depth_sequence': 'dad_ros.depth.datasets',
    'Dav2Depth': 'dad_ros.depth.source',
    'open_dav2': 'dad_ros.depth.source',
    'DepthRecord': 'dad_ros.depth.settings',
    'DepthSettings': 'dad_ros.depth.settings',
    'check_depth_record': 'dad_ros.depth.settings',
}

__all__ = ['DEFAULT_DEPTH_TOPIC', 'KINDS', 'PRECISIONS', *_LAZY]  # noqa: PLE0604


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
    return getattr(importlib.import_module(module), name)
