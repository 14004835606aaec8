"""The stage-1 ranking losses on hand-built similarity matrices."""

import math

import pytest
import torch
import torch.nn.functional as F

from hybriddepth.losses import (
    distance_weighted_cosine_loss,
    intramodal_rank_loss,
    language_rank_loss,
)

HALF = 1 / math.sqrt(2)  # cosine of a unit vector with (e_a + e_b) / sqrt(2)


def one_hot(*indices: int, dim: int) -> torch.Tensor:
    """(len(indices), dim) rows e_i, one per index."""
    return torch.eye(dim, dtype=torch.float64)[list(indices)]


def test_language_rank_loss_is_zero_when_every_patch_is_its_own_prompt():
    text = torch.eye(5, dtype=torch.float64)
    patches = 3.0 * torch.eye(5, dtype=torch.float64)[None]  # unnormalised on purpose
    assert language_rank_loss(patches, text, logit_scale=100.0).item() == 0.0


def test_language_rank_loss_of_two_swapped_patches_is_one_scaled_violation():
    # Patches 0 and 1 swapped: s[0, 1] = 1 > s[1, 1] = 0 is the only violation; patch 1 being
    # more similar to prompt 0 than patch 0 (a nearer patch) costs nothing.
    patches = one_hot(1, 0, 2, dim=3)[None]
    loss = language_rank_loss(patches, torch.eye(3, dtype=torch.float64), logit_scale=10.0)
    assert loss.item() == pytest.approx(10.0, abs=1e-12)


def test_language_rank_loss_of_mixed_patches_sums_partial_violations():
    # s rows: f0 = e3 -> (0, 0, 0, 1); f1 = (e1 + e2)/sqrt2 -> (0, h, h, 0); f2 = e1 -> (0, 1, 0, 0);
    # f3 = (e0 + 2 e3)/sqrt5 -> (1/sqrt5, 0, 0, 2/sqrt5). Own: 0, h, 0, 2/sqrt5.
    # Violations: (i'=1, i=2): h - 0; (i'=0, i=3): 1 - 2/sqrt5; every other pair is <= 0.
    patches = torch.tensor(
        [[0, 0, 0, 1], [0, 1, 1, 0], [0, 1, 0, 0], [1, 0, 0, 2]], dtype=torch.float64
    )[None]
    loss = language_rank_loss(patches, torch.eye(4, dtype=torch.float64), logit_scale=2.5)
    expected = 2.5 * (HALF + 1 - 2 / math.sqrt(5))
    assert loss.item() == pytest.approx(expected, abs=1e-12)


def test_language_rank_loss_averages_over_lanes():
    text = torch.eye(3, dtype=torch.float64)
    ordered = one_hot(0, 1, 2, dim=3)
    # f0 = f1 = e2, f2 = e0: own similarities all 0, and s[0, 2] = s[1, 2] = 1: two violations.
    disordered = one_hot(2, 2, 0, dim=3)
    assert language_rank_loss(disordered[None], text, 4.0).item() == pytest.approx(8.0)
    loss = language_rank_loss(torch.stack([ordered, disordered]), text, logit_scale=4.0)
    assert loss.item() == pytest.approx(4.0, abs=1e-12)


def test_language_rank_loss_only_penalises_farther_patches_resembling_a_nearer_prompt():
    text = one_hot(0, 1, dim=3)
    # The farther patch 0 is exactly prompt 1, the nearer patch 1 only half of it.
    farther_wins = torch.tensor([[0, 1, 0], [0, 1, 1]], dtype=torch.float64)[None]
    loss = language_rank_loss(farther_wins, text, logit_scale=3.0)
    assert loss.item() == pytest.approx(3.0 * (1 - HALF), abs=1e-12)
    # The mirror image (patches and prompts both reversed): the nearer patch 1 is exactly prompt 0,
    # more similar to it than patch 0 is, and that costs nothing.
    nearer_wins = farther_wins.flip(1)
    assert language_rank_loss(nearer_wins, text.flip(0), logit_scale=3.0).item() == 0.0


