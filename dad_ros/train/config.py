"""TrainConfig: every training option, loadable from YAML, overridable by flags, saved per run.

One dataclass drives `dad_ros train`: its fields become the command's flags (with the help text
stored in the field metadata), `params/train.yaml` holds the same defaults, and each run writes
the resolved config next to its checkpoints so a run can be reproduced or resumed.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, SupportsFloat, SupportsIndex, SupportsInt, TypedDict, TypeVar

from dad_ros import defaults
from dad_ros.depth.names import KINDS as DEPTH_KINDS
from dad_ros.depth.settings import DEFAULT_INPUT_SIZE as DEFAULT_DEPTH_INPUT_SIZE
from dad_ros.depth.settings import DEPTH_PRECISION_HELP, DepthSettings
from dad_ros.depth.settings import SOURCES as DEPTH_SOURCES
from dad_ros.errors import ConfigError
from dad_ros.util import atomic_write
from dad_ros.util.jsontypes import JsonObject

MODES = ('dad', 'rgb-finetune', 'salad')
#: Checkpoint file each mode writes into the run directory every epoch.
CHECKPOINT_NAMES = {'dad': 'dad.pt', 'rgb-finetune': 'rgb_finetuned.pt', 'salad': 'salad.ckpt'}
#: The deprecated `--amp` / `amp:` values and the precision each maps onto.
AMP_PRECISIONS = {'auto': 'auto', 'bf16': 'bf16', 'fp16': 'fp16', 'off': 'fp32'}
AMP_NOTE = ('amp is deprecated, use precision (amp off is precision fp32); unlike amp, '
            'precision applies on CPUs too, where auto is bf16 on CPUs with AVX-512 BF16 or AMX')
VAL_HOLDOUTS = ('last', 'none')
#: Input side of `--mode salad` when --image-size is not given: WildCross trains SALAD at 224.
SALAD_TRAIN_SIZE = 224


_T = TypeVar('_T')


def _opt(default: _T, help_text: str, *, group: str = 'training', metavar: str | None = None,
         choices: tuple[str, ...] | None = None) -> _T:
    """Make a dataclass field carrying its CLI help, group and choices."""
    meta = {'help': help_text, 'group': group, 'metavar': metavar, 'choices': choices}
    if isinstance(default, list):
        # A fresh (shallow) copy of the list for every instance.
        return field(default_factory=lambda: copy.copy(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class TrainConfig:
    """All settings of one training run (defaults: params/train.yaml)."""

    # --- data
    bags: list[str] = _opt([], 'rosbag2 folder(s) or files of training traversals',
                           group='data', metavar='BAG')
    sequences: list[str] = _opt([], 'WildCross-layout sequence folder(s) of training traversals',
                                group='data', metavar='DIR')
    val_bags: list[str] = _opt([], 'held-out bag(s) used as validation queries', group='data',
                               metavar='BAG')
    val_sequences: list[str] = _opt([], 'held-out sequence folder(s) used as validation queries',
                                    group='data', metavar='DIR')
    val_holdout: str = _opt('last', "without explicit validation inputs: 'last' holds out the "
                            "last training traversal (when there are two or more), 'none' "
                            'skips validation', group='data', choices=VAL_HOLDOUTS)
    rgb_topic: str | None = _opt(None, 'RGB image topic in bags (default: auto-detect)',
                                 group='data', metavar='TOPIC')
    depth_topic: str | None = _opt(None, 'depth image topic in bags (default: auto-detect)',
                                   group='data', metavar='TOPIC')
    pose_topic: str | None = _opt(None, 'pose/odometry topic in bags (default: auto-detect)',
                                  group='data', metavar='TOPIC')
    frame_every: int = _opt(1, 'use every n-th frame of each traversal', group='data')
    val_threshold: float = _opt(defaults.WILDCROSS_RADIUS_M, 'validation: a retrieval within '
                                'this many metres is correct (WildCross: '
                                f'{defaults.WILDCROSS_RADIUS_M:g})', group='data')
    # --- model
    base: str = _opt('', 'base SALAD checkpoint (official flat layout), or a model preset name '
                     '(e.g. tiny) for a seeded random base', group='model', metavar='CKPT')
    base_seed: int = _opt(0, 'seed of the random base when --base is a preset name',
                          group='model')
    mode: str = _opt('dad', "what to train: 'dad' (F_d and alpha), 'rgb-finetune' (RGB patch "
                     "embedding only, triplet loss, no depth) or 'salad' (WildCross's SALAD "
                     'recipe: last blocks + aggregator, multi-similarity loss)', group='model',
                     choices=MODES)
    salad_blocks: int = _opt(2, "trainable last ViT blocks in 'salad' mode (a preset base "
                             'trains every parameter)', group='model')
    depth_init: str = _opt('rgb_sum', 'initialisation of F_d: rgb_sum, zero or random',
                           group='model', choices=('rgb_sum', 'zero', 'random'))
    # --- preprocessing
    image_size: list[int] | None = _opt(None, 'network input size H [W] (default: '
                                        f"{SALAD_TRAIN_SIZE} for 'salad' as WildCross trains "
                                        f'SALAD, else {defaults.IMAGE_SIZE})',
                                        group='preprocessing', metavar='PX')
    resize: str = _opt(defaults.WILDCROSS_RESIZE, "'tensor' resizes the normalised float "
                       "image (WildCross evaluation), 'pil' the uint8 image with Pillow (SALAD's "
                       'own eval)', group='preprocessing', choices=defaults.RESIZE_MODES)
    max_depth: float = _opt(defaults.MAX_DEPTH_M, 'depth clip and scale in metres',
                            group='preprocessing')
    depth_norm: str = _opt(defaults.DEPTH_NORM, "depth scaling: 'metric' (d / max_depth), "
                           "'inverted' (1 - d / max_depth: near is large, invalid stays 0) or "
                           "'relative' (per-image min-max)", group='preprocessing',
                           choices=defaults.DEPTH_NORMS)
    # --- depth source
    depth_source: str = _opt('sensor', "DAD's depth: 'sensor' (the bags' depth topic, the "
                             "sequences' depth files) or 'dav2' (Depth Anything V2 on the RGB "
                             'frames, computed once and cached; the data needs no depth)',
                             group='depth source', choices=DEPTH_SOURCES)
    depth_checkpoint: str = _opt('', 'Depth Anything V2 weights (.pth) for --depth-source dav2',
                                 group='depth source', metavar='DAV2.pth')
    depth_kind: str | None = _opt(None, 'relative or metric DAv2 head (default: from the file '
                                  'name)', group='depth source', choices=DEPTH_KINDS)
    depth_max_m: float | None = _opt(None, 'metric DAv2 output range in metres (default: from '
                                     'the file name: hypersim 20, vkitti 80)',
                                     group='depth source', metavar='M')
    depth_input_size: int = _opt(DEFAULT_DEPTH_INPUT_SIZE, 'short side of the DAv2 input (the '
                                 'authors use 518)', group='depth source', metavar='N')
    depth_precision: str = _opt('fp32', DEPTH_PRECISION_HELP, group='depth source',
                                choices=defaults.PRECISIONS)
    # --- tuples
    positive_radius: float = _opt(5.0, 'positives lie within this many metres', group='tuples')
    positive_heading_deg: float = _opt(10.0, 'and travel within this many degrees of the '
                                       "anchor's direction", group='tuples')
    negative_radius: float = _opt(50.0, 'negatives lie farther than this many metres',
                                  group='tuples')
    exclude_radius: float = _opt(0.0, 'frames this close (metres) are not positives (WildCross: '
                                 '0, i.e. the anchor itself and coincident frames)',
                                 group='tuples')
    exclude_adjacent_s: float = _opt(0.0, 'frames of the same traversal within this many seconds '
                                     'of the anchor are not positives (0: off)', group='tuples')
    anchor_every: int = _opt(1, 'use every n-th frame of a traversal as an anchor (WildCross '
                             'SALAD: 5)', group='tuples')
    min_positives: int | None = _opt(None, "anchors need this many positives (default: 4 for "
                                     "'salad' places, else 1)", group='tuples')
    # --- losses
    margin: float = _opt(0.1, 'triplet margin', group='loss')
    distance: str = _opt('euclidean', 'triplet distance on L2-normalised descriptors',
                         group='loss', choices=('euclidean', 'cosine'))
    lambda_align: float = _opt(0.05, "weight of the alignment term 1 - cos(z_s, z_t) ('dad')",
                               group='loss')
    negatives: int = _opt(1, 'hard negatives per anchor and step', group='loss')
    negative_pool: int = _opt(10, 'hard negatives are drawn from this many most similar true '
                              'negatives (mined in descriptor space each epoch)', group='loss')
    ms_alpha: float = _opt(1.0, "multi-similarity alpha ('salad')", group='loss')
    ms_beta: float = _opt(50.0, "multi-similarity beta ('salad')", group='loss')
    ms_base: float = _opt(0.0, "multi-similarity base ('salad')", group='loss')
    miner_epsilon: float = _opt(0.1, "multi-similarity miner epsilon ('salad')", group='loss')
    places_per_batch: int = _opt(128, "places per batch ('salad')", group='loss')
    views: int = _opt(4, "images per place ('salad')", group='loss')
    # --- optimisation
    batch_size: int = _opt(16, "anchors per step ('dad', 'rgb-finetune')")
    epochs: int = _opt(10, 'training epochs')
    lr: float = _opt(1e-4, 'AdamW learning rate')
    alpha_lr: float | None = _opt(None, "learning rate of alpha ('dad'; default: --lr)",
                                  metavar='LR')
    depth_lr: float | None = _opt(None, "learning rate of F_d ('dad'; default: --lr; its "
                                  'effect on the tokens is scaled by alpha)', metavar='LR')
    weight_decay: float = _opt(1e-4, 'AdamW weight decay')
    warmup_epochs: float = _opt(1.0, 'linear learning-rate warm-up, in epochs')
    milestones: list[int] = _opt([], 'epochs after which the learning rate is multiplied by '
                                 '--gamma (WildCross SALAD: 10 20)', metavar='EPOCH')
    gamma: float = _opt(0.1, 'learning-rate decay factor at each milestone')
    teacher_cache: bool = _opt(True, 'compute the teacher descriptors once per frame and reuse '
                               'them (off: recompute every step, for benchmarking only)')
    seed: int = _opt(0, 'seed of sampling, mining and initialisation')
    augment: float = _opt(0.0, 'strength (0-1) of random photometric augmentation of the '
                          'training steps\' RGB: exposure, colour cast, gamma, contrast, '
                          'saturation, haze, noise, and a small zoom/shift (depth and '
                          'validation untouched; 0: off)')
    # --- runtime
    device: str = _opt('auto', 'cpu, cuda, cuda:N or auto', group='runtime')
    precision: str = _opt('auto', 'number format of the forward passes: fp32, bf16 (frozen '
                          'weights and the teacher cache in bf16; trained weights, optimiser, '
                          'losses and normalisations fp32), fp16 (devices with fast fp16, '
                          'loss-scaled) or auto (bf16 on CPUs with AVX-512 BF16 or AMX and GPUs '
                          'with bf16, else fp32)', group='runtime', choices=defaults.PRECISIONS)
    grad_checkpointing: bool = _opt(True, 'recompute ViT blocks in the backward pass on GPU to '
                                    'save memory', group='runtime')
    embed_batch_size: int = _opt(32, 'images per forward pass when embedding all frames',
                                 group='runtime')
    threads: int = _opt(0, 'torch CPU threads (0: leave the default)', group='runtime')
    cache_dir: str = _opt('', 'folder of the frame, depth and teacher caches (default: '
                          'RUN_DIR/cache); entries are content-addressed and built under a '
                          'lock, so concurrent runs on the same data may share one',
                          group='runtime', metavar='DIR')
    log_every: int = _opt(1, 'write a step line to log.jsonl every n steps', group='runtime')

    # ------------------------------------------------------------------ derived values

    def resolved_image_size(self) -> list[int]:
        """Image size with the mode-dependent default filled in."""
        if self.image_size:
            return list(self.image_size)
        side = SALAD_TRAIN_SIZE if self.mode == 'salad' else defaults.IMAGE_SIZE
        return [side, side]

    def resolved_min_positives(self) -> int:
        """Minimum positives with the mode-dependent default filled in."""
        if self.min_positives is not None:
            return self.min_positives
        return 4 if self.mode == 'salad' else 1

    def preprocess(self) -> JsonObject:
        """Return the preprocessing section checkpoints record (Preprocessor.to_config keys)."""
        size = self.resolved_image_size()
        return {'image_size': size if len(size) == 2 else [size[0], size[0]],
                'resize': self.resize, 'max_depth': self.max_depth,
                'depth_norm': self.depth_norm}

    def depth_settings(self) -> DepthSettings:
        """Where the depth of 'dad' training comes from (validated)."""
        return DepthSettings(self.depth_source, self.depth_checkpoint, self.depth_kind,
                             self.depth_max_m, self.depth_input_size, self.depth_precision)

    def validate(self) -> None:
        """Refuse inconsistent settings before any data is read."""
        checks = [
            (self.mode in MODES, f'mode must be one of {MODES}, got {self.mode!r}'),
            (self.precision in defaults.PRECISIONS,
             f'precision must be one of {", ".join(defaults.PRECISIONS)}, got '
             f'{self.precision!r}'),
            (self.val_holdout in VAL_HOLDOUTS,
             f'val_holdout must be one of {VAL_HOLDOUTS}, got {self.val_holdout!r}'),
            (bool(self.bags or self.sequences), 'give training data with --bag or --sequence'),
            (bool(self.base), 'give the base model with --base (a SALAD checkpoint or a preset)'),
            (self.epochs >= 1 and self.batch_size >= 1 and self.frame_every >= 1,
             'epochs, batch_size and frame_every must be >= 1'),
            (self.lr > 0 and self.weight_decay >= 0 and self.warmup_epochs >= 0,
             'lr must be > 0, weight_decay and warmup_epochs >= 0'),
            (all(v is None or v > 0 for v in (self.alpha_lr, self.depth_lr)),
             'alpha_lr and depth_lr must be > 0 when given'),
            (0 < self.gamma <= 1, f'gamma must be in (0, 1], got {self.gamma}'),
            (0 <= self.augment <= 1, f'augment must be in [0, 1], got {self.augment}'),
            (self.lambda_align >= 0 and self.margin >= 0,
             'lambda_align and margin must be >= 0'),
            (1 <= self.negatives <= self.negative_pool,
             'need 1 <= negatives <= negative_pool'),
            (self.places_per_batch >= 2 and self.views >= 2,
             'places_per_batch and views must be >= 2'),
            (self.embed_batch_size >= 1 and self.log_every >= 1 and self.threads >= 0,
             'embed_batch_size and log_every must be >= 1, threads >= 0'),
            (self.image_size is None or len(self.image_size) in (1, 2),
             'image_size takes one or two numbers'),
        ]
        for ok, msg in checks:
            if not ok:
                raise ConfigError(msg)
        if self.mode == 'dad':
            self.depth_settings()

    # ------------------------------------------------------------------ (de)serialisation

    def to_dict(self) -> JsonObject:
        """Plain data (for YAML and checkpoints)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_mapping(cls, data: Mapping[str, object], source: str = 'config',
                     notes: list[str] | None = None) -> TrainConfig:
        """Build from a mapping; unknown keys and wrong types are refused with their name.

        The deprecated key `amp` (older configs, run directories and resume files hold it)
        becomes `precision` unless that is given too; `AMP_NOTE` is then added to `notes`.
        """
        data = _amp_alias(data, source, notes)
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            msg = f'{source}: unknown training options: {", ".join(unknown)}'
            raise ConfigError(msg)
        # Any: each value has just been checked against its field's annotation by _coerce.
        values: dict[str, Any] = {name: _coerce(name, value, _field_type(known[name]), source)
                                  for name, value in data.items()}
        return cls(**values)

    @classmethod
    def from_yaml(cls, path: str | Path, notes: list[str] | None = None) -> TrainConfig:
        """Load a YAML file (a flat mapping of option names; '-' or '_' both accepted)."""
        import yaml

        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except OSError as err:
            msg = f'cannot read training config {path}: {err.strerror}'
            raise ConfigError(msg) from None
        except yaml.YAMLError as err:
            msg = f'{path} is not valid YAML: {str(err).splitlines()[0]}'
            raise ConfigError(msg) from None
        if not isinstance(data, Mapping):
            msg = f'{path} must hold a mapping of training options'
            raise ConfigError(msg)
        return cls.from_mapping({str(k).replace('-', '_'): v for k, v in data.items()},
                                str(path), notes)

    def write_yaml(self, path: str | Path) -> Path:
        """Write the config as YAML (atomically)."""
        import yaml

        return atomic_write(path, yaml.safe_dump(self.to_dict(), sort_keys=False))

    def replace(self, **changes: object) -> TrainConfig:
        """Copy with some fields changed (validated by type)."""
        return TrainConfig.from_mapping({**self.to_dict(), **changes})


