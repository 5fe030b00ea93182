"""Building the pipeline from the node's settings: the adapters to each library's own config.

`selector_config` and `step_config` map `NodeConfig` onto the map layer's and the verifier's
settings; `open_depth_provider` opens DAv2 depth and checks it against the DAD checkpoint's
record; `weights_fingerprint` names the DAD weights a map was built with.
`PlaceRecognizer.from_config` composes them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from dad_ros.pipeline.node_config import NodeConfig

if TYPE_CHECKING:
    import torch

    from dad_ros.depth.settings import DepthSettings
    from dad_ros.depth.source import Dav2Depth
    from dad_ros.mapping.loop_closure import SelectorConfig
    from dad_ros.verify.step import StepConfig


def selector_config(config: NodeConfig) -> SelectorConfig:
    """The map layer's candidate-selection settings from the node's parameters."""
    from dad_ros.mapping.loop_closure import SelectorConfig

    return SelectorConfig(
        min_score=config.min_score, top_k=config.top_k, exclude_recent_s=config.exclude_recent_s,
        exclude_recent_m=config.exclude_recent_m, exclude_scope=config.exclude_scope,
        duplicate_window_s=config.duplicate_window_s,
        duplicate_radius_m=config.duplicate_radius_m,
        match_consistency_frames=config.match_consistency_frames,
        consistency_tolerance_s=config.consistency_tolerance_s)


def step_config(config: NodeConfig) -> StepConfig:
    """The verification step's settings from the node's parameters."""
    from dad_ros.verify.config import VerifyConfig
    from dad_ros.verify.step import StepConfig

    thresholds = VerifyConfig(min_inliers=config.verify_min_inliers,
                              reproj_px=config.verify_reproj_px, ratio=config.verify_ratio,
                              min_spread=config.verify_min_spread,
                              max_features=config.verify_max_features)
    return StepConfig(
        max_loops=config.verify_max_loops, unverifiable=config.verify_unverifiable,
        consistency_frames=config.verify_consistency_frames,
        consistency_m=config.verify_consistency_m,
        consistency_deg=config.verify_consistency_deg,
        consistency_tolerance_s=config.consistency_tolerance_s,
        camera_to_base=config.camera_to_base, verify=thresholds)


def weights_fingerprint(model: Any) -> str:
    """sha256 of the depth embedding and alpha: what a DAD checkpoint adds to the base."""
    from dad_ros.model.checkpoint import fingerprint

    state = {f'depth_embed.{k}': v for k, v in model.depth_embed.state_dict().items()}
    state['alpha'] = model.alpha
    return fingerprint(state)


def open_depth_provider(config: NodeConfig, settings: DepthSettings,
                        recorded: Mapping[str, Any] | None, depth_norm: str,
                        device: str | torch.device, notes: list[str]) -> Dav2Depth | None:
    """The DAv2 depth of depth_source dav2 (None: topic depth), checked against the record.

    The DAD checkpoint's record of its training depth fills the DAv2 settings left at auto and
    is compared with what the node feeds the student; a mismatch raises unless
    `allow_depth_mismatch`, and then, like an old checkpoint without a record, adds a note.

    Raises:
        CheckpointError: the DAv2 weights are missing, unreadable or do not fit, or the depth
            differs from the record (without `allow_depth_mismatch`).
        ConfigError: the DAv2 kind or range cannot be known or contradicts the file.

    """
    from dad_ros.depth.settings import DepthRecord, check_depth_record, relative_norm_note

    trained = DepthRecord.from_config(recorded, config.dad_checkpoint)
    provider = None
    if settings.is_dav2:
        from dad_ros.depth.source import open_dav2

        provider = open_dav2(settings, device, trained)
        for note in (provider.estimator.warning, relative_norm_note(provider.kind, depth_norm)):
            if note:
                notes.append(note)
        used = provider.record(depth_norm)
    else:
        used = DepthRecord.sensor(depth_norm)
    notes += check_depth_record(trained, used, allow=config.allow_depth_mismatch,
                                checkpoint=config.dad_checkpoint,
                                override='allow_depth_mismatch true')
    return provider


def existing_file(path: str, name: str) -> str:
    """`path` with ~ expanded, or a CheckpointError naming the parameter."""
    import os

    from dad_ros.errors import CheckpointError

    full = os.path.expanduser(path)
    if not os.path.isfile(full):
        raise CheckpointError(f'{name} {path} does not exist')
    return full
