"""Parity with the authors' Depth Anything V2 code, through a committed fixture.

test/data/dav2_parity.npz was made by running the authors' code (DepthAnything/
Depth-Anything-V2 @ a561b849) on a seeded tiny model:

    .venv/bin/python bench/dav2_parity.py --reference-repo PATH --models tiny --images 1 \
        --no-bf16 --write-fixture test/data/dav2_parity.npz

It holds the model's weights (`random_state('tiny', seed=7, half_exact=True)`, float16-exact),
five small images (2 x 5 and 2 x 3 are size-rule ties at 518 and 266, 37 x 37 becomes the
unresampled 518 x 518 grid), their network inputs (shape, per-channel sums, every 29th pixel)
and their relative and metric (max depth 20) outputs at input sizes 518 and 266.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from dad_ros.depth import DepthEstimator, load_dav2
from dad_ros.depth.model import random_state

FIXTURE = Path(__file__).parent / 'data' / 'dav2_parity.npz'
BAR = 1e-5


@pytest.fixture(scope='module')
def data() -> dict[str, np.ndarray]:
    with np.load(FIXTURE) as npz:
        return {k: npz[k] for k in npz.files}


@pytest.fixture(scope='module')
def meta(data) -> dict[str, Any]:
    return json.loads(str(data['meta']))


@pytest.fixture(scope='module')
def weights(data, tmp_path_factory) -> Path:
    state = {k[len('weight.'):]: torch.from_numpy(v.astype(np.float32))
             for k, v in data.items() if k.startswith('weight.')}
    path = tmp_path_factory.mktemp('parity') / 'tiny.pth'
    torch.save(state, path)
    return path


def test_fixture_weights_are_the_documented_seeded_model(data, meta) -> None:
    assert meta['encoder'] == 'tiny' and meta['seed'] == 7
    expected = random_state('tiny', seed=7, half_exact=True)
    stored = {k[len('weight.'):]: v for k, v in data.items() if k.startswith('weight.')}
    assert set(stored) == set(expected)
    for key, value in expected.items():
        np.testing.assert_array_equal(stored[key].astype(np.float32), value.numpy())


@pytest.mark.parametrize('size', [518, 266])
def test_network_input_matches_the_authors(data, meta, weights, size) -> None:
    estimator = DepthEstimator(load_dav2(weights, 'relative'), size)
    stride = int(meta['stride'])
    for i in range(int(meta['images'])):
        x = estimator.prepare(data[f'image.{i}'])
        assert x.shape == tuple(data[f'input_shape.{i}.{size}'])
        np.testing.assert_allclose(x[:, ::stride, ::stride], data[f'input_sample.{i}.{size}'],
                                   rtol=0, atol=1e-6)
        sums = x.astype(np.float64).sum(axis=(1, 2))
        np.testing.assert_allclose(sums, data[f'input_sum.{i}.{size}'], rtol=0,
                                   atol=1e-6 * x[0].size)


@pytest.mark.parametrize('kind', ['relative', 'metric'])
@pytest.mark.parametrize('size', [518, 266])
def test_output_matches_the_authors(data, meta, weights, kind, size) -> None:
    max_depth = float(meta['max_depth']) if kind == 'metric' else None
    estimator = DepthEstimator(load_dav2(weights, kind, max_depth), size)
    for i in range(int(meta['images'])):
        ref = data[f'output.{kind}.{i}.{size}']
        out = estimator.infer(data[f'image.{i}'])
        assert out.shape == ref.shape and out.dtype == np.float32
        rel = np.abs(out - ref).max() / np.abs(ref).max()
        assert rel <= BAR, f'image {i}: max relative error {rel:.2e}'
