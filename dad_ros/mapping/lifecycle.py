"""The search index's life: exact or approximate, built, caught up, switched, saved.

The database is the truth; this keeps an accelerator in step with it. Small maps are searched
by an exact in-memory scan that is refilled from the database on every open. Once a map holds
``IndexConfig.approximate_above`` keyframes it switches to an approximate index that lives in
``index.faiss``: loaded on open when it agrees with the database, caught up when it is only
behind (a crash after some adds: ids only grow, so the index's largest id and count tell
exactly which records it lacks), rebuilt otherwise, also when the file is damaged (a warning;
read-only opens keep the rebuild in memory). Callers serialise access (the map's lock).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Collection
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from dad_ros.mapping.errors import MapCorruptError
from dad_ros.mapping.index import ApproximateIndex, ExactIndex, IndexConfig, row_dots, set_threads
from dad_ros.mapping.store import KeyframeStore

if TYPE_CHECKING:
    from dad_ros.mapping.records import IndexStats

LOG = logging.getLogger(__name__)

Ranked = list[list[tuple[int, float]]]


class SearchIndex:
    """The structure a map searches with, and every transition between its forms.

    Args:
        store: the database the index mirrors.
        config: search settings; ``wants_approximate`` decides exact vs approximate.
        path: where the approximate index is saved (``index.faiss``).
        writable: False never writes or deletes the index file.

    """

    def __init__(self, store: KeyframeStore, config: IndexConfig, path: Path,
                 writable: bool) -> None:
        self.store = store
        self.config = config
        self.path = path
        self.writable = writable
        self.structure: ExactIndex | ApproximateIndex = ExactIndex(store.dim)
        self._dirty = False
        set_threads(config.threads)

    @property
    def kind(self) -> str:
        """'exact', 'pca-sq8', 'pca-flat' or 'hnsw'."""
        return self.structure.kind

    def __len__(self) -> int:
        return len(self.structure)

    # -- building -------------------------------------------------------------------------

    def load(self, ids: Collection[int], use_stored: bool = True) -> None:
        """Bring the index in step with the database's ``ids``: load, catch up or rebuild."""
        if not self.config.wants_approximate(len(ids)):
            self._fill_exact(len(ids))
            self._drop_file()
            return
        if use_stored and self.path.exists():
            try:
                stored = ApproximateIndex.load(self.path, self.store.dim)
            except MapCorruptError as err:
                # The database is the truth: a damaged index only costs a rebuild (kept in
                # memory when the map is read-only, so nothing on disk changes).
                LOG.warning('%s; rebuilding it from the database%s', err,
                            '' if self.writable else ' in memory (read-only open)')
            else:
                if stored.matches(self.config) and self._catch_up(stored, ids):
                    return
                LOG.info('map index %s is stale or built with other settings; rebuilding',
                         self.path)
        self._train_approximate(ids)

    def rebuild(self, ids: Collection[int]) -> None:
        """Rebuild from the database whatever is stored (refits the PCA on current data)."""
        self.load(ids, use_stored=False)

    def _fill_exact(self, expected: int) -> None:
        exact = ExactIndex(self.store.dim)
        for ids, vecs in self.store.iter_vectors():
            exact.add(ids, vecs)
        if len(exact) != expected:
            msg = (f'map database {self.store.path} has {expected} keyframes but '
                   f'{len(exact)} descriptors')
            raise MapCorruptError(msg)
        self.structure = exact
        self._dirty = False

    def _catch_up(self, stored: ApproximateIndex, ids: Collection[int]) -> bool:
        """Append records newer than the stored index; False when it is not a prefix."""
        held = stored.ids()
        newest = int(held.max()) if len(held) else 0
        older = [k for k in ids if k <= newest]
        if len(older) != len(held) or not np.array_equal(np.sort(held), np.sort(older)):
            return False
        missing = sorted(k for k in ids if k > newest)
        self.structure = stored
        if missing:
            stored.add(np.array(missing, dtype=np.int64), self.store.vectors(missing))
            self._dirty = True
            self.save()
        return True

    def _train_approximate(self, ids: Collection[int]) -> None:
        """Fit the PCA on a sample of stored descriptors and insert every one."""
        started = time.perf_counter()
        keys = np.array(sorted(ids), dtype=np.int64)
        rng = np.random.default_rng(0)
        take = min(len(keys), self.config.train_size)
        sample_ids = np.sort(rng.choice(keys, size=take, replace=False))
        index = ApproximateIndex.train(self.config, self.store.dim,
                                       self.store.vectors(sample_ids.tolist()))
        # Project everything first (n x reduced floats, ~50 MB at 100k) and insert in one
        # shuffled batch: HNSW graphs built in trajectory order are poor.
        id_parts, code_parts = [], []
        for batch_ids, vecs in self.store.iter_vectors(batch=4096):
            id_parts.append(batch_ids)
            code_parts.append(index.project(vecs))
        count = sum(len(p) for p in id_parts)
        if count:
            index.add_codes(np.concatenate(id_parts), np.concatenate(code_parts), shuffle=True)
        if count != len(keys):
            msg = (f'map database {self.store.path} has {len(keys)} keyframes but '
                   f'{count} descriptors')
            raise MapCorruptError(msg)
        self.structure = index
        self._dirty = True
        self.save()
        LOG.info('built %s index of %d keyframes in %.1f s', index.kind, count,
                 time.perf_counter() - started)

    # -- following the database -----------------------------------------------------------

    def added(self, ids: list[int], vecs: npt.NDArray[np.float32],
              all_ids: Collection[int]) -> None:
        """Index freshly stored keyframes; switch to approximate once the map is big enough."""
        self.structure.add(np.array(ids, dtype=np.int64), vecs)
        self._dirty = True
        if isinstance(self.structure, ExactIndex) and self.config.wants_approximate(
                len(all_ids)):
            self._train_approximate(all_ids)

    def removed(self, keys: list[int], all_ids: Collection[int]) -> None:
        """Forget deleted keyframes; back to exact when the map fell below the threshold."""
        structure = self.structure
        if isinstance(structure, ApproximateIndex):
            if not self.config.wants_approximate(len(all_ids)):
                self._fill_exact(len(all_ids))
                self._drop_file()
                return
            if not structure.removable:
                self._train_approximate(all_ids)
                return
        structure.remove(np.array(keys, dtype=np.int64))
        self._dirty = True
        self.save()  # removals are rare: keep the file in step at once

    def cleared(self) -> None:
        """Every keyframe was deleted: an empty exact index, no file."""
        self.structure = ExactIndex(self.store.dim)
        self._drop_file()
        self._dirty = False

    def save(self) -> None:
        """Write the approximate index when it changed (the exact one lives in memory only)."""
        if self.writable and self._dirty and isinstance(self.structure, ApproximateIndex):
            self.structure.save(self.path)
        self._dirty = False

    def _drop_file(self) -> None:
        if self.writable:
            self.path.unlink(missing_ok=True)

    # -- searching ------------------------------------------------------------------------

    def ranked(self, queries: npt.NDArray[np.float32], n: int, known: Collection[int],
               allow: Callable[[int], bool] | None = None) -> Ranked:
        """Exact top-n (id, score) per query, best first, among ids ``allow`` accepts.

        The approximate path re-ranks its shortlist against the stored float32 descriptors, so
        every score is exact; ``allow`` looks at metadata only, so ineligible ids are dropped
        before their descriptors are read. ``known`` guards against ids the database lost.
        """
        index = self.structure
        if isinstance(index, ExactIndex):
            scores, ids = index.search(queries, n)
            return [[(int(k), float(s)) for k, s in zip(row_ids, row_scores, strict=True)
                     if k >= 0 and (allow is None or allow(int(k)))]
                    for row_ids, row_scores in zip(ids, scores, strict=True)]
        short = index.shortlist(queries, max(n, self.config.rerank), self.config.ef_search)
        out: Ranked = []
        for query, row_ids in zip(queries, short, strict=True):
            keys = [int(k) for k in row_ids if k >= 0 and int(k) in known
                    and (allow is None or allow(int(k)))]
            if not keys:
                out.append([])
                continue
            exact = row_dots(self.store.vectors(keys), query)
            order = np.argsort(-exact, kind='stable')[:n]
            out.append([(keys[i], float(exact[i])) for i in order])
        return out

    # -- reporting ------------------------------------------------------------------------

    def stats(self) -> IndexStats:
        """Kind, entries, memory and settings of the index in use."""
        return {'kind': self.kind, 'entries': len(self), 'memory_bytes': self.structure.nbytes(),
                'settings': self.config.to_dict()}

    def file_problems(self, ids: Collection[int]) -> list[str]:
        """How the index in memory and the file on disk disagree with the database's ``ids``."""
        problems = []
        rows = np.array(sorted(ids), dtype=np.int64)
        held = np.sort(self.structure.ids())
        if not np.array_equal(held, rows):
            problems.append(f'search index holds {len(held)} ids but the database has '
                            f'{len(rows)} keyframes')
        if isinstance(self.structure, ApproximateIndex) and self.path.exists():
            try:
                stored = ApproximateIndex.load(self.path, self.store.dim)
            except MapCorruptError as err:
                problems.append(str(err))
                return problems
            if not np.array_equal(np.sort(stored.ids()), rows):
                problems.append(f'{self.path} is stale: {len(stored)} entries for '
                                f'{len(rows)} keyframes (run `dad_ros map compact`)')
        elif self.path.exists() and not self.writable:
            problems.append(f'{self.path} exists but the map is below the approximate '
                            'threshold (run `dad_ros map compact`)')
        return problems


def stored_index_stats(path: Path, dim: int, config: IndexConfig,
                       ids: Collection[int]) -> IndexStats:
    """Describe the index a map would search with, without building it (``map info``)."""
    settings = config.to_dict()
    if path.exists():
        try:
            stored = ApproximateIndex.load(path, dim)
        except MapCorruptError as err:
            # Reported, not raised: the next open rebuilds the index from the database.
            return {'kind': 'corrupt', 'entries': 0, 'in_sync': False, 'problem': str(err),
                    'settings': settings}
        return {'kind': stored.kind, 'entries': len(stored),
                'in_sync': bool(np.array_equal(np.sort(stored.ids()),
                                               np.array(sorted(ids), dtype=np.int64))),
                'settings': settings}
    if config.wants_approximate(len(ids)):
        return {'kind': 'missing', 'entries': 0, 'settings': settings}
    return {'kind': 'exact', 'entries': len(ids), 'settings': settings}
