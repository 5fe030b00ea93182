"""The WildCross VPR protocol (intra- and inter-sequence Recall@K) on plain arrays.

It mirrors the official `eval_intra_sequence.py` / `eval_inter_sequence.py` rule for rule, so
numbers computed here can be set next to the official scripts' numbers:

* every `stride`-th frame (0, 5, 10, ...) of a sequence is used (`subsample`);
* intra: a query needs `time_window` seconds since the first frame; its database is every frame up
  to and including the *first* frame newer than `t_q - time_window` (one frame inside the window,
  an off-by-one of the reference code); it counts only when some database frame lies strictly
  closer than `threshold` metres and the database holds more than `min_database` frames; a
  retrieval is correct at `<= threshold` metres; descriptor distances are Euclidean
  (`torch.cdist` + `topk`, as the reference);
* inter: queries without any database frame within `<= threshold` metres are removed, retrieval
  is exact L2 search (faiss `IndexFlatL2`, as the reference);
* stored recalls are rounded to 2 decimals; averages are means of rounded values, rounded again.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TypeAlias

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dad_ros import defaults
from dad_ros.errors import ConfigError

#: Environment names of the WildCross forests, keyed by sequence name prefix.
ENVIRONMENTS = {'V': 'Venman', 'K': 'Karawatha'}
#: Recall@K values reported in results.json and table.md.
REPORTED_K = (1, 5)
#: One summary record of results.json: R@1, R@5 in percent (None when undefined), queries ...
Recalls: TypeAlias = Mapping[str, float | int | None]
#: results.json as read: 'intra' / 'inter' -> model -> sequence, pair, environment or
#: 'average' -> its `Recalls`.
ResultsView: TypeAlias = Mapping[str, Mapping[str, Mapping[str, Recalls]]]


@dataclass(frozen=True)
class Protocol:
    """Thresholds of the protocol; defaults are WildCross's."""

    stride: int = 5
    time_window: float = 600.0
    threshold: float = defaults.WILDCROSS_RADIUS_M
    min_database: int = 25
    num_recalls: int = 25

    def __post_init__(self) -> None:
        if self.stride < 1:
            msg = f'stride must be >= 1, got {self.stride}'
            raise ConfigError(msg)
        if self.time_window < 0 or self.threshold <= 0:
            msg = (f'time window ({self.time_window}) must be >= 0 and threshold '
                   f'({self.threshold}) > 0')
            raise ConfigError(msg)
        if self.num_recalls < max(REPORTED_K) or self.min_database < 0:
            msg = (f'num_recalls must be >= {max(REPORTED_K)} and min_database >= 0, got '
                   f'{self.num_recalls} and {self.min_database}')
            raise ConfigError(msg)


@dataclass
class RecallResult:
    """Recall@1..K of one sequence (intra) or one query/database pair (inter).

    Attributes:
        recalls: percentages for K = 1..num_recalls, unrounded; NaN when no query counted.
        queries: number of queries that entered the denominator.
        removed: frames that were not queries (too early, not a revisit, no positive).
        query_index: index (in the subsampled query sequence) of each counted query.
        top1: index of each counted query's best database match.
        top1_correct: whether that match lies within the threshold.

    """

    recalls: NDArray[np.float64]
    queries: int
    removed: int
    query_index: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    top1: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    top1_correct: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def at(self, k: int) -> float | None:
        """Recall@k rounded as the reference stores it, None when undefined."""
        return round2(float(self.recalls[k - 1]))

    def summary(self) -> dict[str, float | int | None]:
        """Return the results.json record: R@1, R@5 and the query count."""
        out: dict[str, float | int | None] = {f'R@{k}': self.at(k) for k in REPORTED_K}
        out['queries'] = self.queries
        return out


def round2(value: float) -> float | None:
    """Round to 2 decimals like pandas' `DataFrame.round(2)`; NaN becomes None (JSON null)."""
    if value is None or math.isnan(value):
        return None
    return float(np.round(value, 2))


def subsample(n: int, stride: int) -> NDArray[np.int64]:
    """Return indices 0, stride, 2*stride, ... of a sequence of `n` frames."""
    return np.arange(0, n, stride, dtype=np.int64)


