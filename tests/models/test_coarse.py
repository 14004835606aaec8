"""Stage 1, coarse depth sensing: rank prompts, patch sampling, the shared model, farness."""

import math

import pytest
import torch
import torch.nn.functional as F

from hybriddepth.errors import ConfigError
from hybriddepth.models import create_depth_net
from hybriddepth.models.coarse import (
    CoarseDepthSensing,
    predicted_farness,
    rank_prompts,
    sample_patch_features,
)

PAPER_PROMPTS = [
    "This patch appears to be very distant",
    "This patch appears to be distant",
    "This patch appears to be slightly distant",
    "This patch appears to be neither close nor distant",
    "This patch appears to be slightly close",
    "This patch appears to be close",
    "This patch appears to be very close",
]


# --- rank prompts -------------------------------------------------------------------------------


def test_rank_prompts_in_paper_order_start_with_very_distant():
    assert rank_prompts() == PAPER_PROMPTS


def test_reversed_rank_prompts_start_with_very_close():
    assert rank_prompts(order="reversed") == PAPER_PROMPTS[::-1]


def test_rank_prompts_of_custom_words():
    assert rank_prompts(["far", "near"]) == [
        "This patch appears to be far",
        "This patch appears to be near",
    ]


def test_rank_prompts_reject_an_unknown_order_and_a_single_word():
    with pytest.raises(ConfigError, match="prompt_order='sideways'"):
        rank_prompts(order="sideways")
    with pytest.raises(ConfigError, match="at least 2 rank words"):
        rank_prompts(["far"])


# --- sample_patch_features ----------------------------------------------------------------------


def _cell_centres(rows: int, cols: int, height: int, width: int) -> torch.Tensor:
    """(rows, cols, 2) float64 input-pixel (x, y) of the cell centres of a (rows, cols) level."""
    x = (torch.arange(cols, dtype=torch.float64) + 0.5) * width / cols - 0.5
    y = (torch.arange(rows, dtype=torch.float64) + 0.5) * height / rows - 0.5
    return torch.stack(torch.meshgrid(x, y, indexing="xy"), dim=-1)


