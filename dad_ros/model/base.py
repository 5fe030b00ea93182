"""The base (teacher) model of a run: an official SALAD file or a seeded random preset.

Training and evaluation both start from it, so it lives with the model rather than with either.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from dad_ros.errors import CheckpointError
from dad_ros.model.checkpoint import fingerprint, load_salad
from dad_ros.model.dad import DadModel
from dad_ros.model.presets import PRESETS, build_model


def load_base(spec: str, seed: int = 0, device: str = 'cpu', dropout: float | None = None
              ) -> DadModel:
    """Load `spec` as a SALAD checkpoint, or build the preset it names with random weights.

    A file wins over a preset of the same name. A preset base is reproducible from its name and
    seed (its fingerprint identifies it in DAD checkpoints like a file's does).

    Args:
        spec: path of a SALAD checkpoint, or a preset name such as 'tiny'.
        seed: seed of a preset's random weights.
        device: where the model lives.
        dropout: SALAD dropout (None: the checkpoint loader's / preset's default).

    Returns:
        A DadModel in eval mode with `base_fingerprint` set.

    Raises:
        CheckpointError: neither a readable checkpoint nor a preset name.

    """
    path = Path(spec)
    if path.exists():
        if dropout is None:
            return load_salad(path, device)
        return load_salad(path, device, dropout=dropout)
    if spec in PRESETS:
        config = PRESETS[spec]
        if dropout is not None:
            config = dataclasses.replace(config, dropout=dropout)
        model = build_model(config, seed=seed)
        model.base_fingerprint = fingerprint(model)
        return model.to(device)
    msg = (f'base model {spec!r} is neither an existing checkpoint file nor a preset '
           f'({", ".join(PRESETS)})')
    raise CheckpointError(msg)
