"""Types at vpr_node's seams: the image messages it takes, its counters, what its encoder runs.

Kept apart from vpr_node.py so the node's file holds behaviour and these shapes are read (and
tested) in one place.
"""

from __future__ import annotations

from typing import TypedDict

from sensor_msgs.msg import CompressedImage, Image

#: An RGB or depth input: raw or compressed (`rgb_transport` / `depth_transport`).
ImageMessage = Image | CompressedImage

#: One value of `VprNode.runtime` (encoder line, precision, backend, thread counts, flags).
RuntimeValue = str | int | bool


class StatsSnapshot(TypedDict):
    """A consistent copy of `vpr_node.Stats`: one key per counter, the windows as lists."""

    frames: int
    keyframes_offered: int
    keyframes: int
    dropped: int
    bad: int
    candidates: int
    loop_closures: int
    edges: int
    map_size: int
    last_score: float
    latency: list[float]
    encode: list[float]
    wait: list[float]
    depth: list[float]
    teacher_frames: int
    errors: int
    received: dict[str, int]