def _amp_alias(data: Mapping[str, object], source: str, notes: list[str] | None
               ) -> Mapping[str, object]:
    """`data` with a deprecated `amp` turned into `precision` (which wins when both are set)."""
    if 'amp' not in data:
        return data
    values = dict(data)
    amp = values.pop('amp')
    if amp is False:
        amp = 'off'  # YAML 1.1 reads an unquoted off as false
    if amp not in AMP_PRECISIONS:
        msg = (f'{source}: amp (deprecated, use precision) must be one of '
               f'{", ".join(AMP_PRECISIONS)}, got {amp!r}')
        raise ConfigError(msg)
    values.setdefault('precision', AMP_PRECISIONS[amp])
    if notes is not None and AMP_NOTE not in notes:
        notes.append(AMP_NOTE)
    return values


def _field_type(f: dataclasses.Field[object]) -> object:
    hints = typing.get_type_hints(TrainConfig)
    return hints[f.name]


def _coerce(name: str, value: object, hint: object, source: str) -> object:
    """Check/convert one value against its annotation (int, float, str, bool, list, Optional)."""
    args = typing.get_args(hint)
    optional = type(None) in args
    if optional:
        if value is None:
            return None
        hint = next(a for a in args if a is not type(None))
    origin = typing.get_origin(hint)
    try:
        if origin is list:
            (item,) = typing.get_args(hint)
            if isinstance(value, str | int | float):
                value = [value]
            if not isinstance(value, list | tuple):
                raise TypeError
            return [_scalar(item, v) for v in value]
        return _scalar(hint, value)
    except (TypeError, ValueError):
        msg = f'{source}: option {name} expects {_describe(hint)}, got {value!r}'
        raise ConfigError(msg) from None


