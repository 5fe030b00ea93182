"""Training tuples from poses: positives, negatives, places and hard negatives.

WildCross's training definition: a positive of an anchor lies within 5 m and travels within
10 degrees of the anchor's direction of travel (the unit vector to the next frame's position);
a negative lies more than 50 m away. Frames from any traversal of the same world can pair up.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeAlias

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dad_ros.errors import ConfigError

#: Frame indices.
Indices: TypeAlias = NDArray[np.int64]
#: [N, 3] positions (or unit headings), metres.
Points: TypeAlias = NDArray[np.float64]


@dataclass(frozen=True)
class TupleRule:
    """How poses define positives and negatives."""

    positive_radius: float = 5.0
    positive_heading_deg: float = 10.0
    negative_radius: float = 50.0
    exclude_radius: float = 0.0
    exclude_adjacent_s: float = 0.0

    def __post_init__(self) -> None:
        if not 0 <= self.exclude_radius < self.positive_radius <= self.negative_radius:
            msg = ('need 0 <= exclude_radius < positive_radius <= negative_radius, got '
                   f'{self.exclude_radius}, {self.positive_radius}, {self.negative_radius}')
            raise ConfigError(msg)
        if not 0 < self.positive_heading_deg <= 180 or self.exclude_adjacent_s < 0:
            msg = ('positive_heading_deg must be in (0, 180] and exclude_adjacent_s >= 0, got '
                   f'{self.positive_heading_deg} and {self.exclude_adjacent_s}')
            raise ConfigError(msg)


def headings(positions: ArrayLike, sequence: ArrayLike | None = None) -> Points:
    """Direction of travel per frame: unit vector to the next frame of the same traversal.

    The last frame of a traversal copies the one before; frames that do not move take the
    nearest moving frame's heading (so a robot that stops keeps its direction).

    Args:
        positions: [N, 3] metres, in time order within each traversal.
        sequence: [N] traversal id per frame (None: one traversal).

    Returns:
        [N, 3] unit vectors (zeros for a traversal that never moves).

    """
    pos = np.asarray(positions, dtype=np.float64)
    seq = np.zeros(len(pos), dtype=np.int64) if sequence is None else np.asarray(sequence)
    out = np.zeros_like(pos)
    for s in np.unique(seq):
        idx = np.flatnonzero(seq == s)
        if len(idx) < 2:
            continue
        step = np.diff(pos[idx], axis=0)
        norm = np.linalg.norm(step, axis=1)
        moving = norm > 1e-9
        if not moving.any():
            continue
        unit = np.zeros_like(step)
        unit[moving] = step[moving] / norm[moving, None]
        # Fill still frames from the last moving one (forward), then the first (backward).
        last = np.where(moving, np.arange(len(step)), -1)
        last = np.maximum.accumulate(last)
        first_moving = int(np.argmax(moving))
        last[last < 0] = first_moving
        unit = unit[last]
        out[idx[:-1]] = unit
        out[idx[-1]] = unit[-1]
    return out


def _distances(a: Points, b: Points) -> Points:
    diff = a[:, None, :] - b[None, :, :]
    return np.sqrt((diff * diff).sum(-1))


@dataclass
class Tuples:
    """Positives per anchor (CSR layout) plus what negatives need.

    Attributes:
        anchors: [A] frame indices of anchors that have positives and negatives.
        pos_ptr: [A + 1] offsets into `pos_idx`.
        pos_idx: positive frame indices, anchor after anchor.
        positions: [N, 3] every frame's position (negatives are computed from it on demand).
        negative_radius: frames farther than this from an anchor are its negatives.

    """

    anchors: Indices
    pos_ptr: Indices
    pos_idx: Indices
    positions: Points
    negative_radius: float

    def __len__(self) -> int:
        return len(self.anchors)

    def positives(self, i: int) -> Indices:
        """Positive frame indices of the i-th anchor."""
        return self.pos_idx[self.pos_ptr[i]:self.pos_ptr[i + 1]]

    def negative_mask(self, i: int, candidates: Indices | None = None) -> NDArray[np.bool_]:
        """Which frames (or `candidates`) are negatives of the i-th anchor."""
        cand = self.positions if candidates is None else self.positions[candidates]
        d = np.linalg.norm(cand - self.positions[self.anchors[i]], axis=1)
        return d > self.negative_radius


def mine_tuples(positions: ArrayLike, stamps: ArrayLike, sequence: ArrayLike | None = None,
                rule: TupleRule | None = None, anchor_every: int = 1,
                candidates: ArrayLike | None = None, min_positives: int = 1,
                block: int = 1024) -> Tuples:
    """Find every anchor's positives and check it has negatives.

    Args:
        positions: [N, 3] metres, shared world frame across traversals.
        stamps: [N] seconds.
        sequence: [N] traversal id (None: one traversal).
        rule: thresholds (WildCross's by default).
        anchor_every: use every n-th frame of each traversal as an anchor.
        candidates: frame indices allowed as anchors, positives or negatives (None: all);
            used to keep a validation traversal out of training.
        min_positives: anchors with fewer positives are dropped (WildCross places: 4).
        block: anchors per distance block (memory only).

    Returns:
        The tuples; may be empty (the caller decides whether that is an error).

    """
    r = rule or TupleRule()
    pos = np.asarray(positions, dtype=np.float64)
    n = len(pos)
    t = np.asarray(stamps, dtype=np.float64)
    seq = np.zeros(n, dtype=np.int64) if sequence is None else np.asarray(sequence)
    if pos.shape != (n, 3) or t.shape != (n,) or seq.shape != (n,):
        msg = f'positions, stamps and sequence ids disagree: {pos.shape}, {t.shape}, {seq.shape}'
        raise ConfigError(msg)
    if not np.isfinite(pos).all():
        msg = 'poses contain NaN or infinite positions'
        raise ConfigError(msg)
    if anchor_every < 1 or min_positives < 1:
        msg = f'anchor_every and min_positives must be >= 1, got {anchor_every}, {min_positives}'
        raise ConfigError(msg)
    allowed = np.zeros(n, dtype=bool)
    allowed[np.arange(n) if candidates is None else np.asarray(candidates, dtype=np.int64)] = True
    head = headings(pos, seq)
    cos_limit = np.cos(np.deg2rad(r.positive_heading_deg))
    # Anchors: every n-th frame of each traversal.
    anchor_list = []
    for s in np.unique(seq):
        idx = np.flatnonzero((seq == s) & allowed)
        anchor_list.append(idx[::anchor_every])
    anchor_cand = np.sort(np.concatenate(anchor_list)) if anchor_list else np.zeros(0, np.int64)
    pool = np.flatnonzero(allowed)
    anchors: list[int] = []
    ptr = [0]
    idx_out: list[Indices] = []
    for start in range(0, len(anchor_cand), block):
        a = anchor_cand[start:start + block]
        d = _distances(pos[a], pos[pool])
        cos = head[a] @ head[pool].T
        ok = (d <= r.positive_radius) & (d > r.exclude_radius) & (cos >= cos_limit - 1e-12)
        ok &= pool[None, :] != a[:, None]
        if r.exclude_adjacent_s > 0:
            same = seq[a][:, None] == seq[pool][None, :]
            near_t = np.abs(t[a][:, None] - t[pool][None, :]) < r.exclude_adjacent_s
            ok &= ~(same & near_t)
        has_neg = np.asarray((d > r.negative_radius).any(axis=1))
        for row, anchor in enumerate(a):
            found = pool[ok[row]]
            if len(found) < min_positives or not has_neg[row]:
                continue
            anchors.append(int(anchor))
            idx_out.append(found)
            ptr.append(ptr[-1] + len(found))
    pos_idx = np.concatenate(idx_out) if idx_out else np.zeros(0, dtype=np.int64)
    return Tuples(np.asarray(anchors, dtype=np.int64), np.asarray(ptr, dtype=np.int64),
                  pos_idx.astype(np.int64), pos, r.negative_radius)


def hard_negatives(descriptors: ArrayLike, tuples: Tuples, count: int, pool: int,
                   rng: np.random.Generator, candidates: ArrayLike | None = None,
                   block: int = 512) -> Indices:
    """Per anchor, `count` negatives drawn from its `pool` most similar true negatives.

    Mining happens in descriptor space with the descriptors of the current model, so it is
    refreshed each epoch by calling this again.

    Args:
        descriptors: [N, D] L2-normalised descriptors of every frame.
        tuples: the anchors and positions.
        count: negatives per anchor.
        pool: how many of the hardest negatives to sample from (>= count).
        rng: random generator (seeded by the trainer).
        candidates: frames allowed as negatives (None: all).
        block: anchors per similarity block.

    Returns:
        [A, count] frame indices.

    """
    if count < 1 or pool < count:
        msg = f'need 1 <= negatives <= negative pool, got {count} and {pool}'
        raise ConfigError(msg)
    desc = np.asarray(descriptors, dtype=np.float32)
    cand = np.arange(len(desc)) if candidates is None else np.asarray(candidates, np.int64)
    out = np.empty((len(tuples), count), dtype=np.int64)
    for start in range(0, len(tuples), block):
        a = tuples.anchors[start:start + block]
        sim = desc[a] @ desc[cand].T
        d = _distances(tuples.positions[a], tuples.positions[cand])
        sim[d <= tuples.negative_radius] = -np.inf
        k = min(pool, sim.shape[1])
        top = np.argpartition(-sim, k - 1, axis=1)[:, :k]
        for row in range(len(a)):
            choices = top[row][np.isfinite(sim[row, top[row]])]
            order = choices[np.argsort(-sim[row, choices], kind='stable')]
            if len(order) >= count:
                pick = rng.choice(order, size=count, replace=False)
            else:
                pick = rng.choice(order, size=count, replace=True)
            out[start + row] = cand[pick]
    return out


@dataclass
class Places:
    """WildCross places for `--mode salad`: an anchor and its pool of positive frames."""

    anchors: Indices
    members: list[Indices]

    def __len__(self) -> int:
        return len(self.anchors)


def make_places(tuples: Tuples) -> Places:
    """Turn tuples into places (the pool of an anchor is its positives)."""
    return Places(tuples.anchors.copy(), [tuples.positives(i) for i in range(len(tuples))])


def place_batches(places: Places, places_per_batch: int, views: int,
                  rng: np.random.Generator) -> list[tuple[Indices, Indices]]:
    """One epoch of places x views batches: (frame indices, place labels) per batch.

    Places are shuffled; each contributes `views` frames drawn without replacement from its
    pool (with replacement when the pool is smaller); a last batch of one place is dropped.
    """
    if places_per_batch < 2 or views < 2:
        msg = f'need >= 2 places per batch and >= 2 views, got {places_per_batch}, {views}'
        raise ConfigError(msg)
    order = rng.permutation(len(places))
    batches = []
    for start in range(0, len(order), places_per_batch):
        chosen = order[start:start + places_per_batch]
        if len(chosen) < 2:
            continue
        frames, labels = [], []
        for p in chosen:
            pool = places.members[p]
            frames.append(rng.choice(pool, size=views, replace=len(pool) < views))
            labels.append(np.full(views, p, dtype=np.int64))
        batches.append((np.concatenate(frames), np.concatenate(labels)))
    return batches
