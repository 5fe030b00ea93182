"""Depth-Aware Distillation visual place recognition for ROS 2.

Importing the package is cheap on purpose: no torch, faiss or rclpy until a submodule needs it.
"""

__version__ = '0.1.0'
