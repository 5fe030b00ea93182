"""Geometric verification of loop-closure candidates, and the edges it hands to a pose graph.

ROS-free: the node, the CLI and the evaluation all use it. `extract_features` once per
keyframe (SIFT where depth is valid, lifted to 3-D; `Features.to_bytes` to store them),
`verify(query, match)` per candidate (match, PnP RANSAC, checks, covariance), and
`Verification.to_edge` for the pose graph. Conventions are in `dad_ros.verify.estimate`.
"""

from dad_ros.data.frame import Intrinsics
from dad_ros.data.images import metric_depth
from dad_ros.verify.config import VerifyConfig
from dad_ros.verify.edge import EDGE_FIELDS, EDGE_LABEL, LoopEdge
from dad_ros.verify.estimate import Estimate, Verification, match_features, verify
from dad_ros.verify.features import FeatureFormatError, Features, extract_features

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
