"""The composition root: the node's settings in, a ready `PlaceRecognizer` out.

`selector_config` and `step_config` map `NodeConfig` onto the map layer's and the verifier's
settings; `open_depth_provider` opens DAv2 depth and checks it against the DAD checkpoint's
record; `weights_fingerprint` names the DAD weights a map was built with.
`assemble_recognizer` composes them with the model, the preprocessing, the encoder and the map
(`PlaceRecognizer.from_config` delegates to it), so the recognizer itself only runs keyframes.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Protocol, TypeVar

from dad_ros.pipeline.node_config import NodeConfig

if TYPE_CHECKING:
    import torch

    from dad_ros.depth.settings import DepthSettings
    from dad_ros.depth.source import Dav2Depth
    from dad_ros.frames.cache import DepthSource
    from dad_ros.mapping.backend import MapBackend
    from dad_ros.mapping.loop_closure import SelectorConfig
    from dad_ros.model.dad import DadModel
    from dad_ros.model.preprocess import Preprocessor
    from dad_ros.model.runtime import Encoder
    from dad_ros.verify.step import StepConfig

#: Where start-up messages go (the node: its logger's info).
Log = Callable[[str], None]


class Assembled(Protocol):
    """What `assemble_recognizer` builds: a recognizer that keeps the start-up notes."""

    notes: list[str]


R_co = TypeVar('R_co', bound=Assembled, covariant=True)


class RecognizerClass(Protocol[R_co]):
    """`PlaceRecognizer` (or a subclass) as a constructor.

    Named structurally: the recognizer imports this module, and the import graph allows no
    circle, not even a TYPE_CHECKING one.
    """

    def __call__(self, model: DadModel, preprocessor: Preprocessor, descriptor_map: MapBackend,
                 config: NodeConfig, device: str | torch.device, use_depth: bool | None,
                 depth_provider: DepthSource | None, /, *, encoder: Encoder | None) -> R_co:
        """Build the recognizer from its parts."""


R = TypeVar('R', bound=Assembled)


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


def weights_fingerprint(model: DadModel) -> str:
    """sha256 of the depth embedding and alpha: what a DAD checkpoint adds to the base."""
    from dad_ros.model.checkpoint import fingerprint

    state = {f'depth_embed.{k}': v for k, v in model.depth_embed.state_dict().items()}
    state['alpha'] = model.alpha
    return fingerprint(state)


def open_depth_provider(config: NodeConfig, settings: DepthSettings,
                        recorded: Mapping[str, object] | None, depth_norm: str,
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


def assemble_recognizer(config: NodeConfig, factory: RecognizerClass[R],
                        log: Log | None = None) -> R:
    """Load the SALAD (+ DAD) weights, build the preprocessing and open the map.

    The composition root of the node's pipeline: settings in, a ready recognizer built by
    `factory` (`PlaceRecognizer` or a subclass; passed in, so this module does not import the
    recognizer that imports its adapters) out. `PlaceRecognizer.from_config` delegates here.

    Raises:
        CheckpointError: a checkpoint is missing, unreadable or does not fit.
        MapError: the map is corrupt or was built by another model or preprocessing.
        ConfigError: settings that cannot work together (device, image size).

    """
    import dataclasses

    from dad_ros.errors import CheckpointError

    log = log or (lambda text: None)
    if not config.base_checkpoint:
        raise CheckpointError('base_checkpoint is not set: give the SALAD checkpoint path')
    # Check the files before the (slow) torch import so a typo fails at once.
    base_path = existing_file(config.base_checkpoint, 'base_checkpoint')
    dad_path = existing_file(config.dad_checkpoint, 'dad_checkpoint') \
        if config.dad_checkpoint else ''
    depth_settings = config.depth_settings() if config.use_depth else None
    if depth_settings is not None and depth_settings.is_dav2:
        checkpoint = existing_file(config.depth_checkpoint, 'depth_checkpoint')
        depth_settings = dataclasses.replace(depth_settings, checkpoint=checkpoint)

    import torch

    from dad_ros import defaults
    from dad_ros.mapping.backend import is_uri, open_map
    from dad_ros.model import load_dad, load_salad, resolve_preprocessing
    from dad_ros.model.runtime import Encoder
    from dad_ros.util import resolve_device

    if config.num_threads > 0:  # the node set it before torch started (apply_thread_policy)
        torch.set_num_threads(config.num_threads)
    device = resolve_device(config.device)
    model = load_salad(base_path, device=device)
    model.eval()
    fingerprint: dict[str, str | None] = {'base': model.base_fingerprint, 'dad': None}
    recorded = load_dad(model, dad_path) if config.dad_checkpoint else None
    # A DAD checkpoint's recorded preprocessing wins; a base checkpoint runs as SALAD's own
    # evaluation did, at the node's image size and depth range.
    preprocessor = resolve_preprocessing(
        recorded, fallback={'image_size': config.image_size, 'resize': defaults.BASE_RESIZE,
                            'max_depth': config.depth_clip_m},
        patch_size=model.config.patch_size, num_clusters=model.config.num_clusters)
    if recorded is not None:
        if preprocessor.image_size != (config.image_size, config.image_size):
            log(f'using the preprocessing recorded in {config.dad_checkpoint} '
                f'({preprocessor}), not image_size={config.image_size}')
        fingerprint['dad'] = weights_fingerprint(model)
    use_depth = config.use_depth
    fingerprint['descriptor'] = 'student' if use_depth else 'teacher'
    notes: list[str] = []
    if config.depth_source == 'dav2' and not config.dad_checkpoint:
        notes.append('depth_source is dav2 but dad_checkpoint is empty: depth only feeds the '
                     'DAD student, so the node runs on RGB teacher descriptors')
    provider = None
    if depth_settings is not None:
        provider = open_depth_provider(config, depth_settings, recorded,
                                       preprocessor.depth_norm, device, notes)
    if provider is not None:
        # maps of DAv2 students name their depth (not its precision, like the encoder's)
        fingerprint['depth'] = provider.map_key
    # After the DAD weights are in: a bf16 encoder copies them, OpenVINO converts them.
    encoder = Encoder(model, precision=config.precision, backend=config.backend,
                      num_threads=config.num_threads, log=log,
                      providers=config.ort_providers)
    kinds = ['student'] if use_depth else ['teacher']
    if use_depth and config.teacher_without_depth:
        kinds.append('teacher')
    encoder.prepare(kinds, preprocessor.image_size)
    preprocessing = preprocessor.to_config()
    # map_path: a directory (embedded map) or a postgresql:// URI (fleet map)
    location = config.map_path if is_uri(config.map_path) else config.map_dir
    descriptor_map = open_map(location, dim=model.descriptor_dim, fingerprint=fingerprint,
                              preprocessing=preprocessing)
    try:
        if config.reset_map_on_start and len(descriptor_map):
            removed = descriptor_map.reset()
            log(f'reset_map_on_start: removed {removed} keyframes')
        recognizer = factory(model, preprocessor, descriptor_map, config, device, use_depth,
                             provider, encoder=encoder)
    except BaseException:
        descriptor_map.close()
        raise
    recognizer.notes = notes
    for note in notes:
        log(note)
    log(f'map {descriptor_map.location}: {len(descriptor_map)} keyframes, session '
        f'{descriptor_map.session}')
    return recognizer


def existing_file(path: str, name: str) -> str:
    """`path` with ~ expanded, or a CheckpointError naming the parameter."""
    import os

    from dad_ros.errors import CheckpointError

    full = os.path.expanduser(path)
    if not os.path.isfile(full):
        raise CheckpointError(f'{name} {path} does not exist')
    return full
