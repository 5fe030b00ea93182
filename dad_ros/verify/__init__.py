"""Geometric verification of loop-closure candidates, and the edges it hands to a pose graph.

ROS-free: the node, the CLI and the evaluation all use it.
"""

from dad_ros.verify.edge import EDGE_FIELDS, EDGE_LABEL, LoopEdge

__all__ = ['EDGE_FIELDS', 'EDGE_LABEL', 'LoopEdge']
