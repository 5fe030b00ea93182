"""Loss values on hand-made descriptors."""

from __future__ import annotations

import math

import pytest
import torch

from dad_ros.errors import ConfigError
from dad_ros.train.config import TrainConfig
from dad_ros.train.losses import (
    alignment_loss,
    dad_loss,
    descriptor_distance,
    multi_similarity_loss,
    multi_similarity_mine,
    triplet_loss,
    wildcross_ms_loss,
    wildcross_pair_masks,
)


def unit(deg: float) -> list[float]:
    """A 2-D unit vector at `deg` degrees."""
    r = math.radians(deg)
    return [math.cos(r), math.sin(r)]


def test_triplet_euclidean_hand_values() -> None:
    a = torch.tensor([unit(0)])
    p = torch.tensor([unit(60)])  # chord = 1
    n = torch.tensor([unit(90)])  # chord = sqrt(2)
    loss = triplet_loss(a, p, n, margin=0.5, distance='euclidean')
    assert loss.item() == pytest.approx(1.0 - math.sqrt(2) + 0.5, abs=1e-6)
    # Far enough negative: hinge is zero.
    n_far = torch.tensor([unit(180)])
    far = triplet_loss(a, p, n_far, margin=0.5, distance='euclidean')
    assert far.item() == pytest.approx(0.0, abs=1e-7)


def test_triplet_cosine_and_multiple_negatives() -> None:
    a = torch.tensor([unit(0), unit(0)])
    p = torch.tensor([unit(0), unit(90)])  # d_ap = 0 and 1
    n = torch.tensor([[unit(90), unit(180)], [unit(90), unit(60)]])  # d_an = 1, 2 | 1, 0.5
    loss = triplet_loss(a, p, n, margin=0.2, distance='cosine')
    hinges = [max(0, 0 - 1 + 0.2), max(0, 0 - 2 + 0.2), max(0, 1 - 1 + 0.2), max(0, 1 - 0.5 + 0.2)]
    assert loss.item() == pytest.approx(sum(hinges) / 4, abs=1e-6)


def test_triplet_normalises_inputs() -> None:
    a = torch.tensor([[3.0, 0.0]])
    p = torch.tensor([[0.0, 7.0]])
    n = torch.tensor([[0.0, -2.0]])
    # On unit vectors both distances are sqrt(2), so only the margin remains.
    only_margin = triplet_loss(a, p, n, margin=0.1, distance='euclidean')
    assert only_margin.item() == pytest.approx(0.1, abs=1e-6)


def test_unknown_distance_is_rejected() -> None:
    x = torch.ones(1, 2)
    with pytest.raises(ConfigError, match='unknown distance'):
        descriptor_distance(x, x, 'manhattan')


def test_alignment_loss_values_and_no_teacher_grad() -> None:
    s = torch.tensor([unit(0), unit(90)], requires_grad=True)
    t = torch.tensor([unit(0), unit(0)], requires_grad=True)
    loss = alignment_loss(s, t)
    assert loss.item() == pytest.approx((0 + 1) / 2, abs=1e-6)
    loss.backward()
    assert t.grad is None
    assert s.grad is not None and s.grad.abs().sum() > 0


def test_dad_loss_combines_terms_with_lambda() -> None:
    a = torch.tensor([unit(0)])
    p = torch.tensor([unit(60)])
    n = torch.tensor([unit(90)])
    student = torch.cat([a, p, n])
    teacher = torch.tensor([unit(90), unit(60), unit(90)])  # cos = 0, 1, 1
    parts = dad_loss(a, p, n, student, teacher, margin=0.5, lambda_align=0.05,
                     distance='euclidean')
    trip = 1.0 - math.sqrt(2) + 0.5
    align = (1.0 + 0 + 0) / 3
    assert parts.triplet.item() == pytest.approx(trip, abs=1e-6)
    assert parts.alignment.item() == pytest.approx(align, abs=1e-6)
    assert parts.total.item() == pytest.approx(trip + 0.05 * align, abs=1e-6)


