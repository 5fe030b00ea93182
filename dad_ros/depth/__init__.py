"""Depth Anything V2 as a built-in depth source: the network, its files and its transforms.

ROS-free. The ViT is the package's DINOv2 (`dad_ros.model.vit`), shared with SALAD; the DPT
head, loading of the released and training checkpoints, and the authors' exact pre- and
postprocessing live here. Setting names are light; everything else (torch, OpenCV) loads on
first use, so `dad_ros --help` stays fast.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dad_ros.defaults import PRECISIONS  # the package-wide names, re-exported
from dad_ros.depth.names import DEFAULT_DEPTH_TOPIC, KINDS
from dad_ros.util.lazy import lazy_getattr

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

__all__ = [
    'DEFAULT_DEPTH_TOPIC',
    'Dav2Config',
    'Dav2Depth',
    'DepthAnythingV2',
    'DepthEstimator',
    'DepthRecord',
    'DepthSettings',
    'ENCODERS',
    'FileHint',
    'KINDS',
    'LoadedDav2',
    'PRECISIONS',
    'build_dav2',
    'check_depth_record',
    'default_layers',
    'depth_bag',
    'depth_image_files',
    'depth_sequence',
    'file_hint',
    'infer_config',
    'load_dav2',
    'load_dav2_file',
    'network_size',
    'open_dav2',
    'prepare',
    'resolve_kind',
    'save_dav2',
]

if TYPE_CHECKING:
    from dad_ros.depth.checkpoint import (
        FileHint,
        LoadedDav2,
        file_hint,
        infer_config,
        load_dav2,
        load_dav2_file,
        resolve_kind,
        save_dav2,
    )
    from dad_ros.depth.config import ENCODERS, Dav2Config, default_layers
    from dad_ros.depth.datasets import depth_bag, depth_image_files, depth_sequence
    from dad_ros.depth.estimator import DepthEstimator
    from dad_ros.depth.model import DepthAnythingV2, build_dav2
    from dad_ros.depth.preprocess import network_size, prepare
    from dad_ros.depth.settings import DepthRecord, DepthSettings, check_depth_record
    from dad_ros.depth.source import Dav2Depth, open_dav2

__getattr__ = lazy_getattr(__name__, _LAZY)