def test_points_at_cell_centres_pick_exactly_those_cells():
    # Input 8 x 12, level 4 x 6: cell (r, c) is centred on input pixel (2c + 0.5, 2r + 0.5).
    level = torch.rand(1, 5, 4, 6, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    points = _cell_centres(4, 6, 8, 12)  # lane r = the cells of row r, left to right
    assert points[1, 2].tolist() == [4.5, 2.5]

    feats = sample_patch_features([level], points, torch.zeros(4, dtype=torch.int64), (8, 12))

    expected = F.normalize(level[0].permute(1, 2, 0), dim=-1)  # (4, 6, 5): [r, c]
    assert feats.shape == (4, 6, 5)
    torch.testing.assert_close(feats, expected, rtol=0, atol=1e-12)


def test_points_between_cell_centres_interpolate_bilinearly():
    # Channels: the column index, the row index and 1. Input 8 x 12, level 4 x 6: input (x, y)
    # sits at cell coordinates ((x + 0.5) / 2 - 0.5, (y + 0.5) / 2 - 0.5).
    rows, cols = torch.meshgrid(torch.arange(4.0), torch.arange(6.0), indexing="ij")
    level = torch.stack([cols, rows, torch.ones(4, 6)]).double()[None]
    points = torch.tensor([[[3.0, 2.0], [9.0, 5.0], [0.5, 6.5]]], dtype=torch.float64)

    feats = sample_patch_features([level], points, torch.zeros(1, dtype=torch.int64), (8, 12))

    expected = torch.tensor([[1.25, 0.75, 1], [4.25, 2.25, 1], [0.0, 3.0, 1]], dtype=torch.float64)
    torch.testing.assert_close(feats[0], F.normalize(expected, dim=-1), rtol=0, atol=1e-12)


def test_each_lane_samples_its_own_image():
    levels = [torch.rand(2, 4, 2, 3, generator=torch.Generator().manual_seed(1))]
    centres = _cell_centres(2, 3, 8, 12)  # cells at x = 4c + 1.5, y = 4r + 1.5
    points = torch.stack([centres[0], centres[1], centres[1]])  # (3 lanes, 3 patches, 2)
    lane_image = torch.tensor([1, 0, 1])

    feats = sample_patch_features(levels, points, lane_image, (8, 12))

    own = F.normalize(levels[0].permute(0, 2, 3, 1), dim=-1)  # (B, rows, cols, D)
    torch.testing.assert_close(feats, torch.stack([own[1, 0], own[0, 1], own[1, 1]]))


def test_levels_are_normalised_before_they_are_averaged():
    # One big level along e0 and one small along e1: normalised first, each counts the same.
    big = torch.zeros(1, 2, 2, 3)
    big[:, 0] = 100.0
    small = torch.zeros(1, 2, 4, 6)
    small[:, 1] = 0.01
    points = _cell_centres(2, 3, 8, 12).reshape(1, 6, 2)

    feats = sample_patch_features([big, small], points, torch.zeros(1, dtype=torch.int64), (8, 12))

    expected = torch.full((1, 6, 2), 1 / math.sqrt(2))
    torch.testing.assert_close(feats, expected)


def test_sampled_features_are_unit_norm():
    generator = torch.Generator().manual_seed(2)
    levels = [torch.randn(2, 8, h, w, generator=generator) for h, w in ((8, 12), (4, 6), (2, 3))]
    points = torch.rand(5, 7, 2, generator=generator) * torch.tensor([23.0, 15.0])

    feats = sample_patch_features(levels, points, torch.tensor([0, 1, 0, 1, 1]), (16, 24))

    assert feats.shape == (5, 7, 8)
    torch.testing.assert_close(feats.norm(dim=-1), torch.ones(5, 7))


# --- CoarseDepthSensing -------------------------------------------------------------------------


def test_coarse_model_shares_the_modules_of_its_depth_net():
    net = create_depth_net("hybrid_tiny")

    model = CoarseDepthSensing.from_depth_net(net)

    assert model.encoder is net.encoder
    assert model.text is net.prompts.text
    assert model.prompts == PAPER_PROMPTS
    assert model.num_patches == 7


def test_text_features_are_unit_norm_prompt_features_without_grad():
    net = create_depth_net("hybrid_tiny")
    model = CoarseDepthSensing.from_depth_net(net)
    reversed_model = CoarseDepthSensing.from_depth_net(net, prompt_order="reversed")

    text = model.text_features()

    assert text.shape == (7, net.prompts.text.embed_dim)
    assert not text.requires_grad
    torch.testing.assert_close(text.norm(dim=-1), torch.ones(7))
    assert not torch.allclose(text[0], text[-1])
    torch.testing.assert_close(reversed_model.text_features(), text.flip(0))


def test_coarse_forward_gives_unit_norm_patch_features_with_gradients():
    net = create_depth_net("hybrid_tiny").train()
    model = CoarseDepthSensing.from_depth_net(net)
    images = torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(3))
    points = torch.rand(3, 7, 2, generator=torch.Generator().manual_seed(4)) * torch.tensor(
        [95.0, 63.0]
    )

    feats = model(images, points, torch.tensor([0, 1, 1]))

    assert feats.shape == (3, 7, net.prompts.text.embed_dim)
    torch.testing.assert_close(feats.norm(dim=-1), torch.ones(3, 7))
    (feats @ model.text_features().T).sum().backward()
    grads = [p.grad for p in model.encoder.parameters() if p.requires_grad]
    assert any(g is not None and g.abs().sum() > 0 for g in grads)


def test_freeze_dino_freezes_only_the_dino_tower():
    net = create_depth_net("hybrid_tiny")
    assert all(p.requires_grad for p in net.encoder.dino.parameters())

    CoarseDepthSensing.from_depth_net(net, freeze_dino=True)

    assert not any(p.requires_grad for p in net.encoder.dino.parameters())
    assert all(p.requires_grad for p in net.encoder.clip.parameters())


