"""Tests of the pose metrics: ATE by hand, chained trajectories, snippet evaluation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hybriddepth.errors import DataError
from hybriddepth.eval import compute_ate, evaluate_pose_snippets, trajectory_xyz


def pose(yaw_deg: float = 0.0, translation=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A 4x4 rigid transform: rotation about the camera's y axis (down), then translation."""
    yaw = math.radians(yaw_deg)
    transform = np.eye(4)
    transform[:3, :3] = [
        [math.cos(yaw), 0, math.sin(yaw)],
        [0, 1, 0],
        [-math.sin(yaw), 0, math.cos(yaw)],
    ]
    transform[:3, 3] = translation
    return transform


def test_ate_of_a_scaled_offset_trajectory_is_zero():
    gt = np.random.default_rng(0).normal(size=(5, 3))
    pred = (gt - gt[0]) / 3.0 + [10.0, -2.0, 5.0]
    assert compute_ate(gt, pred) == pytest.approx(0.0, abs=1e-12)


def test_ate_by_hand():
    gt = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    pred = np.array([[0.0, 0, 0], [1, 1, 0], [2, 0, 0]])
    # scale = sum(gt * pred) / sum(pred^2) = (1 + 4) / (2 + 4) = 5/6
    # residuals scale * pred - gt: (-1/6, 5/6, 0) and (-1/3, 0, 0); squares sum to 30/36 = 5/6
    assert compute_ate(gt, pred) == pytest.approx(math.sqrt(5 / 6) / 3)  # / N outside the sqrt
    # aligned at the first point: moving both trajectories changes nothing
    assert compute_ate(gt + 7.0, pred - 3.0) == pytest.approx(math.sqrt(5 / 6) / 3)


def test_ate_of_a_motionless_prediction():
    gt = np.array([[0.0, 0, 0], [3, 4, 0]])
    assert compute_ate(gt, np.zeros((2, 3))) == pytest.approx(5 / 2)  # scale 0: the GT's own length


def test_trajectory_of_constant_forward_steps():
    steps = np.stack([pose(translation=(0, 0, 1.5))] * 4)
    expected = np.array([[0, 0, 1.5 * k] for k in range(5)])
    np.testing.assert_allclose(trajectory_xyz(steps), expected)
    np.testing.assert_array_equal(trajectory_xyz(np.zeros((0, 4, 4))), np.zeros((1, 3)))


def test_trajectory_turns_with_the_camera():
    # Forward 1 m, turning 90 degrees about y: the second step goes along the first camera's x.
    step = pose(90.0, (0, 0, 1))
    np.testing.assert_allclose(
        trajectory_xyz(np.stack([step, step])), [[0, 0, 0], [0, 0, 1], [1, 0, 1]], atol=1e-12
    )


def test_perfect_scaled_prediction_on_a_curve():
    gt_global = np.stack(
        [pose(10.0 * i, (5 * math.sin(0.2 * i), 0, 5 * math.cos(0.2 * i))) for i in range(9)]
    )
    gt_relative = np.linalg.inv(gt_global[:-1]) @ gt_global[1:]
    pred = gt_relative.copy()
    pred[:, :3, 3] *= 0.3  # monocular predictions know translation only up to scale
    result = evaluate_pose_snippets(pred, gt_global)
    assert result["count"] == 9 - 4
    assert result["mean"] == pytest.approx(0.0, abs=1e-12)
    assert result["std"] == pytest.approx(0.0, abs=1e-12)


def test_noisy_straight_trajectory():
    num_frames, sigma = 20, 0.01
    gt_global = np.stack([pose(translation=(0, 0, float(i))) for i in range(num_frames)])
    noise = np.random.default_rng(1).normal(scale=sigma, size=(num_frames - 1, 3))
    pred = np.stack([pose(translation=(0, 0, 0.5)) for _ in range(num_frames - 1)])
    pred[:, :3, 3] += noise
    result = evaluate_pose_snippets(pred, gt_global, snippet_length=5)
    assert result["count"] == num_frames - 4
    # The least-squares scale does at least as well as the true one (2), which bounds each window.
    bounds = []
    for start in range(num_frames - 4):
        pred_xyz = np.vstack([np.zeros(3), np.cumsum(pred[start : start + 4, :3, 3], axis=0)])
        gt_xyz = np.array([[0, 0, k] for k in range(5)])
        bounds.append(np.sqrt(np.sum((2 * pred_xyz - gt_xyz) ** 2)) / 5)
    assert 0 < result["mean"] <= np.mean(bounds)
    assert result["std"] > 0


@pytest.mark.parametrize(
    ("pred_shape", "gt_shape", "snippet_length", "message"),
    [
        ((9, 4, 4), (9, 4, 4), 5, r"\(8, 4, 4\); found \(9, 4, 4\)"),
        ((8, 4, 4), (9, 3, 4), 5, r"gt_global must have shape \(N, 4, 4\); found \(9, 3, 4\)"),
        ((3, 4, 4), (4, 4, 4), 5, "at least snippet_length = 5"),
        ((8, 4, 4), (9, 4, 4), 1, "at least 2"),
    ],
)
def test_snippet_shape_errors(pred_shape, gt_shape, snippet_length, message):
    gt = np.tile(np.eye(4)[: gt_shape[1]], (gt_shape[0], 1, 1))
    pred = np.tile(np.eye(4), (pred_shape[0], 1, 1))
    with pytest.raises(DataError, match=message):
        evaluate_pose_snippets(pred, gt, snippet_length)


def test_ate_shape_errors():
    with pytest.raises(DataError, match=r"pred_xyz must have shape \(3, 3\); found \(4, 3\)"):
        compute_ate(np.zeros((3, 3)), np.zeros((4, 3)))
    with pytest.raises(DataError, match=r"gt_xyz must have shape \(N, 3\)"):
        compute_ate(np.zeros((3, 2)), np.zeros((3, 2)))
    with pytest.raises(DataError, match="relative_poses"):
        trajectory_xyz(np.zeros((2, 3, 4)))
