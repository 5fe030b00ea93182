"""Values that several settings objects start from, each written once.

The node's parameter table (`dad_ros.pipeline.node_config.NodeConfig`) and `TrainConfig` own
their settings;
what they share with each other and with the library (`Preprocessor`, the `embed` and `eval`
commands) lives here: the preprocessing recipe of the published models, the benchmark's
distances and the bar a loop closure must meet. The module is torch- and numpy-free, so the
parameter table and the commands' `--help` import it cheaply.
"""

from __future__ import annotations

#: Encoder input side (px): SALAD's evaluation size, 23 x 23 patches of 14 px.
IMAGE_SIZE = 322
#: Depth clip and normalisation range (m) for 'metric' and 'inverted' depth scaling.
MAX_DEPTH_M = 60.0
#: RGB resize modes: 'pil' is SALAD's eval.py (Pillow on uint8), 'tensor' WildCross's (float).
RESIZE_MODES = ('pil', 'tensor')
#: How an RGB image is resized when nothing recorded says otherwise: an official SALAD
#: checkpoint runs the way SALAD's own evaluation ran it (node, `dad_ros embed`).
BASE_RESIZE = 'pil'
#: The WildCross protocol's resize (`dad_ros eval`, and what training records by default).
WILDCROSS_RESIZE = 'tensor'
#: Depth scalings: d / max, 1 - d / max, or per-image min-max.
DEPTH_NORMS = ('metric', 'inverted', 'relative')
DEPTH_NORM = 'metric'

#: Encoder number formats (`dad_ros.model.precision.PRECISIONS`, which the tests compare):
#: the node's `precision` parameter and the commands' `--precision` choices.
PRECISIONS = ('fp32', 'bf16', 'fp16', 'auto')
#: Encoder runtimes (`dad_ros.model.runtime.BACKENDS`): `backend` and `--backend` choices.
BACKENDS = ('torch', 'openvino', 'onnxruntime', 'auto')

#: Same place (m): WildCross' true-positive distance for VPR (a retrieval within it is correct),
#: also what the loop-closure scoring and the simulated loops call the same place.
WILDCROSS_RADIUS_M = 25.0
#: A verified loop is correct within this translation (m) and rotation (deg) of the true
#: relative pose: the bar for a loop a pose graph may use (issue 10).
LOOP_MAX_TRANSLATION_M = 0.5
LOOP_MAX_ROTATION_DEG = 5.0
#: Metres per unit of a 16-bit depth image (16UC1, RealSense, WildCross PNGs: millimetres).
MM_DEPTH_SCALE = 0.001
