"""Depth Anything V2 as a built-in depth source: the network, its files and its transforms.

ROS-free. The ViT is the package's DINOv2 (`dad_ros.model.vit`), shared with SALAD; the DPT head,
loading of the released and training checkpoints, and the authors' exact pre- and
postprocessing live here. Heavy (torch, OpenCV) imports happen when this package is imported.
"""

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
from dad_ros.depth.config import ENCODERS, KINDS, Dav2Config, default_layers
from dad_ros.depth.estimator import PRECISIONS, DepthEstimator
from dad_ros.depth.model import DepthAnythingV2, build_dav2
from dad_ros.depth.preprocess import network_size, prepare

__all__ = [
    'ENCODERS',
    'KINDS',
    'PRECISIONS',
    'Dav2Config',
    'DepthAnythingV2',
    'DepthEstimator',
    'FileHint',
    'LoadedDav2',
    'build_dav2',
    'default_layers',
    'file_hint',
    'infer_config',
    'load_dav2',
    'load_dav2_file',
    'network_size',
    'prepare',
    'resolve_kind',
    'save_dav2',
]
