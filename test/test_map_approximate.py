"""The approximate path: PCA codes + HNSW or flat scan, always re-ranked exactly."""

from __future__ import annotations

import numpy as np
import pytest
from test_map_helpers import DIM, approx_options, descriptors, noisy

from dad_ros.mapping import DescriptorMap, IndexConfig, MapError
from dad_ros.mapping.index import INDEX_NAME, fit_pca


@pytest.mark.parametrize('method', ['pca-sq8', 'pca-flat', 'hnsw'])
def test_approximate_top1_agrees_with_exact(tmp_path, method) -> None:
    x = descriptors(600, seed=3)
    q = noisy(x[::6], scale=0.1, seed=4)
    exact_top = np.argmax(q @ x.T, axis=1) + 1
    with DescriptorMap.open(tmp_path / 'map', dim=DIM,
                            options=approx_options(method, threshold=100)) as m:
        m.add_many(x, np.arange(600.0))
        assert m.index_kind == method
        results = [m.search(v, 5) for v in q]
    agree = np.mean([r[0].id == t for r, t in zip(results, exact_top, strict=True)])
    assert agree >= 0.97
    for v, r in zip(q, results, strict=True):
        # Scores are exact cosines of the stored descriptors, not PCA approximations.
        np.testing.assert_allclose([m.score for m in r], x[[m.id - 1 for m in r]] @ v,
                                   atol=1e-5)


def test_rerank_fixes_pca_order(tmp_path) -> None:
    # Two stored vectors identical in the top principal axes, differing only in a residual
    # direction the PCA drops: only the exact re-rank can tell them apart.
    x = descriptors(300, seed=5)
    with DescriptorMap.open(tmp_path / 'map', dim=DIM,
                            options=approx_options('pca-flat', threshold=50, pca_dim=2)) as m:
        m.add_many(x, np.arange(300.0))
        hits = [m.search(v, 1)[0].id for v in x[::10]]
    assert hits == list(range(1, 301, 10))


def test_switches_at_threshold_and_back_after_reset(tmp_path) -> None:
    x = descriptors(80)
    path = tmp_path / 'map'
    with DescriptorMap.open(path, dim=DIM, options=approx_options(threshold=40)) as m:
        m.add_many(x[:39], np.arange(39.0))
        assert m.index_kind == 'exact' and not (path / INDEX_NAME).exists()
        m.add(x[39], 39.0)
        assert m.index_kind == 'hnsw' and (path / INDEX_NAME).exists()
        m.add_many(x[40:], np.arange(40.0, 80.0))
        assert m.search(x[70], 1)[0].id == 71
    with DescriptorMap.open(path, dim=DIM) as m:  # settings come back from the manifest
        assert m.config.approximate_above == 40 and m.index_kind == 'hnsw'
        m.reset()
        assert m.index_kind == 'exact' and not (path / INDEX_NAME).exists()


@pytest.mark.parametrize('method', ['pca-sq8', 'pca-flat', 'hnsw'])
def test_remove_on_approximate_index(tmp_path, method) -> None:
    x = descriptors(120)
    with DescriptorMap.open(tmp_path / 'map', dim=DIM,
                            options=approx_options(method, threshold=30)) as m:
        ids = m.add_many(x, np.arange(120.0))
        m.remove(ids[10:20])
        assert m.index_kind == method
        assert m.verify() == []
        for v in x[10:20]:
            assert all(r.id not in ids[10:20] for r in m.search(v, 5))
        m.remove(ids[20:])
        assert m.index_kind == 'exact'  # fell below the threshold


def test_changed_settings_rebuild_the_index(tmp_path) -> None:
    x = descriptors(100)
    path = tmp_path / 'map'
    with DescriptorMap.open(path, dim=DIM, options=approx_options(threshold=30)) as m:
        m.add_many(x, np.arange(100.0))
    with DescriptorMap.open(path, dim=DIM,
                            options=approx_options('pca-flat', threshold=30, pca_dim=8)) as m:
        assert m.index_kind == 'pca-flat' and m._search.structure.reduced_dim == 8
        assert m.verify() == []


def test_fit_pca_matches_exact_svd_subspace() -> None:
    x = descriptors(400, dim=64, latent=6, seed=2)
    comps, mean = fit_pca(x, 6)
    _, _, vt = np.linalg.svd(x - x.mean(0), full_matrices=False)
    np.testing.assert_allclose(mean, x.mean(0), atol=1e-6)
    # Same subspace: projecting the exact axes onto ours keeps (almost) all their length.
    kept = np.linalg.norm(vt[:6] @ comps.T, axis=1)
    assert np.all(kept > 0.98)
    np.testing.assert_allclose(np.linalg.norm(comps, axis=1), 1.0, atol=1e-5)


def test_fit_pca_randomised_branch_captures_the_energy() -> None:
    x = descriptors(300, dim=200, latent=5, seed=8)
    comps, mean = fit_pca(x, 5)  # 5 + 32 < 200: randomised range finder
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    ours = np.sum(((x - mean) @ comps.T) ** 2)
    assert ours >= 0.99 * np.sum(s[:5] ** 2)


@pytest.mark.parametrize('field, value', [('method', 'ivf'), ('rerank', 0),
                                          ('approximate_above', 0), ('pca_dim', -1)])
def test_bad_index_settings_are_refused(field, value) -> None:
    with pytest.raises(MapError, match=field if field != 'method' else 'method'):
        IndexConfig(**{field: value})


def test_filters_on_the_approximate_path_match_brute_force(tmp_path) -> None:
    x = descriptors(400, seed=11)
    with DescriptorMap.open(tmp_path / 'map', dim=DIM,
                            options=approx_options('pca-sq8', threshold=50, rerank=10)) as m:
        m.add_many(x, np.arange(400.0))
        q = x[390]
        # Its best matches are its own recent neighbours: all filtered out, so the search has
        # to widen well past the 10-entry shortlist.
        got = m.search(q, 3, max_stamp=150.0)
        brute = np.argsort(-(x[:151] @ q))[:3] + 1
        assert [r.id for r in got] == brute.tolist()
        assert all(r.stamp <= 150.0 for r in got)
