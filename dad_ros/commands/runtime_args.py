"""The inference flags `embed` and `eval` share: --precision, --backend, --threads, caches.

Declared without importing torch (the parser is built before the thread policy runs); the
choices are `dad_ros.defaults`' (also the node's `precision` and `backend` parameters), checked
against `dad_ros.model.precision.PRECISIONS` and `dad_ros.model.runtime.BACKENDS` by the tests.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from dad_ros.defaults import BACKENDS as BACKEND_CHOICES
from dad_ros.defaults import PRECISIONS as PRECISION_CHOICES

if TYPE_CHECKING:
    from dad_ros.model.dad import DadModel
    from dad_ros.model.runtime import Encoder

#: A parser or one of its argument groups (both take `add_argument`).
ArgumentTarget = argparse.ArgumentParser | argparse._ArgumentGroup


def add_runtime_arguments(parser: ArgumentTarget) -> None:
    """Declare the flags on a parser or argument group."""
    parser.add_argument('--precision', choices=PRECISION_CHOICES, default='auto',
                        help='encoder number format: auto = bf16 on CPUs with AVX-512 BF16 or '
                        'AMX and on GPUs with bf16, else fp32; fp16 only on devices with fast '
                        'fp16 (reference figures use fp32)')
    parser.add_argument('--backend', choices=BACKEND_CHOICES, default='auto',
                        help='encoder runtime: auto = by CPU kind and load (torch bf16 with '
                        'bf16 units, OpenVINO fp32 on AVX2 where installed, else torch; '
                        'docs/model.md); openvino needs the dad_ros[openvino] extra and the '
                        'CPU, onnxruntime the dad_ros[onnx] extra')
    parser.add_argument('--ort-providers', default='', metavar='P1,P2',
                        help='onnxruntime execution providers in order, e.g. '
                        'TensorrtExecutionProvider,CPUExecutionProvider (empty: the best '
                        'installed)')
    parser.add_argument('--threads', type=int, default=0, metavar='N',
                        help='CPU threads for torch and openvino (0: every core, with the '
                        'passive OpenMP wait policy; see docs/model.md)')
    parser.add_argument('--ov-cache', type=Path, default=None, metavar='DIR',
                        help='where openvino conversions and onnxruntime exports are kept '
                        '(default: $XDG_CACHE_HOME/dad_ros/openvino and .../onnx)')


def check_runtime_arguments(args: argparse.Namespace) -> None:
    """Refuse values argparse cannot (negative thread counts)."""
    from dad_ros.errors import ConfigError

    if args.threads < 0:
        msg = f'--threads must be >= 0, got {args.threads}'
        raise ConfigError(msg)


def encoder_from_args(model: DadModel, args: argparse.Namespace) -> Encoder:
    """An `Encoder` for a loaded model with the flags' precision, backend and threads."""
    from dad_ros.model.runtime import Encoder

    return Encoder(model, precision=args.precision, backend=args.backend,
                   num_threads=args.threads, cache_dir=args.ov_cache, log=print,
                   providers=getattr(args, 'ort_providers', ''))