def test_wildcross_pairs_leave_near_different_places_unused() -> None:
    labels = torch.tensor([0, 0, 1, 2])
    positions = torch.tensor([[0.0, 0, 0], [1, 0, 0], [30, 0, 0], [100, 0, 0]])
    pos, neg = wildcross_pair_masks(labels, positions, 50.0)
    assert pos.tolist() == [[False, True, False, False], [True, False, False, False],
                            [False] * 4, [False] * 4]
    # 0-2 are different places but 30 m apart: neither positive nor negative.
    assert not neg[0, 2] and not neg[2, 0]
    assert neg[0, 3] and neg[2, 3] and neg[3, 1]
    assert not neg.diagonal().any()


def test_ms_miner_keeps_only_informative_pairs() -> None:
    sim = torch.tensor([[1.0, 0.9, 0.5, 0.85, 0.2],
                        [0.9, 1.0, 0.0, 0.0, 0.0],
                        [0.5, 0.0, 1.0, 0.0, 0.0],
                        [0.85, 0.0, 0.0, 1.0, 0.0],
                        [0.2, 0.0, 0.0, 0.0, 1.0]])
    pos = torch.zeros(5, 5, dtype=torch.bool)
    neg = torch.zeros(5, 5, dtype=torch.bool)
    pos[0, 1] = pos[0, 2] = True   # positives of anchor 0: 0.9, 0.5 (hardest 0.5)
    neg[0, 3] = neg[0, 4] = True   # negatives: 0.85, 0.2 (hardest 0.85)
    mp, mn = multi_similarity_mine(sim, pos, neg, epsilon=0.1)
    # positive kept if s - 0.1 < 0.85: 0.9 -> 0.8 yes, 0.5 yes
    assert mp[0].tolist() == [False, True, True, False, False]
    # negative kept if s + 0.1 > 0.5: 0.85 yes, 0.2 no
    assert mn[0].tolist() == [False, False, False, True, False]
    # Anchors with no negatives mine nothing.
    assert not mp[1:].any() and not mn[1:].any()


def test_ms_loss_hand_value_and_empty_anchors() -> None:
    sim = torch.tensor([[1.0, 0.8, 0.3], [0.8, 1.0, 0.1], [0.3, 0.1, 1.0]])
    pos = torch.tensor([[False, True, False], [False] * 3, [False] * 3])
    neg = torch.tensor([[False, False, True], [False] * 3, [False] * 3])
    loss = multi_similarity_loss(sim, pos, neg, alpha=1.0, beta=50.0, base=0.0)
    expected = (math.log(1 + math.exp(-0.8)) + math.log(1 + math.exp(50 * 0.3)) / 50) / 3
    assert loss.item() == pytest.approx(expected, rel=1e-5)


def test_ms_loss_is_stable_for_large_beta() -> None:
    sim = torch.tensor([[1.0, 0.99], [0.99, 1.0]])
    neg = torch.tensor([[False, True], [True, False]])
    none = torch.zeros(2, 2, dtype=torch.bool)
    loss = multi_similarity_loss(sim, none, neg, alpha=1.0, beta=5000.0, base=0.0)
    assert torch.isfinite(loss)
    assert loss.item() == pytest.approx(0.99, abs=1e-3)


