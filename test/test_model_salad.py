"""SALAD aggregator: Sinkhorn mass, descriptor layout, and an independent float64 reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dad_ros.errors import ModelConfigError
from dad_ros.model import Salad, build_model, log_sinkhorn_dustbin


@settings(max_examples=40, deadline=None)
@given(m=st.integers(1, 12), extra=st.integers(1, 60), batch=st.integers(1, 3),
       scale=st.floats(0.0, 1.0), dust=st.floats(-3.0, 3.0), seed=st.integers(0, 2**16))
def test_sinkhorn_mass(m: int, extra: int, batch: int, scale: float, dust: float,
                       seed: int) -> None:
    n = m + extra
    gen = torch.Generator().manual_seed(seed)
    scores = torch.randn(batch, m, n, generator=gen) * scale
    plan = log_sinkhorn_dustbin(scores, dust).exp()
    assert plan.shape == (batch, m + 1, n)
    # The last update normalises columns: every patch distributes exactly one unit.
    torch.testing.assert_close(plan.sum(1), torch.ones(batch, n), atol=2e-5, rtol=0)
    # Three iterations leave the rows close to their marginals: dustbin n - m, clusters 1.
    dustbin = plan[:, -1].sum(-1)
    assert torch.all((dustbin - (n - m)).abs() <= 0.05 * (n - m))
    assert torch.all((plan[:, :-1].sum(-1) - 1).abs() < 0.1)
    converged = log_sinkhorn_dustbin(scores, dust, iters=200).exp()
    torch.testing.assert_close(converged[:, -1].sum(-1), torch.full((batch,), float(n - m)),
                               rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize(('m', 'n'), [(8, 8), (8, 4), (64, 64)])
def test_sinkhorn_refuses_too_few_patches(m: int, n: int) -> None:
    with pytest.raises(ModelConfigError, match=f'got {n} patches for {m} clusters'):
        log_sinkhorn_dustbin(torch.zeros(1, m, n), 1.0)


def test_aggregator_refuses_too_few_patches() -> None:
    model = build_model('tiny', seed=0)
    with pytest.raises(ModelConfigError, match='more patches than clusters'):
        model.teacher(torch.zeros(1, 3, 28, 56))  # 2 x 4 = 8 patches, 8 clusters


@pytest.fixture(scope='module')
def tiny():
    return build_model('tiny', seed=3)


@pytest.fixture(scope='module')
def images() -> torch.Tensor:
    return torch.randn(3, 3, 126, 154, generator=torch.Generator().manual_seed(5))


def test_descriptor_layout_block_norms(tiny, images) -> None:
    cfg = tiny.config
    desc = tiny.teacher(images)
    assert desc.dtype == torch.float32 and desc.shape == (3, cfg.descriptor_dim)
    torch.testing.assert_close(desc.norm(dim=1), torch.ones(3))
    expected = 1 / math.sqrt(cfg.num_clusters + 1)
    torch.testing.assert_close(desc[:, :cfg.token_dim].norm(dim=1), torch.full((3,), expected))
    clusters = desc[:, cfg.token_dim:].reshape(3, cfg.cluster_dim, cfg.num_clusters)
    torch.testing.assert_close(clusters.norm(dim=1), torch.full((3, cfg.num_clusters), expected))


def test_batch_of_one_equals_batched(tiny, images) -> None:
    batched = tiny.teacher(images)
    single = torch.cat([tiny.teacher(images[i:i + 1]) for i in range(3)])
    torch.testing.assert_close(single, batched, atol=2e-6, rtol=0)


def test_eval_is_deterministic_and_train_mode_uses_dropout(images) -> None:
    model = build_model('tiny', seed=3)
    torch.testing.assert_close(model.teacher(images), model.teacher(images), atol=0, rtol=0)
    model.train()
    torch.manual_seed(0)
    first = model.teacher(images)
    second = model.teacher(images)
    assert (first - second).abs().max() > 1e-4


def test_dust_bin_value_does_not_change_the_descriptor(tiny, images) -> None:
    """Addendum: the constant dustbin row is cancelled by the first row normalisation."""
    before = tiny.teacher(images)
    model = build_model('tiny', seed=3)
    with torch.no_grad():
        model.aggregator.dust_bin.fill_(-4.0)
    torch.testing.assert_close(model.teacher(images), before, atol=1e-6, rtol=0)


def _mlp_1x1(x: np.ndarray, first, last) -> np.ndarray:
    """conv1x1 -> ReLU -> conv1x1 on [D, n] columns, float64."""
    w1 = first.weight.detach().double().numpy().reshape(first.weight.shape[0], -1)
    w2 = last.weight.detach().double().numpy().reshape(last.weight.shape[0], -1)
    b1 = first.bias.detach().double().numpy()[:, None]
    b2 = last.bias.detach().double().numpy()[:, None]
    return w2 @ np.maximum(w1 @ x + b1, 0) + b2


def reference_salad(agg: Salad, feats: torch.Tensor, token: torch.Tensor) -> np.ndarray:
    """Straight from the spec's formulas, in float64 with explicit loops."""
    out = []
    m, dim, g = agg.num_clusters, agg.cluster_dim, agg.token_dim
    for b in range(feats.shape[0]):
        x = feats[b].detach().double().numpy().reshape(feats.shape[1], -1)
        n = x.shape[1]
        fr = _mlp_1x1(x, agg.cluster_features[0], agg.cluster_features[3])  # [l, n]
        s = _mlp_1x1(x, agg.score[0], agg.score[3])  # [m, n]
        t = token[b].detach().double().numpy()[:, None]
        gl = _mlp_1x1(t, agg.token_features[0], agg.token_features[2])[:, 0]
        z = np.vstack([s, np.full((1, n), agg.dust_bin.item())])
        log_a = [-math.log(m + n)] * m + [-math.log(m + n) + math.log(n - m)]
        log_b = [-math.log(m + n)] * n
        u, v = [0.0] * (m + 1), [0.0] * n
        for _ in range(3):
            for r in range(m + 1):
                u[r] = log_a[r] - math.log(sum(math.exp(z[r, j] + v[j]) for j in range(n)))
            for j in range(n):
                v[j] = log_b[j] - math.log(sum(math.exp(z[r, j] + u[r]) for r in range(m + 1)))
        p = np.array([[math.exp(z[r, j] + u[r] + v[j] + math.log(m + n)) for j in range(n)]
                      for r in range(m)])
        vmat = np.einsum('ci,ki->ck', fr, p)
        vmat /= np.linalg.norm(vmat, axis=0, keepdims=True)
        desc = np.zeros(g + m * dim)
        desc[:g] = gl / np.linalg.norm(gl)
        for c in range(dim):
            for k in range(m):
                desc[g + c * m + k] = vmat[c, k]
        out.append(desc / np.linalg.norm(desc))
    return np.stack(out)


def test_matches_independent_reference(tiny, images) -> None:
    feats, cls = tiny.backbone(images)
    got = tiny.aggregator(feats, cls).detach().double().numpy()
    ref = reference_salad(tiny.aggregator, feats, cls)
    np.testing.assert_allclose(got, ref, atol=1e-6, rtol=0)


def test_float64_model_agrees_with_float32(tiny, images) -> None:
    model64 = build_model('tiny', seed=3).double()
    got = model64.teacher(images.double())
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, tiny.teacher(images), atol=2e-6, rtol=0)
