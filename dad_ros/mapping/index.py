"""faiss search structures over the stored descriptors.

The index is only an accelerator: the database is the truth and every index can be rebuilt from
it. Small maps use an exact inner-product scan. Large maps use an approximate index over
PCA-reduced descriptors (HNSW graph or a flat scan of the reduced codes) whose shortlist is
ALWAYS re-ranked exactly against the stored float32 descriptors, so reported scores are exact
cosine similarities and only the shortlist can differ from exact search.

PCA in faiss centres the data, so reduced vectors are compared with L2 distance, which ranks like
the inner product of the original unit vectors (|x - q|^2 = 2 - 2 x.q).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Protocol, cast

import faiss
import numpy as np
import numpy.typing as npt

from dad_ros.mapping.errors import MapCorruptError, MapError
from dad_ros.util import atomic_path
from dad_ros.util.jsontypes import JsonDict

#: int64 [n] map ids, float32 [n, d] descriptors (or codes, scores).
Ids = npt.NDArray[np.int64]
Vectors = npt.NDArray[np.float32]

INDEX_NAME = 'index.faiss'
METHODS = ('pca-sq8', 'pca-flat', 'hnsw')


class _RemoveIds(Protocol):
    """faiss' Python ``remove_ids`` takes an id array (its stubs name the C++ IDSelector)."""

    def remove_ids(self, ids: npt.NDArray[np.int64]) -> int: ...  # noqa: D102


class _Hnsw(Protocol):
    """The faiss HNSW graph settings used here (``nb_neighbors`` is not in faiss' stubs)."""

    efSearch: int  # noqa: N815 (faiss' name)

    def nb_neighbors(self, layer_no: int) -> int: ...  # noqa: D102


class _SimdKernels(Protocol):
    """faiss' SIMD helper used by ``row_dots`` (not in faiss' stubs; arguments are swig_ptr)."""

    def fvec_inner_products_ny(self, out: object, x: object, y: object, d: int,  # noqa: D102
                               ny: int) -> None: ...


def _remove_ids(index: faiss.IndexIDMap, ids: npt.NDArray[np.int64]) -> None:
    cast(_RemoveIds, index).remove_ids(ids)


def _setting(name: str, value: object) -> int | str | None:
    """One stored index setting, checked for the type its field has."""
    if name == 'method':
        if isinstance(value, str):
            return value
    elif isinstance(value, int) and not isinstance(value, bool):
        return value
    elif name == 'approximate_above' and value is None:
        return None
    kind = 'a string' if name == 'method' else 'an integer'
    msg = f'index setting {name} must be {kind}, not {value!r}'
    raise MapError(msg)


@dataclass(frozen=True)
class IndexConfig:
    """How a map searches; none of it changes what is stored.

    Attributes:
        approximate_above: switch from the exact scan to the approximate index once the map
            holds this many keyframes (None: always exact).
        method: approximate structure over PCA codes: 'pca-sq8' (exhaustive scan of 8-bit
            codes), 'pca-flat' (exhaustive scan of float codes) or 'hnsw' (graph).
        pca_dim: reduced dimension of the approximate codes.
        hnsw_m: HNSW graph degree.
        ef_construction: HNSW build-time beam width.
        ef_search: HNSW query-time beam width (raised to the shortlist size when smaller).
        rerank: shortlist size re-ranked exactly against the stored descriptors.
        train_size: descriptors sampled to fit the PCA.
        threads: faiss OpenMP threads (None: leave faiss' default).

    """

    approximate_above: int | None = 10000
    method: str = 'pca-sq8'
    pca_dim: int = 128
    hnsw_m: int = 32
    ef_construction: int = 80
    ef_search: int = 128
    rerank: int = 64
    train_size: int = 2048
    threads: int | None = None

    #: Settings stored in the manifest (``threads`` is a property of the process, not the map).
    STORED: ClassVar[tuple[str, ...]] = ('approximate_above', 'method', 'pca_dim', 'hnsw_m',
                                         'ef_construction', 'ef_search', 'rerank', 'train_size')

    def wants_approximate(self, count: int) -> bool:
        """Tell whether a map of ``count`` keyframes searches with the approximate index.

        The one place the threshold is read: building, adding, removing, compacting and the
        statistics all ask here.
        """
        return self.approximate_above is not None and count >= self.approximate_above

    def to_dict(self) -> JsonDict:
        """Return the settings worth keeping with the map."""
        return {name: getattr(self, name) for name in self.STORED}

    @classmethod
    def from_dict(cls, values: Mapping[str, object], threads: int | None = None) -> IndexConfig:
        """Rebuild settings read from a manifest; unknown keys are ignored (newer writers)."""
        settings = {k: _setting(k, v) for k, v in values.items() if k in cls.STORED}
        # Each value has its field's type now (_setting); mypy cannot tie keys to fields.
        return cls(**settings, threads=threads)  # type: ignore[arg-type]

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            msg = f'index method must be one of {METHODS}, not {self.method!r}'
            raise MapError(msg)
        for name in ('pca_dim', 'hnsw_m', 'ef_construction', 'ef_search', 'rerank',
                     'train_size'):
            if int(getattr(self, name)) < 1:
                msg = f'index setting {name} must be at least 1, not {getattr(self, name)}'
                raise MapError(msg)
        if self.approximate_above is not None and self.approximate_above < 1:
            msg = f'approximate_above must be positive or None, not {self.approximate_above}'
            raise MapError(msg)