def authors_lane_rank_loss(logits: torch.Tensor) -> float:
    """One lane's rank loss as modules/MainRunnerLM_vit2.py:602-611 computes it: for every
    prompt j and patch i above it (i < j), MarginRankingLoss(logits[j][j], logits[i][j], 1)."""
    rank_loss = torch.nn.MarginRankingLoss()
    y = torch.ones(1, dtype=logits.dtype)
    total = 0.0
    for i in range(logits.shape[0]):
        for j in range(i + 1, logits.shape[0]):
            total += rank_loss(logits[j][j].unsqueeze(0), logits[i][j].unsqueeze(0), y).item()
    return total


def test_language_rank_loss_is_the_authors_margin_ranking_loss_summed_or_averaged():
    """Over 5 lanes of 7 unit patches against 7 prompts T (any scale: used as given) with logits
    scale * f @ T, reduction="sum" is the sum of the authors' per-lane losses (their
    MainRunnerLM_vit2.py:199-202, before dividing by the images) and "mean" their mean."""
    generator = torch.Generator().manual_seed(11)
    feats = F.normalize(torch.randn(5, 7, 8, generator=generator, dtype=torch.float64), dim=-1)
    text = torch.randn(7, 8, generator=generator, dtype=torch.float64)
    text = text / text.norm(dim=-1, keepdim=True) / math.sqrt(7)  # unit rows / Frobenius
    per_lane = [authors_lane_rank_loss(100.0 * lane @ text.T) for lane in feats]
    assert min(per_lane) > 0 and len({round(v, 6) for v in per_lane}) == 5

    total = language_rank_loss(feats, text, 100.0, reduction="sum")
    mean = language_rank_loss(feats, text, 100.0)

    assert total.item() == pytest.approx(sum(per_lane), rel=1e-12)
    assert mean.item() == pytest.approx(sum(per_lane) / 5, rel=1e-12)
    # patches are normalised inside: scaling them changes nothing
    assert language_rank_loss(3.0 * feats, text, 100.0, "sum").item() == pytest.approx(
        sum(per_lane), rel=1e-12
    )


def test_language_rank_loss_refuses_an_unknown_reduction():
    """Lanes are averaged (the paper) or summed (the authors, before dividing by the images)."""
    with pytest.raises(ValueError, match="reduction='max'"):
        language_rank_loss(torch.ones(1, 3, 3), torch.eye(3), 1.0, reduction="max")


def test_language_rank_loss_has_finite_gradients():
    patches = one_hot(1, 0, 2, dim=3)[None].clone().requires_grad_(True)
    loss = language_rank_loss(patches, torch.eye(3, dtype=torch.float64), logit_scale=10.0)
    loss.backward()
    assert torch.isfinite(patches.grad).all() and patches.grad.abs().sum() > 0


def test_ranking_losses_of_zero_lanes_are_zero_and_differentiable():
    patches = torch.zeros(0, 7, 4, requires_grad=True)
    for loss in (
        language_rank_loss(patches, torch.eye(7, 4), logit_scale=10.0),
        intramodal_rank_loss(patches, patches, margin=0.5),
        distance_weighted_cosine_loss(patches),
    ):
        assert loss.shape == () and loss.item() == 0.0
        loss.backward()


def test_intramodal_rank_loss_of_identical_orthogonal_views_is_the_margin_excess():
    n = 5
    feats = torch.eye(n, dtype=torch.float64)[None]
    # s[i', i] = 0 and s[i, i] = 1: each of the n(n-1)/2 pairs gives max(0, -1 + margin).
    assert intramodal_rank_loss(feats, feats).item() == 0.0
    assert intramodal_rank_loss(feats, feats, margin=0.5).item() == 0.0
    loss = intramodal_rank_loss(feats, 2.0 * feats, margin=1.5)
    assert loss.item() == pytest.approx(0.5 * n * (n - 1) / 2, abs=1e-12)  # 5.0


def test_intramodal_rank_loss_of_a_swapped_second_view():
    feats = one_hot(0, 1, 2, dim=3)[None]
    other = one_hot(1, 0, 2, dim=3)[None]
    # s[i, j] = <f_i, f'_j>: s[0, 1] = s[1, 0] = s[2, 2] = 1, own (0, 0, 1).
    # Pairs: (0, 1): 1 - 0; (0, 2): 0 - 1; (1, 2): 0 - 1.
    assert intramodal_rank_loss(feats, other).item() == pytest.approx(1.0, abs=1e-12)
    assert intramodal_rank_loss(feats, other, margin=0.25).item() == pytest.approx(1.25, abs=1e-12)
    assert intramodal_rank_loss(feats, other, margin=1.5).item() == pytest.approx(
        2.5 + 0.5 + 0.5, abs=1e-12
    )


