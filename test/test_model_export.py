"""Exportable encoder: trace and torch.export of the position embedding, dynamic batch."""

from __future__ import annotations

import warnings

import pytest
import torch

from dad_ros.model import build_model, interpolate_pos_embed
from dad_ros.model.export import HeadsNet, export_heads


@pytest.fixture(scope='module')
def model():
    m = build_model('tiny', seed=8)
    with torch.no_grad():
        m.alpha.fill_(0.5)
    return m


def inputs(batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(batch, 3, 126, 154, generator=gen), torch.rand(batch, 1, 126, 154,
                                                                      generator=gen)


def test_interpolation_with_a_given_grid_side_is_the_same(model) -> None:
    pe = model.backbone.pos_embed.detach()
    side = model.config.pos_grid
    for h0, w0 in ((9, 11), (37, 37), (5, 5)):
        assert torch.equal(interpolate_pos_embed(pe, h0, w0, h0 == w0, side),
                           interpolate_pos_embed(pe, h0, w0, h0 == w0))


def test_trace_records_the_interpolation_and_keeps_batch_dynamic(model) -> None:
    vit = model.backbone
    vit._pe_cache.clear()
    rgb, _ = inputs(2)
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')  # torch.jit.trace itself is deprecated
        with torch.no_grad():
            traced = torch.jit.trace(vit, (rgb,), check_trace=False)
    assert not vit._pe_cache  # the cache (data_ptr) was bypassed while tracing
    assert 'upsample_bicubic2d' in str(traced.graph)
    other, _ = inputs(5, seed=1)
    with torch.no_grad():
        got, want = traced(other), vit(other)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])


@pytest.mark.parametrize('kind', ['teacher', 'student'])
def test_export_heads_with_dynamic_batch_matches_eager(model, kind: str) -> None:
    program = export_heads(model, kind, (126, 154))
    graph = str(program.graph)
    assert 'upsample_bicubic2d' in graph  # position embedding interpolated inside the graph
    rgb, depth = inputs(3, seed=2)
    args = (rgb,) if kind == 'teacher' else (rgb, depth)
    with torch.no_grad():
        got = program.module()(*args)
        want = HeadsNet(model, kind)(*args)
    assert all(torch.equal(g, w) for g, w in zip(got, want, strict=True))
    with torch.inference_mode():
        desc = model.aggregator.combine(*got)
        ref = model.teacher(rgb) if kind == 'teacher' else model.student(rgb, depth)
    assert torch.equal(desc, ref)


def test_position_cache_is_bypassed_while_compiling(model, monkeypatch) -> None:
    vit = model.backbone
    vit._pe_cache.clear()
    monkeypatch.setattr(torch.compiler, 'is_compiling', lambda: True)
    with torch.no_grad():
        first = vit.position_embedding(126, 154)
        second = vit.position_embedding(126, 154)
    assert not vit._pe_cache and first is not second
    assert torch.equal(first, second)
