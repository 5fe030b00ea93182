"""Training losses: the DAD objective (triplet + alignment) and SALAD's multi-similarity loss.

All inputs are descriptors the model already L2-normalised; the functions normalise again so
that hand-made test vectors behave the same way. Their hyper-parameters (margin, lambda, the
multi-similarity constants) have no defaults here: `TrainConfig` is their one definition.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from dad_ros.errors import ConfigError

DISTANCES = ('euclidean', 'cosine')


def descriptor_distance(a: Tensor, b: Tensor, distance: str = 'euclidean') -> Tensor:
    """Row-wise distance between L2-normalised descriptors.

    Args:
        a: [..., D].
        b: [..., D], broadcastable to `a`.
        distance: 'euclidean' (||a - b||, in [0, 2]) or 'cosine' (1 - cos, in [0, 2]).

    Returns:
        [...] distances.

    """
    a = F.normalize(a, dim=-1)
    b = F.normalize(b, dim=-1)
    if distance == 'euclidean':
        # Clamp before the root: the gradient of sqrt at 0 is infinite.
        return ((a - b).pow(2).sum(-1)).clamp_min(1e-12).sqrt()
    if distance == 'cosine':
        return 1.0 - (a * b).sum(-1)
    msg = f'unknown distance {distance!r}; choose one of {", ".join(DISTANCES)}'
    raise ConfigError(msg)


def triplet_loss(anchor: Tensor, positive: Tensor, negative: Tensor, margin: float,
                 distance: str) -> Tensor:
    """Mean hinge max(0, d(a, p) - d(a, n) + margin).

    Args:
        anchor: [B, D].
        positive: [B, D].
        negative: [B, D] or [B, K, D] (K negatives per anchor, every triplet averaged).
        margin: hinge margin in distance units.
        distance: see `descriptor_distance`.

    Returns:
        Scalar loss.

    """
    if negative.dim() == 3:
        anchor_n = anchor[:, None, :]
        d_ap = descriptor_distance(anchor, positive, distance)[:, None]
    else:
        anchor_n = anchor
        d_ap = descriptor_distance(anchor, positive, distance)
    d_an = descriptor_distance(anchor_n, negative, distance)
    return F.relu(d_ap - d_an + margin).mean()


def alignment_loss(student: Tensor, teacher: Tensor) -> Tensor:
    """Mean 1 - cos(z_s, z_t): keeps the student's descriptor close to the frozen teacher's.

    Args:
        student: [B, D].
        teacher: [B, D] (no gradient flows into it).

    Returns:
        Scalar loss.

    """
    return (1.0 - F.cosine_similarity(student, teacher.detach(), dim=-1)).mean()


@dataclass(frozen=True)
class DadLossParts:
    """The DAD objective and its two terms (for logging)."""

    total: Tensor
    triplet: Tensor
    alignment: Tensor


def dad_loss(anchor: Tensor, positive: Tensor, negative: Tensor, student: Tensor,
             teacher: Tensor, margin: float, lambda_align: float, distance: str
             ) -> DadLossParts:
    """L = triplet(z_s; margin) + lambda * (1 - cos(z_s, z_t)).

    Args:
        anchor: [B, D] student descriptors of the anchors.
        positive: [B, D].
        negative: [B, D] or [B, K, D].
        student: [M, D] every student descriptor of the batch.
        teacher: [M, D] the cached teacher descriptors of the same images.
        margin: triplet margin.
        lambda_align: weight of the alignment term.
        distance: triplet distance.

    Returns:
        The total and both terms.

    """
    trip = triplet_loss(anchor, positive, negative, margin, distance)
    align = alignment_loss(student, teacher)
    return DadLossParts(trip + lambda_align * align, trip, align)


def wildcross_pair_masks(labels: Tensor, positions: Tensor, negative_distance: float
                         ) -> tuple[Tensor, Tensor]:
    """WildCross's pair definition: positives share a place label, negatives lie > 50 m apart.

    Pairs with different labels closer than the negative distance are neither; the diagonal is
    never a pair.

    Args:
        labels: [B] place ids.
        positions: [B, 3] metres.
        negative_distance: metres.

    Returns:
        (positive mask, negative mask), both [B, B] bool.

    """
    same = labels[:, None] == labels[None, :]
    eye = torch.eye(len(labels), dtype=torch.bool, device=labels.device)
    far = torch.cdist(positions.double(), positions.double()) > negative_distance
    return same & ~eye, far & ~same & ~eye


def multi_similarity_mine(sim: Tensor, pos_mask: Tensor, neg_mask: Tensor, epsilon: float
                          ) -> tuple[Tensor, Tensor]:
    """Mine multi-similarity pairs: keep the informative ones only.

    A negative q of anchor i is kept when S_iq + epsilon > min over positives S_ip; a positive
    p is kept when S_ip - epsilon < max over negatives S_iq. Anchors without positives (or
    without negatives) keep nothing.

    Args:
        sim: [B, B] cosine similarities.
        pos_mask: [B, B] candidate positive pairs.
        neg_mask: [B, B] candidate negative pairs.
        epsilon: the miner's margin.

    Returns:
        (mined positive mask, mined negative mask).

    """
    inf = torch.tensor(float('inf'), dtype=sim.dtype, device=sim.device)
    hardest_pos = torch.where(pos_mask, sim, inf).min(dim=1, keepdim=True).values
    hardest_neg = torch.where(neg_mask, sim, -inf).max(dim=1, keepdim=True).values
    mined_pos = pos_mask & (sim - epsilon < hardest_neg)
    mined_neg = neg_mask & (sim + epsilon > hardest_pos)
    return mined_pos, mined_neg


def multi_similarity_loss(sim: Tensor, pos_mask: Tensor, neg_mask: Tensor, alpha: float,
                          beta: float, base: float) -> Tensor:
    """Multi-similarity loss, mean over all anchors (anchors with no pair contribute 0).

    L_i = 1/alpha log(1 + sum_p exp(-alpha (S_ip - base)))
        + 1/beta  log(1 + sum_n exp( beta (S_in - base))).

    Args:
        sim: [B, B] similarities.
        pos_mask: [B, B] positive pairs to use.
        neg_mask: [B, B] negative pairs to use.
        alpha: positive scale.
        beta: negative scale.
        base: similarity offset.

    Returns:
        Scalar loss.

    """
    pos_term = _log1p_sum_exp(-alpha * (sim - base), pos_mask) / alpha
    neg_term = _log1p_sum_exp(beta * (sim - base), neg_mask) / beta
    return (pos_term + neg_term).mean()


def _log1p_sum_exp(x: Tensor, mask: Tensor) -> Tensor:
    """log(1 + sum over masked entries of exp(x)) per row, stable for large x."""
    masked = torch.where(mask, x, torch.tensor(float('-inf'), dtype=x.dtype, device=x.device))
    zeros = torch.zeros(len(x), 1, dtype=x.dtype, device=x.device)
    return torch.logsumexp(torch.cat([zeros, masked], dim=1), dim=1)


def wildcross_ms_loss(descriptors: Tensor, labels: Tensor, positions: Tensor,
                      negative_distance: float, epsilon: float, alpha: float, beta: float,
                      base: float) -> tuple[Tensor, float]:
    """MS loss with the MS miner and WildCross's 50 m negative rule (the `--mode salad` loss).

    Args:
        descriptors: [B, D].
        labels: [B] place ids.
        positions: [B, 3] metres.
        negative_distance: pairs farther apart than this are negatives.
        epsilon: miner margin.
        alpha: MS positive scale.
        beta: MS negative scale.
        base: MS offset.

    Returns:
        (loss, fraction of anchors that kept at least one positive pair).

    """
    z = F.normalize(descriptors, dim=-1)
    sim = z @ z.t()
    pos, neg = wildcross_pair_masks(labels, positions, negative_distance)
    with torch.no_grad():
        mined_pos, mined_neg = multi_similarity_mine(sim.detach(), pos, neg, epsilon)
    loss = multi_similarity_loss(sim, mined_pos, mined_neg, alpha, beta, base)
    active = float(mined_pos.any(dim=1).float().mean())
    return loss, active
