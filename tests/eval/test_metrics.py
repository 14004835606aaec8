"""Tests of the depth metrics against arithmetic done by hand on a few pixels."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hybriddepth.errors import DataError
from hybriddepth.eval import (
    METRIC_NAMES,
    DepthMetricAccumulator,
    compute_depth_errors,
    format_metrics_table,
)

PERFECT = {
    "abs_rel": 0.0,
    "sq_rel": 0.0,
    "rmse": 0.0,
    "rmse_log": 0.0,
    "a1": 1.0,
    "a2": 1.0,
    "a3": 1.0,
}


def test_hand_computed_errors():
    # gt = [1, 2, 4], pred = [1, 1, 8]: differences g - p = [0, 1, -4].
    metrics = compute_depth_errors(np.array([1.0, 2.0, 4.0]), np.array([1.0, 1.0, 8.0]))
    assert metrics["abs_rel"] == pytest.approx((0 / 1 + 1 / 2 + 4 / 4) / 3)  # 0.5
    assert metrics["sq_rel"] == pytest.approx((0 / 1 + 1 / 2 + 16 / 4) / 3)  # 1.5
    assert metrics["rmse"] == pytest.approx(math.sqrt((0 + 1 + 16) / 3))
    # ln g - ln p = [0, ln 2, ln 4 - ln 8 = -ln 2]
    assert metrics["rmse_log"] == pytest.approx(math.sqrt(2 * math.log(2) ** 2 / 3))
    # max(g/p, p/g) = [1, 2, 2]: only the first pixel is under 1.25, 1.5625 and 1.953125.
    for name in ("a1", "a2", "a3"):
        assert metrics[name] == pytest.approx(1 / 3)
    assert tuple(metrics) == METRIC_NAMES


def test_thresholds_separate_a1_a2_a3():
    # max(g/p, p/g) = [1.2, 1.5, 1.8, 2.0] against 1.25, 1.25^2 = 1.5625, 1.25^3 = 1.953125.
    gt = np.array([1.2, 3.0, 9.0, 10.0])
    pred = np.array([1.0, 2.0, 5.0, 20.0])
    metrics = compute_depth_errors(gt, pred)
    assert (metrics["a1"], metrics["a2"], metrics["a3"]) == (0.25, 0.5, 0.75)


def test_perfect_prediction():
    gt = np.array([0.5, 3.0, 79.0])
    assert compute_depth_errors(gt, gt.copy()) == PERFECT


def test_torch_inputs_give_the_numpy_values():
    gt = [1.0, 2.0, 4.0]
    pred = [1.0, 1.0, 8.0]
    expected = compute_depth_errors(np.array(gt), np.array(pred))
    from_torch = compute_depth_errors(torch.tensor(gt), torch.tensor(pred))
    assert from_torch == pytest.approx(expected, rel=1e-12)
    assert all(isinstance(value, float) for value in from_torch.values())


@pytest.mark.parametrize(
    ("gt", "pred", "message"),
    [
        ([1.0, 2.0], [1.0], "same pixels"),
        ([], [], "at least one"),
        ([1.0, 2.0], [1.0, 0.0], "> 0"),
        ([1.0, np.nan], [1.0, 1.0], "> 0"),
    ],
)
def test_invalid_inputs(gt, pred, message):
    with pytest.raises(DataError, match=message):
        compute_depth_errors(np.array(gt), np.array(pred))


def test_accumulator_averages_per_image_not_per_pixel():
    accumulator = DepthMetricAccumulator()
    accumulator.add(np.array([5.0]), np.array([5.0]))  # one pixel, abs_rel 0
    accumulator.add(np.array([1.0, 2.0, 4.0]), np.array([1.0, 1.0, 8.0]))  # three, abs_rel 0.5
    mean = accumulator.mean()
    assert accumulator.count == 2
    assert mean["abs_rel"] == pytest.approx((0.0 + 0.5) / 2)  # per pixel it would be 1.5 / 4
    assert mean["a1"] == pytest.approx((1.0 + 1 / 3) / 2)


def test_accumulator_takes_metric_dicts():
    accumulator = DepthMetricAccumulator()
    added = accumulator.add({**PERFECT, "extra": 7.0})
    accumulator.add(dict.fromkeys(METRIC_NAMES, 1.0))
    assert added == PERFECT
    assert accumulator.mean() == dict.fromkeys(METRIC_NAMES, 0.5) | {
        "a1": 1.0,
        "a2": 1.0,
        "a3": 1.0,
    }


def test_accumulator_errors():
    accumulator = DepthMetricAccumulator()
    with pytest.raises(ValueError, match="no image"):
        accumulator.mean()
    with pytest.raises(KeyError, match="rmse_log"):
        accumulator.add({"abs_rel": 0.1})
    with pytest.raises(TypeError):
        accumulator.add([1.0, 2.0])


def test_format_metrics_table():
    metrics = dict(
        zip(METRIC_NAMES, [0.1154, 0.9031, 4.8632, 0.1934, 0.877, 0.9591, 0.9812], strict=True)
    )
    text = format_metrics_table(metrics, extra={"protocol": "eigen", "ratio": 31.23456})
    lines = text.splitlines()
    assert lines[:2] == ["protocol: eigen", "ratio: 31.235"]
    assert [cell.strip() for cell in lines[2].split("|")] == list(METRIC_NAMES)
    assert [cell.strip() for cell in lines[3].split("|")] == [
        "0.115", "0.903", "4.863", "0.193", "0.877", "0.959", "0.981"
    ]  # fmt: skip
    assert len(lines[2]) == len(lines[3])  # aligned columns
    assert format_metrics_table(metrics).splitlines() == lines[2:]
