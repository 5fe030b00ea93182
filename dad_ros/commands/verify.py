"""`dad_ros verify`: geometric verification of RGB-D pairs (a pairs file, or one pair)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, TypedDict

from dad_ros import defaults

if TYPE_CHECKING:
    from dad_ros.util.jsontypes import JsonDict
    from dad_ros.verify.config import VerifyConfig
    from dad_ros.verify.estimate import Verification

HELP = 'verify RGB-D loop-closure pairs: SIFT + PnP RANSAC, relative pose and covariance'
DESCRIPTION = (
    'Verify that each query RGB-D image revisits its match image, and estimate T_match_query '
    '(pose of the query camera in the match camera frame, optical frames, metres) with a 6x6 '
    'covariance (right perturbation in the query frame, translation first). With --pairs, '
    'every JSON line {"id", "query_rgb", "query_depth", "match_rgb", "match_depth", "fx", '
    '"fy", "cx", "cy", "depth_scale"} (paths relative to the pairs file; 16-bit depth times '
    'depth_scale, default 0.001, is metres, 0 invalid; float depth files and .npy are metres) '
    'gives one output line {"id", "accepted", "T_match_query" (4x4 row-major), "covariance" '
    '(36 numbers), "inliers", "matches", "reason"} in input order. A bad line is rejected '
    'with its reason; only an unreadable pairs file fails the command. Without --pairs, give '
    'one pair with --query-rgb/--query-depth/--match-rgb/--match-depth and --fx --fy --cx '
    '--cy; the result is printed as JSON.'
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the verify flags."""
    parser.add_argument('--pairs', help='JSON-lines file of pairs to verify')
    parser.add_argument('--out', help='JSON-lines results (with --pairs; written atomically)')
    one = parser.add_argument_group('one pair (instead of --pairs)')
    for role in ('query', 'match'):
        one.add_argument(f'--{role}-rgb', help=f'{role} colour image')
        one.add_argument(f'--{role}-depth', help=f'{role} depth image, pixel-aligned')
    for name in ('fx', 'fy', 'cx', 'cy'):
        one.add_argument(f'--{name}', type=float, help=f'intrinsic {name}, pixels')
    one.add_argument('--depth-scale', type=float, default=defaults.MM_DEPTH_SCALE,
                     help='metres per unit of 16-bit depth')
    one.add_argument('--id', default='pair', help='id echoed in the output')
    parser.add_argument('--config', help='JSON or YAML file of VerifyConfig fields overriding '
                        'the defaults (see docs/verify.md)')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')


def _config(path: str | None) -> VerifyConfig:
    from dad_ros.errors import ConfigError
    from dad_ros.verify.config import VerifyConfig

    if path is None:
        return VerifyConfig()
    try:
        text = Path(path).read_text(encoding='utf-8')
    except (OSError, UnicodeDecodeError) as err:
        why = getattr(err, 'strerror', None) or str(err)
        raise ConfigError(f'cannot read --config {path}: {why}') from None
    import yaml

    try:
        values = yaml.safe_load(text)  # JSON is YAML too
    except yaml.YAMLError as err:
        raise ConfigError(f'--config {path} is not JSON or YAML: {err}') from None
    if not isinstance(values, dict):
        raise ConfigError(f'--config {path} must hold a mapping of settings')
    try:
        return VerifyConfig.from_mapping(values)
    except TypeError as err:
        raise ConfigError(f'--config {path}: {err}') from None


class PairResult(TypedDict):
    """One output line: the pose and covariance of an accepted pair, else why not."""

    id: object
    accepted: bool
    T_match_query: list[list[float]] | None
    covariance: list[float] | None
    inliers: int
    matches: int
    reason: str | None


def result_line(pair_id: object, result: Verification | str) -> PairResult:
    """The output object of one pair (a Verification, or a rejection reason string)."""
    if isinstance(result, str):
        return {'id': pair_id, 'accepted': False, 'T_match_query': None, 'covariance': None,
                'inliers': 0, 'matches': 0, 'reason': result}
    accepted = bool(result.accepted)
    pose = result.T_match_query if accepted else None
    cov = result.covariance if accepted else None
    return {
        'id': pair_id,
        'accepted': accepted,
        'T_match_query': None if pose is None else pose.tolist(),
        'covariance': None if cov is None else cov.ravel().tolist(),
        'inliers': int(result.inliers),
        'matches': int(result.matches),
        'reason': result.reason,
    }


def verify_line(line: JsonDict, base: Path, config: VerifyConfig) -> PairResult:
    """Load, extract and verify one pairs line; any bad input becomes a rejection reason."""
    from dad_ros.errors import DadRosError
    from dad_ros.verify.estimate import verify
    from dad_ros.verify.features import extract_features
    from dad_ros.verify.io import load_pair

    pair_id = line.get('id')
    try:
        pair = load_pair(line, base)
        query = extract_features(pair.query_rgb, pair.query_depth, pair.intrinsics, config)
        match = extract_features(pair.match_rgb, pair.match_depth, pair.intrinsics, config)
    except DadRosError as err:
        return result_line(pair_id, str(err))
    return result_line(pair_id, verify(query, match, config))


def _run_pairs(args: argparse.Namespace, config: VerifyConfig) -> int:
    from tqdm import tqdm

    from dad_ros.errors import ConfigError
    from dad_ros.util import atomic_path
    from dad_ros.util.jsonl import read_text_lines
    from dad_ros.verify.io import PairInputError, parse_line

    pairs = Path(args.pairs)
    lines = read_text_lines(pairs, 'pairs file')  # a JsonLineError (DadRosError) names it
    if not args.out:
        raise ConfigError('--pairs needs --out RESULTS.jsonl')
    base = pairs.parent
    entries = [text for text in lines if text.strip()]
    accepted = 0
    with atomic_path(args.out) as tmp, open(tmp, 'w', encoding='utf-8') as handle:
        for text in tqdm(entries, desc='verify', unit='pair',
                         disable=args.no_progress or len(entries) < 2):
            try:
                line = parse_line(text)
            except PairInputError as err:
                out = result_line(None, str(err))
            else:
                out = verify_line(line, base, config)
            accepted += out['accepted']
            handle.write(json.dumps(out) + '\n')
    print(f'verified {len(entries)} pairs: {accepted} accepted, {len(entries) - accepted} '
          f'rejected -> {args.out}', file=sys.stderr)
    return 0


def run(args: argparse.Namespace) -> int:
    """Verify a pairs file or one pair."""
    from dad_ros.errors import ConfigError

    config = _config(args.config)
    if args.pairs:
        return _run_pairs(args, config)
    names = ('query_rgb', 'query_depth', 'match_rgb', 'match_depth', 'fx', 'fy', 'cx', 'cy')
    missing = [f'--{n.replace("_", "-")}' for n in names if getattr(args, n) is None]
    if missing:
        raise ConfigError(f'give --pairs, or one pair with {", ".join(missing)}')
    line = {name: getattr(args, name) for name in names}
    line['id'] = args.id
    line['depth_scale'] = args.depth_scale
    out = verify_line(line, Path.cwd(), config)
    print(json.dumps(out))
    return 0
