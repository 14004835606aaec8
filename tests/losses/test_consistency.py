"""Mono-ViFI's log-depth consistency against hand-computed values: what it is at beta 0.5."""

import math

import pytest
import torch

from hybriddepth.losses import log_depth_consistency


def test_hand_computed_per_image_then_averaged_over_the_batch():
    target = torch.ones(2, 1, 1, 2)
    pred = torch.tensor([[[[math.e, 1.0]]], [[[math.e**2, math.e**-2]]]])
    # image 0: d = (1, 0): mean d^2 = 0.5, mean d = 0.5 -> 0.5 - 0.5 * 0.25 = 0.375
    # image 1: d = (2, -2): mean d^2 = 4, mean d = 0 -> 4
    assert log_depth_consistency(pred, target).item() == pytest.approx((0.375 + 4) / 2, rel=1e-6)


def test_at_beta_one_half_a_scaled_prediction_is_not_free():
    target = torch.rand(3, 1, 4, 5) * 50 + 1
    for k in (0.5, 2.0, 5.4):
        found = log_depth_consistency(k * target, target).item()
        assert found == pytest.approx(0.5 * math.log(k) ** 2, rel=1e-5)
        assert log_depth_consistency(k * target, target, beta=1.0).item() == pytest.approx(
            0.0, abs=1e-6
        )


def test_only_the_masked_pixels_count():
    target = torch.ones(1, 1, 2, 2)
    pred = torch.tensor([[[[math.e, 1.0], [123.0, 1e-3]]]])
    mask = torch.tensor([[[[1.0, 1.0], [0.0, 0.0]]]])
    assert log_depth_consistency(pred, target, mask).item() == pytest.approx(0.375, rel=1e-6)