def _scalar(kind: object, value: object) -> object:
    if kind is bool:
        if not isinstance(value, bool):
            raise TypeError
        return value
    if kind is int:
        if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
            raise TypeError
        if not isinstance(value, str | bytes | SupportsInt | SupportsIndex):
            raise TypeError  # what int() refuses with a TypeError too
        return int(value)
    if kind is float:
        if isinstance(value, bool):
            raise TypeError
        if not isinstance(value, str | bytes | SupportsFloat | SupportsIndex):
            raise TypeError  # what float() refuses with a TypeError too
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise TypeError
        return value
    raise TypeError


def _describe(hint: object) -> str:
    origin = typing.get_origin(hint)
    if origin is list:
        return f'a list of {typing.get_args(hint)[0].__name__}'
    return getattr(hint, '__name__', str(hint))


class _ArgumentOptions(TypedDict, total=False):
    """The `add_argument` keywords one TrainConfig flag is made with."""

    dest: str
    default: str
    help: str
    metavar: str
    choices: tuple[str, ...]
    action: str | type[argparse.Action]
    nargs: str
    type: Callable[[str], object]


#: Fields whose flag name differs from `--field-name` (the issue's spelling).
FLAG_NAMES = {'bags': '--bag', 'sequences': '--sequence', 'val_bags': '--val-bag',
              'val_sequences': '--val-sequence'}


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per TrainConfig field; defaults are SUPPRESSed so only given flags override."""
    defaults = TrainConfig()
    hints = typing.get_type_hints(TrainConfig)
    groups: dict[str, argparse._ArgumentGroup] = {}
    for f in fields(TrainConfig):
        meta = f.metadata
        group = groups.get(meta['group'])
        if group is None:
            group = groups[meta['group']] = parser.add_argument_group(meta['group'])
        flag = FLAG_NAMES.get(f.name, '--' + f.name.replace('_', '-'))
        default = getattr(defaults, f.name)
        shown = ' '.join(map(str, default)) if isinstance(default, list) else default
        help_text = f'{meta["help"]} (default: {shown if shown not in ("", None) else "none"})'
        hint = hints[f.name]
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        base = args[0] if args and typing.get_origin(hint) is not list else hint
        kwargs: _ArgumentOptions = {'dest': f.name, 'default': argparse.SUPPRESS,
                                    'help': help_text}
        if meta['metavar']:
            kwargs['metavar'] = meta['metavar']
        if meta['choices']:
            kwargs['choices'] = meta['choices']
        if base is bool:
            kwargs['action'] = argparse.BooleanOptionalAction
        elif typing.get_origin(base) is list:
            kwargs['action'], kwargs['nargs'] = 'extend', '+'
            kwargs['type'] = typing.get_args(base)[0]
        else:
            kwargs['type'] = base
        group.add_argument(flag, **kwargs)
    groups['runtime'].add_argument('--amp', dest='amp', default=argparse.SUPPRESS,
                                   choices=tuple(AMP_PRECISIONS),
                                   help='deprecated alias of --precision (off: fp32)')


def config_from_args(args: argparse.Namespace, base: TrainConfig | None = None,
                     notes: list[str] | None = None) -> TrainConfig:
    """Overlay the flags that were given on `base` (or the YAML in args.config, or defaults).

    A deprecated `--amp` counts as `--precision` (which wins when both are given); the
    deprecation note goes to `notes`.
    """
    if base is None:
        path = getattr(args, 'config', None)
        base = TrainConfig.from_yaml(path, notes) if path else TrainConfig()
    given = {f.name: getattr(args, f.name) for f in fields(TrainConfig) if hasattr(args, f.name)}
    if hasattr(args, 'amp'):
        given = {**_amp_alias({'amp': args.amp}, 'command line', notes), **given}
    return TrainConfig.from_mapping({**base.to_dict(), **given}, 'command line')


def given_options(args: argparse.Namespace) -> list[str]:
    """Names of the TrainConfig flags present on the command line."""
    return [f.name for f in fields(TrainConfig) if hasattr(args, f.name)]