def test_wildcross_ms_loss_backpropagates() -> None:
    torch.manual_seed(0)
    z = torch.randn(8, 16, requires_grad=True)
    labels = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3])
    positions = torch.tensor([[100.0 * (i // 2), 0, 0] for i in range(8)])
    cfg = TrainConfig()  # WildCross's recipe: 50 m negatives, epsilon 0.1, MS 1 / 50 / 0
    loss, active = wildcross_ms_loss(z, labels, positions, cfg.negative_radius,
                                     cfg.miner_epsilon, cfg.ms_alpha, cfg.ms_beta, cfg.ms_base)
    loss.backward()
    assert loss.item() > 0
    assert 0 < active <= 1
    assert z.grad is not None and z.grad.abs().sum() > 0


def _reference_ms_loss(z: list[list[float]], labels: list[int], positions: list[float],
                       radius: float, epsilon: float, alpha: float, beta: float,
                       base: float) -> float:
    """Multi-similarity with its miner, written out per anchor from the paper's definition."""
    unit = [[c / math.hypot(*v) for c in v] for v in z]
    sim = [[sum(a * b for a, b in zip(u, w, strict=True)) for w in unit] for u in unit]
    total = 0.0
    for i in range(len(z)):
        pos = [sim[i][j] for j in range(len(z)) if j != i and labels[j] == labels[i]]
        neg = [sim[i][j] for j in range(len(z))
               if labels[j] != labels[i] and abs(positions[j] - positions[i]) > radius]
        if not pos or not neg:
            continue
        kept_pos = [s for s in pos if s - epsilon < max(neg)]
        kept_neg = [s for s in neg if s + epsilon > min(pos)]
        total += math.log(1 + sum(math.exp(-alpha * (s - base)) for s in kept_pos)) / alpha
        total += math.log(1 + sum(math.exp(beta * (s - base)) for s in kept_neg)) / beta
    return total / len(z)


def _ms(z: list[list[float]], labels: list[int], positions: list[float]) -> tuple[float, float]:
    xyz = torch.tensor([[p, 0.0, 0.0] for p in positions])
    loss, active = wildcross_ms_loss(torch.tensor(z), torch.tensor(labels), xyz, 50.0,
                                     epsilon=0.1, alpha=2.0, beta=10.0, base=0.5)
    return loss.item(), active


def test_wildcross_ms_loss_mines_easy_pairs_away() -> None:
    # Same places 10 degrees apart, other places 110-130 degrees away: every positive is
    # easier than every negative by more than epsilon, so the miner keeps nothing.
    z = [unit(0), unit(10), unit(120), unit(130)]
    loss, active = _ms(z, [0, 0, 1, 1], [0.0, 0.0, 100.0, 100.0])
    assert loss == 0.0 and active == 0.0
    # the unmined loss of the same batch is not zero: mining is what made it vanish
    sim = torch.tensor(z) @ torch.tensor(z).t()
    pos, neg = wildcross_pair_masks(torch.tensor([0, 0, 1, 1]),
                                    torch.tensor([[0.0, 0, 0], [0, 0, 0], [100, 0, 0],
                                                  [100, 0, 0]]), 50.0)
    assert multi_similarity_loss(sim, pos, neg, 2.0, 10.0, 0.5).item() > 0.1


def test_wildcross_ms_loss_matches_the_definition_on_unnormalised_hard_pairs() -> None:
    # Lengths 3, 0.5, 2, 7, 1: the loss normalises first, so only the directions count.
    z = [[3 * c for c in unit(0)], [0.5 * c for c in unit(100)], [2 * c for c in unit(20)],
         [7 * c for c in unit(75)], unit(-40)]
    labels, positions = [0, 0, 1, 1, 2], [0.0, 0.0, 100.0, 100.0, 30.0]
    loss, active = _ms(z, labels, positions)
    expected = _reference_ms_loss(z, labels, positions, 50.0, 0.1, 2.0, 10.0, 0.5)
    assert expected > 0.1
    assert loss == pytest.approx(expected, rel=1e-5)
    # anchors 0-3 keep a positive; anchor 4 has no positive at all
    assert active == pytest.approx(4 / 5)
    unit_z = [[c / math.hypot(*v) for c in v] for v in z]
    assert _ms(unit_z, labels, positions)[0] == pytest.approx(loss, rel=1e-5)


def _reference_distance(a: list[float], b: list[float], distance: str) -> float:
    na, nb = math.hypot(*a), math.hypot(*b)
    cos = sum(x * y for x, y in zip(a, b, strict=True)) / (na * nb)
    if distance == 'cosine':
        return 1.0 - cos
    return math.sqrt(max(2.0 - 2.0 * cos, 0.0))


def test_descriptor_distance_of_a_batch_row_by_row_with_euclidean_by_default() -> None:
    a = [[3.0, 1.0, -2.0], [0.2, 0.1, 0.4]]
    b = [[2.5, 1.5, -1.0], [-1.0, 4.0, 2.0]]
    got = descriptor_distance(torch.tensor(a), torch.tensor(b))  # default: euclidean
    assert got.shape == (2,)
    for i in range(2):
        assert got[i].item() == pytest.approx(_reference_distance(a[i], b[i], 'euclidean'),
                                              abs=1e-6)
    cos = descriptor_distance(torch.tensor(a), torch.tensor(b), 'cosine')
    for i in range(2):
        assert cos[i].item() == pytest.approx(_reference_distance(a[i], b[i], 'cosine'),
                                              abs=1e-6)
    # small distances are not clamped up: only the sqrt's argument is kept off zero
    close = descriptor_distance(torch.tensor([unit(0)]), torch.tensor([unit(1)]))
    assert close.item() == pytest.approx(2 * math.sin(math.radians(0.5)), rel=1e-4)


def test_triplets_with_several_unnormalised_negatives_match_the_definition() -> None:
    a = [[2.0, 1.0, 0.5], [0.3, -0.2, 0.9]]
    p = [[1.5, 1.2, 0.0], [0.1, -0.3, 1.0]]
    n = [[[0.0, 3.0, 1.0], [2.0, 0.5, 0.6]], [[0.2, -0.1, 0.8], [-1.0, 0.0, 0.1]]]
    for distance, margin in (('euclidean', 0.3), ('cosine', 0.1)):
        loss = triplet_loss(torch.tensor(a), torch.tensor(p), torch.tensor(n), margin, distance)
        hinges = [max(0.0, _reference_distance(a[i], p[i], distance)
                      - _reference_distance(a[i], n[i][k], distance) + margin)
                  for i in range(2) for k in range(2)]
        assert sum(hinges) > 0
        assert loss.item() == pytest.approx(sum(hinges) / 4, abs=1e-6)
        single = triplet_loss(torch.tensor(a), torch.tensor(p), torch.tensor(n)[:, 1],
                              margin, distance)
        hinges = [max(0.0, _reference_distance(a[i], p[i], distance)
                      - _reference_distance(a[i], n[i][1], distance) + margin)
                  for i in range(2)]
        assert single.item() == pytest.approx(sum(hinges) / 2, abs=1e-6)


def test_unknown_distance_names_the_choices() -> None:
    with pytest.raises(ConfigError, match='choose one of euclidean, cosine'):
        descriptor_distance(torch.ones(1, 2), torch.ones(1, 2), 'manhattan')


def test_exactly_the_negative_distance_apart_is_not_a_negative() -> None:
    labels = torch.tensor([0, 1, 2])
    positions = torch.tensor([[0.0, 0, 0], [50.0, 0, 0], [50.5, 0, 0]])
    _, neg = wildcross_pair_masks(labels, positions, 50.0)
    assert not neg[0, 1] and neg[0, 2]  # "farther than", not "at least"


def test_the_miner_keeps_only_strictly_informative_pairs_at_a_tie() -> None:
    # dyadic values: the comparisons are exact. Positive 0.75 - 0.25 == hardest negative 0.5,
    # negative 0.5 + 0.25 == hardest positive 0.75: both ties are dropped.
    sim = torch.tensor([[1.0, 0.75, 0.5], [0.75, 1.0, 0.0], [0.5, 0.0, 1.0]])
    pos = torch.tensor([[False, True, False], [False] * 3, [False] * 3])
    neg = torch.tensor([[False, False, True], [False] * 3, [False] * 3])
    mp, mn = multi_similarity_mine(sim, pos, neg, epsilon=0.25)
    assert not mp.any() and not mn.any()
    mp, mn = multi_similarity_mine(sim, pos, neg, epsilon=0.375)
    assert mp[0, 1] and mn[0, 2]
