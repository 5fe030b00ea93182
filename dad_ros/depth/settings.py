"""Where DAD's depth comes from, and the record a DAD checkpoint keeps of it.

The student sees depth through `depth_norm`. One trained on Depth Anything V2's relative inverse
depth and run on a RealSense's metres (or the other way round) gets another input distribution,
and nothing fails: the descriptors are just worse, and a map keeps them. So `dad_ros train`
writes a `DepthRecord` into the DAD checkpoint's config (key `depth`), and the node, `dad_ros
embed` and `dad_ros eval` compare it with the depth they feed the student before the first frame
(`check_depth_record`). Checkpoints written before the record existed read as sensor depth,
unchecked, with a note.

`DepthSettings` is what a user chooses: 'sensor' (the depth recorded with the data: a bag's
depth topic, a sequence's depth files, the node's depth topic) or 'dav2' (computed from the RGB
image). Light: no torch here, so the CLI's `--help` and the node's parameter table stay fast.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Mapping
from dataclasses import dataclass, replace

from dad_ros.defaults import PRECISIONS
from dad_ros.depth.names import KINDS
from dad_ros.errors import CheckpointError, ConfigError
from dad_ros.util.jsontypes import JsonObject

#: Depth sources of training, evaluation and `embed` ('sensor': recorded with the data).
SOURCES = ('sensor', 'dav2')
#: The node's names for them (`depth_source`): 'topic' is its sensor depth.
NODE_SOURCES = ('topic', 'dav2')
#: Help of every DAv2 precision flag and option.
DEPTH_PRECISION_HELP = ('DAv2 precision: fp32 (reference), bf16 or fp16 autocast (about 2e-2 '
                        'relative error; fp16 only where the device has fast fp16) or auto '
                        '(bf16 on CPUs with AVX-512 BF16 or AMX and GPUs with bf16, else fp32)')
#: Key of the record in a DAD checkpoint's config.
RECORD_KEY = 'depth'
#: The authors' input size, used when neither the user nor a DAD checkpoint's record names one.
DEFAULT_INPUT_SIZE = 518
#: Fields of a DAv2 record that must agree for the student to see the same depth. Precision is
#: left out: bf16 moves the output by about 2e-2 relative, far less than another model does.
COMPARED = ('weights_fingerprint', 'kind', 'max_depth', 'input_size')


@dataclass(frozen=True)
class DepthSettings:
    """How depth is obtained: recorded with the data, or computed with Depth Anything V2.

    For 'dav2', a None `kind`, `max_depth` or `input_size` means: the DAD checkpoint's record
    when it was trained on DAv2 depth, else the file name's hint (kind; the released metric
    models' ranges) and 518 (`resolved`).

    Attributes:
        source: 'sensor' or 'dav2'.
        checkpoint: The DAv2 weights (.pth) for 'dav2'.
        kind: 'relative' or 'metric' (None: see above).
        max_depth: A metric model's range in metres (None: see above).
        input_size: Short side of the network input (None: see above).
        precision: 'fp32' (the reference), 'bf16', 'fp16' or 'auto', resolved by the
            package-wide `dad_ros.model.precision.resolve_precision`.

    """

    source: str = 'sensor'
    checkpoint: str = ''
    kind: str | None = None
    max_depth: float | None = None
    input_size: int | None = None
    precision: str = 'fp32'

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            msg = f'depth source must be one of {", ".join(SOURCES)}, got {self.source!r}'
            raise ConfigError(msg)
        if self.source == 'dav2' and not self.checkpoint:
            msg = ('depth source dav2 needs the Depth Anything V2 weights: give '
                   '--depth-checkpoint (node: depth_checkpoint)')
            raise ConfigError(msg)
        if self.kind is not None and self.kind not in KINDS:
            raise ConfigError(f'depth kind must be one of {", ".join(KINDS)}, got {self.kind!r}')
        if self.max_depth is not None and not (math.isfinite(self.max_depth)
                                               and self.max_depth > 0):
            raise ConfigError(f'depth max must be a positive number of metres, got '
                              f'{self.max_depth!r}')
        if self.input_size is not None and self.input_size < 14:
            msg = f'depth input size must be at least 14 (one patch), got {self.input_size}'
            raise ConfigError(msg)
        if self.precision not in PRECISIONS:
            msg = f'depth precision must be one of {", ".join(PRECISIONS)}, got {self.precision!r}'
            raise ConfigError(msg)

    @property
    def is_dav2(self) -> bool:
        """Whether depth is computed from the RGB image."""
        return self.source == 'dav2'

    def resolved(self, trained: DepthRecord | None = None) -> DepthSettings:
        """The settings with unset DAv2 values taken from a DAv2 record, and 518 by default.

        Kind and max depth stay None where neither says (the file name decides at load).
        """
        model = trained.dav2 if trained is not None and trained.source == 'dav2' else None
        model = model or {}
        recorded = model.get('kind'), model.get('max_depth'), model.get('input_size')
        rec_kind, rec_max, rec_size = recorded
        if (not isinstance(rec_kind, str | None) or not isinstance(rec_max, int | float | None)
                or not isinstance(rec_size, int | float | None)):
            msg = (f'malformed Depth Anything V2 record (kind, max_depth, input_size): '
                   f'{recorded!r}')
            raise CheckpointError(msg)
        kind = self.kind if self.kind is not None else rec_kind
        max_depth = self.max_depth if self.max_depth is not None else rec_max
        if kind == 'relative' and self.max_depth is None:
            max_depth = None  # a relative record's None, or a metric record's range: not ours
        size = self.input_size or rec_size or DEFAULT_INPUT_SIZE
        return replace(self, kind=kind, max_depth=max_depth, input_size=int(size))


@dataclass(frozen=True)
class DepthRecord:
    """What depth a DAD student was trained on, or is being fed (see the module docstring).

    Attributes:
        source: 'sensor' or 'dav2'.
        depth_norm: The preprocessing's depth normalisation (None: not known).
        dav2: For 'dav2', the estimator's `describe()` (encoder, kind, max_depth, input_size,
            precision, checkpoint, weights_fingerprint, fingerprint).
        known: False for a checkpoint written before the record existed.

    """

    source: str
    depth_norm: str | None = None
    dav2: Mapping[str, object] | None = None
    known: bool = True

    @classmethod
    def sensor(cls, depth_norm: str | None) -> DepthRecord:
        """Depth recorded with the data (a depth camera's, or depth files)."""
        return cls('sensor', depth_norm)

    @classmethod
    def of_dav2(cls, described: Mapping[str, object], depth_norm: str | None) -> DepthRecord:
        """Depth from a `DepthEstimator` (its `describe()`)."""
        return cls('dav2', depth_norm, dict(described))

    @classmethod
    def from_config(cls, config: Mapping[str, object] | None, where: str = 'checkpoint',
                    ) -> DepthRecord:
        """Read the record of a DAD checkpoint's config; an old checkpoint reads as unknown.

        Raises:
            CheckpointError: a record that is there but malformed.

        """
        config = config or {}
        preprocess = config.get('preprocess')
        norm = preprocess.get('depth_norm') if isinstance(preprocess, Mapping) else None
        if norm is not None and not isinstance(norm, str):
            msg = f'{where} has a malformed preprocess depth_norm {norm!r}'
            raise CheckpointError(msg)
        entry = config.get(RECORD_KEY)
        if entry is None:
            return cls('sensor', norm, None, known=False)
        source = entry.get('source') if isinstance(entry, Mapping) else None
        dav2 = entry.get('dav2') if isinstance(entry, Mapping) else None
        depth_norm = entry.get('depth_norm', norm) if isinstance(entry, Mapping) else None
        if (not isinstance(source, str) or source not in SOURCES
                or (source == 'dav2') != isinstance(dav2, Mapping)
                or not isinstance(depth_norm, str | None)):
            msg = f'{where} has a malformed depth record {entry!r}'
            raise CheckpointError(msg)
        return cls(source, depth_norm, dav2 if isinstance(dav2, Mapping) else None)

    def to_dict(self) -> JsonObject:
        """JSON-clean form, as stored under `RECORD_KEY`."""
        out: JsonObject = {'source': self.source, 'depth_norm': self.depth_norm}
        if self.dav2 is not None:
            out['dav2'] = dict(self.dav2)
        return out

    def summary(self) -> str:
        """A few words for messages: which depth, which normalisation."""
        norm = f', depth_norm {self.depth_norm}' if self.depth_norm else ''
        if not self.known:
            return 'depth of unknown source (no record; assumed sensor)'
        if self.dav2 is None:
            return f'sensor depth{norm}'
        m = self.dav2
        rng = f' {m["max_depth"]:g} m' if m.get('max_depth') else ''
        weights = str(m.get('weights_fingerprint', ''))[:12]
        return (f'Depth Anything V2 {m.get("encoder", "?")} {m.get("kind", "?")}{rng} at '
                f'{m.get("input_size", "?")} px (weights {weights}){norm}')


def depth_mismatches(trained: DepthRecord, used: DepthRecord) -> list[str]:
    """What differs between the depth a student was trained on and the depth it gets.

    Nothing is compared for a checkpoint without a record.
    """
    if not trained.known:
        return []
    if trained.source != used.source:
        return [f'source {trained.source} vs {used.source}']
    problems = []
    if trained.dav2 is not None and used.dav2 is not None:
        for name in COMPARED:
            a, b = trained.dav2.get(name), used.dav2.get(name)
            if a != b:
                if name == 'weights_fingerprint':
                    a, b = str(a)[:12], str(b)[:12]
                problems.append(f'{name} {a} vs {b}')
    if trained.depth_norm and used.depth_norm and trained.depth_norm != used.depth_norm:
        problems.append(f'depth_norm {trained.depth_norm} vs {used.depth_norm}')
    return problems


def check_depth_record(trained: DepthRecord, used: DepthRecord, *, allow: bool,
                       checkpoint: str, override: str) -> list[str]:
    """Compare a DAD checkpoint's record with the depth a run feeds it.

    Args:
        trained: The checkpoint's record (`DepthRecord.from_config`).
        used: What the run computes or reads.
        allow: Run on with a warning instead of refusing.
        checkpoint: The DAD checkpoint's name, for the message.
        override: How the user allows a mismatch (a flag or a parameter), for the message.

    Returns:
        Notes for the user: an old checkpoint without a record, or an allowed mismatch.

    Raises:
        CheckpointError: a mismatch that is not allowed (one line, naming both sides).

    """
    if not trained.known:
        return [f'{checkpoint} records no depth source (written before dad_ros kept one): '
                f'assuming it was trained on sensor depth; now fed {used.summary()}, unchecked']
    problems = depth_mismatches(trained, used)
    if not problems:
        return []
    text = (f'{checkpoint} was trained on {trained.summary()} but is fed {used.summary()} '
            f'({"; ".join(problems)})')
    if allow:
        return [f'{text}; running anyway ({override})']
    msg = f'{text}; feed it the same depth, or set {override} to run anyway'
    raise CheckpointError(msg)


def relative_norm_note(kind: str, depth_norm: str) -> str | None:
    """A note when relative DAv2 output meets a normalisation meant for metres, else None."""
    if kind == 'relative' and depth_norm != 'relative':
        return (f'relative Depth Anything V2 output is affine-invariant inverse depth, but '
                f'depth_norm is {depth_norm}: use depth_norm relative (see docs/depth.md)')
    return None


# -------------------------------------------------------------------------- command line


def add_depth_arguments(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """The `--depth-source` flags of `eval` and `embed` (`train` gets them from TrainConfig)."""
    parser.add_argument('--depth-source', choices=SOURCES, default='sensor',
                        help="DAD's depth: 'sensor' (recorded with the data) or 'dav2' (Depth "
                        'Anything V2 on the RGB images; the data needs no depth)')
    parser.add_argument('--depth-checkpoint', default='', metavar='DAV2.pth',
                        help='Depth Anything V2 weights for --depth-source dav2')
    parser.add_argument('--depth-kind', choices=KINDS, default=None,
                        help="relative or metric (default: the DAD checkpoint's record, else "
                        'the file name)')
    parser.add_argument('--depth-max-m', type=float, default=None, metavar='M',
                        help="metric model range in metres (default: the DAD checkpoint's "
                        'record, else the file name: hypersim 20, vkitti 80)')
    parser.add_argument('--depth-input-size', type=int, default=None, metavar='N',
                        help="DAv2 input short side (default: the DAD checkpoint's record, else "
                        f'{DEFAULT_INPUT_SIZE})')
    parser.add_argument('--depth-precision', choices=PRECISIONS, default='fp32',
                        help=DEPTH_PRECISION_HELP)
    parser.add_argument('--allow-depth-mismatch', action='store_true',
                        help='run a DAD checkpoint on other depth than it was trained on (a '
                        'warning instead of an error)')


def settings_from_args(args: argparse.Namespace) -> DepthSettings:
    """`DepthSettings` from the flags of `add_depth_arguments`."""
    return DepthSettings(args.depth_source, args.depth_checkpoint, args.depth_kind,
                         args.depth_max_m, args.depth_input_size, args.depth_precision)
