"""Geometric verification of loop-closure candidates, and the edges it hands to a pose graph.

ROS-free: the node, the CLI and the evaluation all use it. `extract_features` once per
keyframe (SIFT where depth is valid, lifted to 3-D; `Features.to_bytes` to store them),
`verify(query, match)` per candidate (match, PnP RANSAC, checks, covariance), and
`Verification.to_edge` for the pose graph. Conventions are in `dad_ros.verify.estimate`.
Names load on first use, so settings code (the node's parameter table) can read
`dad_ros.verify.config` without numpy or OpenCV.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dad_ros.util.lazy import lazy_getattr

_LAZY = {
    'Intrinsics': 'dad_ros.data.frame',
    'metric_depth': 'dad_ros.data.images',
    'VerifyConfig': 'dad_ros.verify.config',
    'EDGE_FIELDS': 'dad_ros.verify.edge',
    'EDGE_LABEL': 'dad_ros.verify.edge',
    'LoopEdge': 'dad_ros.verify.edge',
    'Estimate': 'dad_ros.verify.estimate',
    'Verification': 'dad_ros.verify.estimate',
    'match_features': 'dad_ros.verify.estimate',
    'verify': 'dad_ros.verify.estimate',
    'FeatureFormatError': 'dad_ros.verify.features',
    'Features': 'dad_ros.verify.features',
    'extract_features': 'dad_ros.verify.features',
}

__all__ = [
    'EDGE_FIELDS',
    'EDGE_LABEL',
    'Estimate',
    'FeatureFormatError',
    'Features',
    'Intrinsics',
    'LoopEdge',
    'Verification',
    'VerifyConfig',
    'extract_features',
    'match_features',
    'metric_depth',
    'verify',
]

if TYPE_CHECKING:
    from dad_ros.data.frame import Intrinsics
    from dad_ros.data.images import metric_depth
    from dad_ros.verify.config import VerifyConfig
    from dad_ros.verify.edge import EDGE_FIELDS, EDGE_LABEL, LoopEdge
    from dad_ros.verify.estimate import Estimate, Verification, match_features, verify
    from dad_ros.verify.features import FeatureFormatError, Features, extract_features

__getattr__ = lazy_getattr(__name__, _LAZY)