def test_freeze_dino_without_a_dino_tower_is_a_config_error():
    net = create_depth_net("hybrid_tiny", use_dino=False)
    with pytest.raises(ConfigError, match="no DINO tower"):
        CoarseDepthSensing.from_depth_net(net, freeze_dino=True)


def test_a_non_hybrid_net_has_no_towers_to_train():
    with pytest.raises(ConfigError, match="Hybrid-depth net"):
        CoarseDepthSensing.from_depth_net(create_depth_net("monodepth2_tiny"))


# --- predicted_farness --------------------------------------------------------------------------


def test_prompt_readout_is_minus_the_expected_prompt_index():
    text = torch.eye(7, dtype=torch.float64)
    patches = text[[0, 6]][None]  # (1 lane, 2 patches): prompt 0 ("very distant"), prompt 6
    e = math.exp(10.0)

    farness = predicted_farness(patches, text, logit_scale=10.0, readout="prompt")

    # softmax weights e^10 on the patch's own prompt, 1 on each of the 6 others.
    expected = torch.tensor([[-21 / (e + 6), -(6 * e + 15) / (e + 6)]], dtype=torch.float64)
    assert farness.shape == (1, 2)
    torch.testing.assert_close(farness, expected, rtol=0, atol=1e-12)
    assert farness[0, 0] > farness[0, 1]  # the "very distant" patch looks farther


def test_prompt_readout_of_a_patch_unlike_every_prompt_is_the_middle_rank():
    farness = predicted_farness(torch.zeros(2, 3, 7), torch.eye(7), 100.0, readout="prompt")
    torch.testing.assert_close(farness, torch.full((2, 3), -3.0))


def test_similarity_readout_is_minus_the_mean_prompt_similarity():
    text = torch.eye(7, dtype=torch.float64)
    half = 1 / math.sqrt(2)
    patches = torch.zeros(1, 3, 7, dtype=torch.float64)
    patches[0, 0, 0] = 1.0  # cosines (1, 0, ..., 0)
    patches[0, 1, 6] = 1.0  # cosines (0, ..., 0, 1)
    patches[0, 2, :2] = half  # cosines (h, h, 0, ..., 0)

    farness = predicted_farness(patches, text, logit_scale=10.0)

    expected = torch.tensor([[-1 / 7, -1 / 7, -2 * half / 7]], dtype=torch.float64)
    torch.testing.assert_close(farness, expected, rtol=0, atol=1e-12)
    torch.testing.assert_close(
        predicted_farness(patches, text, logit_scale=10.0, readout="similarity"), expected
    )


def test_unknown_readout_is_a_config_error():
    with pytest.raises(ConfigError, match="readout='mean'"):
        predicted_farness(torch.zeros(1, 2, 3), torch.eye(3), 1.0, readout="mean")


@pytest.mark.slow
def test_full_size_coarse_stage_ranks_in_the_1024_d_text_space():
    """The paper's towers: patch and prompt features in RN50's 1024-d text space, and the losses
    reach the fusion of the last level."""
    from hybriddepth.losses import intramodal_rank_loss, language_rank_loss

    net = create_depth_net("hybrid_rn50_vitb14")
    model = CoarseDepthSensing.from_depth_net(net)
    points = torch.stack(
        [torch.linspace(40, 200, 7), torch.linspace(100, 220, 7)], dim=-1
    ).unsqueeze(0)
    feats = model(torch.rand(2, 3, 224, 320), points.repeat(2, 1, 1), torch.tensor([0, 1]))
    text = model.text_features()
    assert feats.shape == (2, 7, 1024) and text.shape == (7, 1024)
    loss = language_rank_loss(feats, text, 1 / 0.07) + intramodal_rank_loss(feats, feats.flip(0))
    loss.backward()
    assert net.encoder.proj[3].weight.grad is not None
    assert net.encoder.dino.model.blocks[0].attn.qkv.weight.grad is not None