class ExactIndex:
    """Exhaustive inner-product search over every descriptor kept in memory."""

    kind = 'exact'
    persistent = False

    def __init__(self, dim: int) -> None:
        self.dim = dim
        self.index = faiss.IndexIDMap2(faiss.IndexFlatIP(dim))

    def __len__(self) -> int:
        return int(self.index.ntotal)

    def add(self, ids: Ids, vecs: Vectors) -> None:
        """Add float32 [n, dim] descriptors under int64 ids."""
        self.index.add_with_ids(np.ascontiguousarray(vecs, dtype=np.float32),
                                np.ascontiguousarray(ids, dtype=np.int64))

    def remove(self, ids: Ids) -> None:
        """Forget these ids."""
        _remove_ids(self.index, np.ascontiguousarray(ids, dtype=np.int64))

    def search(self, queries: Vectors, n: int) -> tuple[Vectors, Ids]:
        """Top-n (scores [q, n], ids [q, n]); missing slots have id -1."""
        return self.index.search(np.ascontiguousarray(queries, dtype=np.float32), n)

    def ids(self) -> Ids:
        """Every id held."""
        return faiss.vector_to_array(self.index.id_map).astype(np.int64)

    def nbytes(self) -> int:
        """Approximate memory the index holds."""
        return len(self) * (4 * self.dim + 8)


def fit_pca(sample: Vectors, out_dim: int, seed: int = 0) -> tuple[Vectors, Vectors]:
    """Principal axes of ``sample`` [n, d]: (components [out_dim, d], mean [d]).

    Uses a randomised range finder with one power iteration (Halko et al. 2011) when only a
    few hundred of thousands of axes are wanted: on 2k x 8448 samples that is a few
    matrix products instead of a full eigendecomposition (seconds instead of tens of
    seconds); small problems use an exact SVD.
    """
    x = np.asarray(sample, dtype=np.float32)
    mean = x.mean(axis=0)
    xc = x - mean
    n, d = xc.shape
    out_dim = max(1, min(out_dim, n, d))
    width = out_dim + 32
    if width >= min(n, d):
        _, _, vt = np.linalg.svd(xc.astype(np.float64), full_matrices=False)
        components = vt[:out_dim]
    else:
        rng = np.random.default_rng(seed)
        basis, _ = np.linalg.qr(xc @ rng.standard_normal((d, width), dtype=np.float32))
        basis, _ = np.linalg.qr(xc @ (xc.T @ basis))
        _, _, vt = np.linalg.svd((basis.T @ xc).astype(np.float64), full_matrices=False)
        components = vt[:out_dim]
    return np.ascontiguousarray(components, dtype=np.float32), mean.astype(np.float32)