def _as_positions(positions: ArrayLike, name: str) -> NDArray[np.float64]:
    arr = np.asarray(positions, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        msg = f'{name} must be N x 3 positions, got shape {arr.shape}'
        raise ConfigError(msg)
    if not np.isfinite(arr).all():
        msg = f'{name} contain NaN or infinite values'
        raise ConfigError(msg)
    return arr


def _as_descriptors(descriptors: ArrayLike, n: int, name: str) -> NDArray[np.float32]:
    arr = np.ascontiguousarray(descriptors, dtype=np.float32)
    if arr.ndim != 2 or arr.shape[0] != n:
        msg = f'{name} must be {n} x D, got shape {arr.shape}'
        raise ConfigError(msg)
    return arr


def intra_sequence(positions: ArrayLike, stamps: ArrayLike, descriptors: ArrayLike,
                   protocol: Protocol | None = None, block: int = 512) -> RecallResult:
    """Intra-sequence (loop closure) Recall@K of one already subsampled sequence.

    Args:
        positions: [N, 3] metres, in time order.
        stamps: [N] seconds, non-decreasing.
        descriptors: [N, D] float32.
        protocol: thresholds; WildCross defaults when None.
        block: queries per distance block (memory only; results do not depend on it).

    Returns:
        The recalls; `removed` counts frames that were not revisit queries.

    """
    import torch

    p = protocol or Protocol()
    pos = _as_positions(positions, 'positions')
    n = len(pos)
    t = np.asarray(stamps, dtype=np.float64)
    if t.shape != (n,):
        msg = f'stamps must have {n} entries, got shape {t.shape}'
        raise ConfigError(msg)
    if n > 1 and np.any(np.diff(t) < 0):
        msg = 'stamps must be in time order for the intra-sequence protocol'
        raise ConfigError(msg)
    desc = _as_descriptors(descriptors, n, 'descriptors')
    k = p.num_recalls
    counts = np.zeros(k)
    revisits = 0
    q_index: list[int] = []
    top1: list[int] = []
    top1_ok: list[bool] = []
    if n == 0:
        return RecallResult(np.full(k, np.nan), 0, 0)
    # Database end (inclusive) per query: first index whose stamp > t_q - window.
    ends = np.searchsorted(t, t - p.time_window, side='right')
    eligible = (t - t[0] - p.time_window) >= 0
    feats = torch.from_numpy(desc)
    coords = torch.from_numpy(pos)
    for start in range(0, n, block):
        stop = min(n, start + block)
        rows = [q for q in range(start, stop) if eligible[q]]
        if not rows:
            continue
        width = int(ends[rows].max()) + 1
        fd = torch.cdist(feats[rows], feats[:width]).numpy()
        wd = torch.cdist(coords[rows], coords[:width]).numpy()
        for r, q in enumerate(rows):
            # no frame newer than t_q - window (a zero window, the last frame): all of them
            end = min(int(ends[q]) + 1, n)
            seen_world = wd[r, :end]
            if not (np.any(seen_world < p.threshold) and end > p.min_database):
                continue
            revisits += 1
            seen = torch.from_numpy(fd[r, :end])
            order = torch.topk(seen, min(k, end), largest=False).indices.numpy()
            hits = seen_world[order] <= p.threshold
            if hits.any():
                counts[int(np.argmax(hits)):] += 1
            q_index.append(q)
            top1.append(int(order[0]))
            top1_ok.append(bool(hits[0]))
    recalls = counts / revisits * 100.0 if revisits else np.full(k, np.nan)
    return RecallResult(recalls, revisits, n - revisits, np.asarray(q_index, dtype=np.int64),
                        np.asarray(top1, dtype=np.int64), np.asarray(top1_ok, dtype=bool))


def inter_sequence(query_positions: ArrayLike, query_descriptors: ArrayLike,
                   db_positions: ArrayLike, db_descriptors: ArrayLike,
                   protocol: Protocol | None = None) -> RecallResult:
    """Inter-sequence (re-localisation) Recall@K of one query sequence against one database.

    Args:
        query_positions: [Nq, 3] metres, in the database's world frame.
        query_descriptors: [Nq, D].
        db_positions: [Nd, 3].
        db_descriptors: [Nd, D].
        protocol: thresholds; WildCross defaults when None.

    Returns:
        The recalls; `removed` counts queries without any database frame within the threshold.

    """
    import faiss

    p = protocol or Protocol()
    qp = _as_positions(query_positions, 'query positions')
    dp = _as_positions(db_positions, 'database positions')
    qd = _as_descriptors(query_descriptors, len(qp), 'query descriptors')
    dd = _as_descriptors(db_descriptors, len(dp), 'database descriptors')
    if qd.shape[1] != dd.shape[1]:
        msg = f'query and database descriptors differ in width: {qd.shape[1]} vs {dd.shape[1]}'
        raise ConfigError(msg)
    k = p.num_recalls
    if len(qp) == 0 or len(dp) == 0:
        return RecallResult(np.full(k, np.nan), 0, len(qp))
    world = _pairwise(qp, dp)
    positive = world <= p.threshold
    valid = np.flatnonzero(positive.any(axis=1))
    if len(valid) == 0:
        return RecallResult(np.full(k, np.nan), 0, len(qp))
    index = faiss.IndexFlatL2(dd.shape[1])
    index.add(dd)
    _, pred = index.search(np.ascontiguousarray(qd[valid]), k)
    counts = np.zeros(k)
    top1_ok = np.zeros(len(valid), dtype=bool)
    for row, q in enumerate(valid):
        found = pred[row] >= 0
        hits = np.zeros(k, dtype=bool)
        hits[found] = positive[q, pred[row][found]]
        if hits.any():
            counts[int(np.argmax(hits)):] += 1
        top1_ok[row] = hits[0]
    recalls = counts / len(valid) * 100.0
    return RecallResult(recalls, len(valid), len(qp) - len(valid), valid.astype(np.int64),
                        pred[:, 0].astype(np.int64), top1_ok)


def _pairwise(a: NDArray[np.float64], b: NDArray[np.float64], block: int = 2048
              ) -> NDArray[np.float64]:
    """Euclidean distances [len(a), len(b)], in blocks to bound memory."""
    out = np.empty((len(a), len(b)))
    for s in range(0, len(a), block):
        diff = a[s:s + block, None, :] - b[None, :, :]
        out[s:s + block] = np.sqrt((diff * diff).sum(-1))
    return out


def environment_of(name: str, overrides: Mapping[str, str] | None = None) -> str:
    """Name the forest of a sequence: V-* Venman, K-* Karawatha, else the prefix before '-'."""
    if overrides and name in overrides:
        return overrides[name]
    prefix = name.split('-', 1)[0]
    if '-' in name and prefix in ENVIRONMENTS:
        return ENVIRONMENTS[prefix]
    return prefix


def parse_env_overrides(specs: Iterable[str]) -> dict[str, str]:
    """Turn `--env NAME=SEQ,SEQ` values into a sequence -> environment mapping."""
    mapping: dict[str, str] = {}
    for spec in specs:
        env, sep, seqs = spec.partition('=')
        names = [s.strip() for s in seqs.split(',') if s.strip()]
        if not sep or not env.strip() or not names:
            msg = f'--env expects NAME=SEQ,SEQ[,...], got {spec!r}'
            raise ConfigError(msg)
        for seq in names:
            if seq in mapping and mapping[seq] != env.strip():
                msg = f'sequence {seq!r} is given two environments: {mapping[seq]} and {env}'
                raise ConfigError(msg)
            mapping[seq] = env.strip()
    return mapping


def group_environments(names: Sequence[str],
                       overrides: Mapping[str, str] | None = None) -> dict[str, list[str]]:
    """Sequences per environment, in the order given."""
    groups: dict[str, list[str]] = {}
    for name in names:
        groups.setdefault(environment_of(name, overrides), []).append(name)
    return groups


def inter_pairs(names: Sequence[str],
                overrides: Mapping[str, str] | None = None) -> list[tuple[str, str, str]]:
    """Every ordered (query, database, environment) pair within one environment, i != j."""
    pairs = []
    for env, seqs in group_environments(names, overrides).items():
        for q in seqs:
            for d in seqs:
                if q != d:
                    pairs.append((q, d, env))
    return pairs


def _mean_rounded(values: Iterable[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    if not vals:
        return None
    return round2(float(np.mean(vals)))


def average_intra(per_sequence: Mapping[str, Mapping[str, float | int | None]]
                  ) -> dict[str, float | None]:
    """Unweighted mean of the rounded per-sequence recalls (sequences with no query skipped)."""
    return {f'R@{k}': _mean_rounded(r[f'R@{k}'] for r in per_sequence.values())
            for k in REPORTED_K}


def average_inter(per_pair: Mapping[str, Mapping[str, float | int | None]],
                  pair_env: Mapping[str, str]) -> dict[str, dict[str, float | None]]:
    """Per-environment means of rounded pair recalls, and their mean as 'average'."""
    envs: dict[str, list[Mapping[str, float | int | None]]] = {}
    for key, rec in per_pair.items():
        envs.setdefault(pair_env[key], []).append(rec)
    out: dict[str, dict[str, float | None]] = {}
    for env, recs in envs.items():
        out[env] = {f'R@{k}': _mean_rounded(r[f'R@{k}'] for r in recs) for k in REPORTED_K}
    out['average'] = {f'R@{k}': _mean_rounded(e[f'R@{k}'] for e in out.values())
                      for k in REPORTED_K}
    return out