def authors_contrastive_loss(image_feature: torch.Tensor) -> float:
    """One lane's loss as the authors' ``contrastive_loss`` (modules/DepthCLIP_dino.py:873-892),
    written as a double loop: cos(f_i, f_j) weighted by |i - j| / max |i - j|, summed over all
    i and j, divided by n * n."""
    n = image_feature.shape[0]
    unit = [f / f.norm() for f in image_feature]
    total = 0.0
    for i in range(n):
        for j in range(n):
            total += abs(i - j) / (n - 1) * float(unit[i] @ unit[j])
    return total / (n * n)


@pytest.mark.parametrize("n", [7, 5, 2])
def test_distance_weighted_cosine_loss_is_the_authors_contrastive_loss_averaged_over_lanes(n):
    """The authors add each lane's contrastive_loss (DepthCLIP_dino.py:824) and divide by the
    number of lanes of the batch (826-828): the mean over lanes of the per-lane loss."""
    generator = torch.Generator().manual_seed(n)
    # 4 lanes of unnormalised features, each of its own kind: random, random with a common
    # offset (mostly positive cosines), a drifting one and one of mixed signs
    lanes = torch.randn(4, n, 6, generator=generator, dtype=torch.float64)
    lanes[1] += 2.0
    lanes[2] = torch.linspace(0, 1, n, dtype=torch.float64)[:, None] * lanes[2, :1] + lanes[2, 1:2]
    lanes[3] *= torch.tensor([(-1.0) ** i for i in range(n)], dtype=torch.float64)[:, None]
    per_lane = [authors_contrastive_loss(lane) for lane in lanes]
    assert len({round(v, 6) for v in per_lane}) == 4  # different values per lane

    loss = distance_weighted_cosine_loss(lanes)

    assert loss.item() == pytest.approx(sum(per_lane) / 4, rel=1e-12, abs=1e-15)
    for lane, expected in zip(lanes, per_lane, strict=True):
        single = distance_weighted_cosine_loss(lane[None]).item()
        assert single == pytest.approx(expected, rel=1e-12, abs=1e-15)


def test_distance_weighted_cosine_loss_of_orthogonal_features_is_zero():
    assert distance_weighted_cosine_loss(torch.eye(7)[None]).item() == 0.0


def test_distance_weighted_cosine_loss_of_identical_features_is_the_weight_sum_over_n_squared():
    """All cosines 1: the authors' loss (DepthCLIP_dino.py:882-890) is sum |i - j| / (N - 1) / N^2."""
    # sum_{i, j} |i - j| = 2 * sum_{d=1..6} d (7 - d) = 2 * 56 = 112, over N - 1 = 6 and N^2 = 49.
    identical = torch.full((1, 7, 7), 0.3, dtype=torch.float64)
    assert distance_weighted_cosine_loss(identical).item() == pytest.approx(112 / 6 / 49, abs=1e-12)
    # Averaged over lanes with an orthogonal lane (loss 0).
    lanes = torch.cat([identical, torch.eye(7, dtype=torch.float64)[None]])
    assert distance_weighted_cosine_loss(lanes).item() == pytest.approx(56 / 6 / 49, abs=1e-12)


def test_distance_weighted_cosine_loss_of_opposite_features_is_negative():
    """Two opposite patches: cosine -1 on both off-diagonal entries, weight 1, over N^2 = 4."""
    # N = 2: the weights are |0 - 1| / 1 = 1 on both off-diagonal entries, cos = -1, over 2^2.
    feats = torch.tensor([[[1.0, 0.0], [-2.0, 0.0]]], dtype=torch.float64)
    assert distance_weighted_cosine_loss(feats).item() == pytest.approx(-0.5, abs=1e-12)


def test_distance_weighted_cosine_loss_needs_two_patches():
    with pytest.raises(ValueError, match="at least 2 patches"):
        distance_weighted_cosine_loss(torch.ones(3, 1, 4))