class ApproximateIndex:
    """PCA-reduced codes scanned exhaustively (8-bit or float) or through an HNSW graph.

    It only proposes a shortlist; the map re-ranks it exactly. Stored as
    ``IndexIDMap(IndexPreTransform(LinearTransform, inner))`` so one faiss file holds the
    projection, the codes and the ids. Vectors are projected with numpy/faiss kernels and
    handed to the inner index directly (faiss' single-vector transform is several times slower).

    Methods: 'pca-sq8' (default: exhaustive scan of 8-bit codes, cheap, order-independent,
    supports removal), 'pca-flat' (float codes), 'hnsw' (graph; fastest on a shuffled bulk
    build, but keyframes arriving one by one in trajectory order make a poor graph, see
    docs/map.md).
    """

    persistent = True

    def __init__(self, index: faiss.IndexIDMap, dim: int, owner: object = None) -> None:
        # ``owner`` is the wrapper that owns the C++ object; downcast views do not, so it must
        # outlive them or faiss frees the index under our feet. The downcast views' classes
        # are only known at run time: checked here (``train`` and ``load`` build them so).
        self._owner = owner
        self.index = index
        self.dim = dim
        pre = faiss.downcast_index(index.index)
        transform = (faiss.downcast_VectorTransform(pre.chain.at(0))
                     if isinstance(pre, faiss.IndexPreTransform) else None)
        if not isinstance(pre, faiss.IndexPreTransform) or not isinstance(
                transform, faiss.LinearTransform):
            msg = 'not a dad_ros approximate index: IDMap(PreTransform(LinearTransform, ...))'
            raise MapCorruptError(msg)
        self._pre = pre
        self._inner = faiss.downcast_index(pre.index)
        self._hnsw = (cast(_Hnsw, self._inner.hnsw)
                      if isinstance(self._inner, faiss.IndexHNSW) else None)
        self.reduced_dim = int(self._inner.d)
        self._matrix = faiss.vector_to_array(transform.A).reshape(self.reduced_dim, dim)
        self._offset = faiss.vector_to_array(transform.b)
        self._ids = faiss.vector_to_array(index.id_map).astype(np.int64)
        if isinstance(self._inner, faiss.IndexHNSW):
            self.kind = 'hnsw'
        elif isinstance(self._inner, faiss.IndexScalarQuantizer):
            self.kind = 'pca-sq8'
        else:
            self.kind = 'pca-flat'

    @classmethod
    def train(cls, config: IndexConfig, dim: int, sample: Vectors) -> ApproximateIndex:
        """Fit the PCA (and the 8-bit ranges) on ``sample`` [n, dim]; return an empty index."""
        components, mean = fit_pca(sample, config.pca_dim)
        reduced = len(components)
        transform = faiss.LinearTransform(dim, reduced, True)
        faiss.copy_array_to_vector(components.ravel(), transform.A)
        faiss.copy_array_to_vector(-(components @ mean), transform.b)
        transform.is_trained = True
        inner: faiss.Index
        if config.method == 'hnsw':
            graph = faiss.IndexHNSWFlat(reduced, config.hnsw_m)
            graph.hnsw.efConstruction = config.ef_construction
            inner = graph
        elif config.method == 'pca-sq8':
            inner = faiss.IndexScalarQuantizer(reduced, faiss.ScalarQuantizer.QT_8bit)
            codes = (np.asarray(sample, dtype=np.float32) - mean) @ components.T
            inner.train(np.ascontiguousarray(codes, dtype=np.float32))
        else:
            inner = faiss.IndexFlatL2(reduced)
        pre = faiss.IndexPreTransform(transform, inner)
        index = faiss.IndexIDMap(pre)
        # Python built these pieces, so Python must keep them alive for the index's lifetime.
        return cls(index, dim, owner=(transform, inner, pre))

    def matches(self, config: IndexConfig) -> bool:
        """Tell whether this index was built with the settings ``config`` asks for."""
        return (self.kind == config.method
                and self.reduced_dim == max(1, min(config.pca_dim, self.dim))
                and (self._hnsw is None or self._hnsw.nb_neighbors(1) == config.hnsw_m))

    def __len__(self) -> int:
        return int(self.index.ntotal)

    def add(self, ids: Ids, vecs: Vectors, shuffle: bool = False) -> None:
        """Add float32 [n, dim] descriptors under int64 ids (one batch: one graph insert).

        ``shuffle`` inserts a bulk build in random order: HNSW built from trajectory-ordered
        data (neighbours arriving together) has a much worse graph.
        """
        self.add_codes(ids, self.project(np.asarray(vecs, dtype=np.float32)), shuffle)

    def add_codes(self, ids: Ids, codes: Vectors, shuffle: bool = False) -> None:
        """Add already projected [n, reduced_dim] codes (see ``add``)."""
        ids = np.ascontiguousarray(ids, dtype=np.int64)
        codes = np.ascontiguousarray(codes, dtype=np.float32)
        if shuffle and len(ids) > 1:
            order = np.random.default_rng(len(self)).permutation(len(ids))
            ids, codes = ids[order], np.ascontiguousarray(codes[order])
        self._inner.add(codes)
        id_map = self.index.id_map
        for key in ids.tolist():
            id_map.push_back(key)
        self._pre.ntotal = self._inner.ntotal
        self.index.ntotal = self._inner.ntotal
        self._ids = np.concatenate([self._ids, ids])

    @property
    def removable(self) -> bool:
        """HNSW graphs cannot drop entries; the map rebuilds them instead."""
        return self.kind != 'hnsw'

    def remove(self, ids: Ids) -> None:
        """Forget these ids (scanned codes only)."""
        _remove_ids(self.index, np.ascontiguousarray(ids, dtype=np.int64))
        self._ids = faiss.vector_to_array(self.index.id_map).astype(np.int64)

    def project(self, queries: Vectors) -> Vectors:
        """Reduce [q, dim] queries to [q, reduced_dim] codes."""
        if len(queries) == 1:
            return (row_dots(self._matrix, queries[0]) + self._offset)[None]
        return np.ascontiguousarray(queries @ self._matrix.T + self._offset, dtype=np.float32)

    def shortlist(self, queries: Vectors, n: int, ef_search: int) -> Ids:
        """Ids [q, n] of the approximate nearest neighbours (-1 where fewer exist)."""
        n = max(1, min(n, len(self)))
        if self._hnsw is not None:
            self._hnsw.efSearch = max(ef_search, n)
        _, positions = self._inner.search(self.project(queries), n)
        return np.where(positions >= 0, self._ids[np.maximum(positions, 0)], -1)

    def ids(self) -> Ids:
        """Every id held."""
        return self._ids.copy()

    def nbytes(self) -> int:
        """Approximate memory the index holds (codes, graph links, ids, PCA matrix)."""
        per = (1 if self.kind == 'pca-sq8' else 4) * self.reduced_dim + 8
        if self._hnsw is not None:
            # Level-0 links (2M ints) plus the few upper levels (about 1/M of the nodes).
            per += int(4 * self._hnsw.nb_neighbors(0) * 1.1)
        return len(self) * per + 4 * self.dim * (self.reduced_dim + 1)

    def save(self, path: Path) -> None:
        """Write atomically (``dad_ros.util.atomic_path``): ``path`` is old or new, never half."""
        try:
            with atomic_path(path) as tmp:
                faiss.write_index(self.index, str(tmp))
        except (OSError, RuntimeError) as err:
            msg = f'cannot write map index {path}: {err}'
            raise MapError(msg) from None

    @classmethod
    def load(cls, path: Path, dim: int) -> ApproximateIndex:
        """Read an index written by ``save``; a damaged file raises MapCorruptError naming it."""
        try:
            raw = faiss.read_index(str(path))
        except RuntimeError as err:
            first = str(err).strip().splitlines()[-1] if str(err).strip() else 'read error'
            msg = (f'map index {path} is corrupt or truncated ({first}); rebuild it from the '
                   f'database with `dad_ros map compact {path.parent}`')
            raise MapCorruptError(msg) from None
        index = faiss.downcast_index(raw)
        ok = False
        if isinstance(index, faiss.IndexIDMap):
            pre = faiss.downcast_index(index.index)
            ok = (isinstance(pre, faiss.IndexPreTransform) and pre.chain.size() == 1
                  and isinstance(faiss.downcast_VectorTransform(pre.chain.at(0)),
                                 faiss.LinearTransform))
        if not ok or not isinstance(index, faiss.IndexIDMap):
            msg = f'map index {path} is not a dad_ros approximate index'
            raise MapCorruptError(msg)
        if int(index.d) != dim:
            msg = f'map index {path} holds {index.d}-d vectors but the map is {dim}-d'
            raise MapCorruptError(msg)
        return cls(index, dim, owner=raw)


def row_dots(rows: Vectors, vector: Vectors) -> Vectors:
    """``rows @ vector`` for one query with faiss' single-threaded SIMD kernel.

    A BLAS matrix-vector product spawns threads; on a busy 2-core robot computer their
    hand-offs cost milliseconds per call, far more than the arithmetic.
    """
    rows = np.ascontiguousarray(rows, dtype=np.float32)
    vector = np.ascontiguousarray(vector, dtype=np.float32)
    out = np.empty(len(rows), dtype=np.float32)
    if len(rows):
        kernels = cast(_SimdKernels, faiss)  # the SIMD helpers are not in faiss' type stubs
        kernels.fvec_inner_products_ny(faiss.swig_ptr(out), faiss.swig_ptr(vector),
                                       faiss.swig_ptr(rows), rows.shape[1], len(rows))
    return out


def set_threads(threads: int | None) -> None:
    """Limit faiss' OpenMP threads so it does not fight torch for the cores."""
    if threads is not None:
        faiss.omp_set_num_threads(int(threads))
