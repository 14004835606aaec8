"""Tests of the Eigen protocol: Garg crop, masks, resizing, scaling, clamping, post-processing.

Predictions are built backwards from a wanted depth map (``disp_for_depth`` inverts the model's
disparity range), so each test knows exactly what the prediction is before the protocol sees it.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hybriddepth.errors import ConfigError, DataError
from hybriddepth.eval import (
    PROTOCOLS,
    EvalProtocol,
    eval_mask,
    evaluate_depth_maps,
    garg_crop,
    get_protocol,
    prepare_prediction,
)
from hybriddepth.geometry import post_process_disparity

# No crop and a fixed unit scale: what goes in is what is measured, bar the clamp.
PLAIN = EvalProtocol("plain", crop=None, median_scaling=False)


def disp_for_depth(
    depth: np.ndarray, min_depth: float = 0.1, max_depth: float = 100.0
) -> np.ndarray:
    """The sigmoid disparity whose scaled disparity is 1 / depth (inverse of the model range)."""
    return (1 / depth - 1 / max_depth) / (1 / min_depth - 1 / max_depth)


def random_gt(rng: np.random.Generator, shape=(30, 40)) -> np.ndarray:
    """A GT map with depths in [2, 70] m and about a third of the pixels missing (0)."""
    gt = rng.uniform(2.0, 70.0, shape)
    gt[rng.random(shape) < 0.3] = 0.0
    return gt


def test_presets():
    assert sorted(PROTOCOLS) == [
        "eigen",
        "eigen_benchmark",
        "eigen_benchmark_stereo",
        "eigen_stereo",
    ]
    eigen = get_protocol("eigen")
    assert (eigen.min_depth, eigen.max_depth, eigen.crop, eigen.gt_mask) == (
        1e-3,
        80.0,
        "garg",
        "range",
    )
    assert eigen.median_scaling and eigen.scale_factor == 1.0
    assert (eigen.model_min_depth, eigen.model_max_depth) == (0.1, 100.0)
    stereo = get_protocol("eigen_stereo")
    assert not stereo.median_scaling and stereo.scale_factor == 5.4
    benchmark = get_protocol("eigen_benchmark")
    assert (benchmark.crop, benchmark.gt_mask, benchmark.median_scaling) == (None, "positive", True)
    assert get_protocol("eigen_benchmark_stereo").scale_factor == 5.4


def test_unknown_protocol_lists_the_names():
    with pytest.raises(ConfigError, match="eigen_benchmark_stereo"):
        get_protocol("kitti")


@pytest.mark.parametrize(
    "fields",
    [
        {"crop": "center"},
        {"gt_mask": "all"},
        {"min_depth": 90.0},
        {"model_min_depth": 0.0},
        {"scale_factor": 0.0},
    ],
)
def test_invalid_protocol_fields(fields):
    with pytest.raises(ConfigError, match="bad"):
        EvalProtocol("bad", **fields)


def test_garg_crop_of_kitti_size():
    assert garg_crop(375, 1242) == (153, 371, 44, 1197)


def test_eigen_and_benchmark_masks_differ_as_specified():
    height, width = 375, 1242
    gt = np.full((height, width), 10.0)
    gt[200, 600] = 90.0  # inside the crop, beyond 80 m
    gt[201, 600] = 5e-4  # inside the crop, below 1e-3 m
    gt[202, 600] = 0.0  # no GT
    eigen = eval_mask(gt, "eigen")
    benchmark = eval_mask(gt, "eigen_benchmark")
    top, bottom, left, right = garg_crop(height, width)
    expected_eigen = np.zeros((height, width), bool)
    expected_eigen[top:bottom, left:right] = True
    expected_eigen[200:203, 600] = False
    np.testing.assert_array_equal(eigen, expected_eigen)
    np.testing.assert_array_equal(benchmark, gt > 0)  # no crop, no range
    assert benchmark[200, 600] and benchmark[201, 600] and benchmark[0, 0]
    assert not benchmark[202, 600]


def test_constant_disparity_gives_the_constant_depth_of_the_formula():
    depth = prepare_prediction(np.full((4, 6), 0.5), (8, 12), "eigen")
    assert depth.shape == (8, 12) and depth.dtype == np.float64
    np.testing.assert_allclose(depth, 1 / (1 / 100 + (1 / 0.1 - 1 / 100) * 0.5))  # 1 / 5.005


def test_resize_from_half_resolution_is_bilinear_with_half_pixel_centres():
    # 1 x 2 -> 1 x 4: output pixel x samples input (x + 0.5) / 2 - 0.5 = -0.25, 0.25, 0.75, 1.25,
    # clamped at the borders, as cv2.resize INTER_LINEAR does.
    scaled = np.array([[0.2, 1.0]])
    depth = prepare_prediction(disp_for_depth(1 / scaled), (1, 4), PLAIN)
    expected_disp = [0.2, 0.75 * 0.2 + 0.25 * 1.0, 0.25 * 0.2 + 0.75 * 1.0, 1.0]
    np.testing.assert_allclose(1 / depth[0], expected_disp)


def test_resize_of_a_ramp_from_half_resolution():
    height, width = 6, 8
    columns = np.arange(width)
    scaled = np.tile(0.1 + 0.05 * columns, (height, 1))  # a disparity ramp along x
    depth = prepare_prediction(
        torch.from_numpy(disp_for_depth(1 / scaled)), (2 * height, 2 * width), PLAIN
    )
    source_x = np.clip((np.arange(2 * width) + 0.5) / 2 - 0.5, 0, width - 1)
    np.testing.assert_allclose(1 / depth, np.tile(0.1 + 0.05 * source_x, (2 * height, 1)))


def test_prepare_prediction_rejects_a_batch():
    with pytest.raises(DataError, match=r"\(h, w\)"):
        prepare_prediction(np.zeros((1, 4, 6)), (8, 12), "eigen")


@pytest.mark.parametrize("protocol", ["eigen", "eigen_benchmark"])
@pytest.mark.parametrize("factor", [0.03, 1.0, 7.5])
def test_median_scaling_makes_a_scaled_prediction_perfect(protocol, factor):
    rng = np.random.default_rng(0)
    gt = random_gt(rng, (375, 1242))
    filled = np.where(gt > 0, gt, 20.0)
    result = evaluate_depth_maps([disp_for_depth(filled * factor)], [gt], protocol)
    assert result.metrics == pytest.approx(
        {"abs_rel": 0, "sq_rel": 0, "rmse": 0, "rmse_log": 0, "a1": 1, "a2": 1, "a3": 1}, abs=1e-9
    )
    assert result.ratio_median == pytest.approx(1 / factor)
    assert result.ratio_std == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("protocol", ["eigen_stereo", "eigen_benchmark_stereo"])
def test_stereo_scale_factor_makes_a_fifth_point_four_prediction_perfect(protocol):
    gt = random_gt(np.random.default_rng(1))
    filled = np.where(gt > 0, gt, 20.0)
    result = evaluate_depth_maps([disp_for_depth(filled / 5.4)], [gt], protocol)
    assert result.metrics["abs_rel"] == pytest.approx(0.0, abs=1e-9)
    assert result.metrics["a1"] == 1.0
    assert result.ratios == [] and result.ratio_median is None and result.ratio_std is None


def test_without_median_scaling_a_scaled_prediction_is_wrong():
    gt = np.full((10, 10), 20.0)
    result = evaluate_depth_maps([disp_for_depth(np.full((10, 10), 10.0))], [gt], PLAIN)
    assert result.metrics["abs_rel"] == pytest.approx(0.5)


def test_predictions_are_clamped_to_the_depth_range():
    gt = np.full((4, 4), 70.0)
    pred_depth = np.full((4, 4), 95.0)  # within the model's 100 m, beyond the protocol's 80 m
    result = evaluate_depth_maps([disp_for_depth(pred_depth)], [gt], PLAIN)
    assert result.metrics["abs_rel"] == pytest.approx((80 - 70) / 70)
    near = evaluate_depth_maps(
        [disp_for_depth(np.full((4, 4), 0.5))],
        [gt],
        EvalProtocol("n", crop=None, median_scaling=False, min_depth=1.0),
    )
    assert near.metrics["abs_rel"] == pytest.approx((70 - 1) / 70)


def test_median_ratios_are_reported_per_image():
    rng = np.random.default_rng(2)
    gts = [random_gt(rng) for _ in range(3)]
    factors = [0.5, 0.25, 0.2]  # ratios 2, 4, 5
    disps = [
        disp_for_depth(np.where(gt > 0, gt, 20.0) * f) for gt, f in zip(gts, factors, strict=True)
    ]
    result = evaluate_depth_maps(disps, gts, PROTOCOLS["eigen"])
    assert result.ratios == pytest.approx([2.0, 4.0, 5.0])
    assert result.ratio_median == pytest.approx(4.0)
    assert result.ratio_std == pytest.approx(np.std([0.5, 1.0, 1.25]))  # std of ratios / median
    assert result.num_images == 3 and len(result.per_image) == 3
    assert result.protocol == "eigen"


def test_metrics_are_the_mean_of_the_per_image_metrics():
    rng = np.random.default_rng(3)
    gts = [random_gt(rng), random_gt(rng, (20, 50))]
    disps = [rng.uniform(0.01, 0.2, (10, 12)), rng.uniform(0.01, 0.2, (5, 25))]
    result = evaluate_depth_maps(disps, gts, "eigen")
    for name, value in result.metrics.items():
        assert value == pytest.approx(np.mean([image[name] for image in result.per_image]))
    assert result.metrics["abs_rel"] > 0


def test_result_to_dict_is_json_and_table_names_the_protocol():
    gt = np.full((10, 10), 20.0)
    result = evaluate_depth_maps([disp_for_depth(np.full((5, 5), 10.0))], [gt], "eigen_benchmark")
    data = json.loads(json.dumps(result.to_dict()))
    assert data["protocol"] == "eigen_benchmark" and data["num_images"] == 1
    assert data["ratio_median"] == pytest.approx(2.0)
    assert set(data["metrics"]) == set(result.metrics)
    table = result.table().splitlines()
    assert table[0] == "protocol: eigen_benchmark"
    assert "median 2.000" in table[2]
    assert table[-2].split()[0] == "abs_rel"


def test_per_class_metrics_pool_each_class_s_pixels_over_images():
    rng = np.random.default_rng(5)
    gts = [random_gt(rng) / 2, random_gt(rng) / 2]  # twice their depth stays below the clamp
    labels = [rng.integers(0, 3, gt.shape) for gt in gts]  # 2 is outside the named classes
    # class 0 exact, class 1 predicted at twice its depth (abs rel 1, no pixel within 1.25)
    preds = [np.where(label == 1, 2 * gt, gt) for gt, label in zip(gts, labels, strict=True)]
    disps = [
        disp_for_depth(np.where(gt > 0, pred, 10.0)) for gt, pred in zip(gts, preds, strict=True)
    ]
    result = evaluate_depth_maps(disps, gts, PLAIN, labels, ("near", "far"))
    assert set(result.per_class) == {"near", "far"}
    expected_pixels = [
        sum(int(((g > 0) & (lab == c)).sum()) for g, lab in zip(gts, labels, strict=True))
        for c in (0, 1)
    ]
    assert [result.per_class[c]["pixels"] for c in ("near", "far")] == expected_pixels
    assert result.per_class["near"]["abs_rel"] == pytest.approx(0, abs=1e-9)
    assert result.per_class["near"]["a1"] == 1.0
    assert result.per_class["far"]["abs_rel"] == pytest.approx(1.0)
    assert result.per_class["far"]["a3"] == 0.0  # a ratio of 2 exceeds even 1.25 ** 3
    # pooled, not averaged per image: the squared error of all far pixels at once
    far_gt = np.concatenate([g[(g > 0) & (lab == 1)] for g, lab in zip(gts, labels, strict=True)])
    assert result.per_class["far"]["rmse"] == pytest.approx(np.sqrt(np.mean(far_gt**2)))
    assert evaluate_depth_maps(disps, gts, PLAIN).per_class == {}


def test_label_maps_must_fit_their_gt():
    gt = np.full((10, 10), 20.0)
    disp = [disp_for_depth(np.full((10, 10), 20.0))]
    with pytest.raises(DataError, match="2 label maps for 1 GT maps"):
        evaluate_depth_maps(disp, [gt], PLAIN, [np.zeros((10, 10))] * 2, ("a",))
    with pytest.raises(DataError, match=r"label map 0 is \(10, 9\) but its GT map is \(10, 10\)"):
        evaluate_depth_maps(disp, [gt], PLAIN, [np.zeros((10, 9))], ("a",))


def test_count_mismatch_is_a_data_error():
    gt = np.full((10, 10), 20.0)
    with pytest.raises(DataError, match="GT has 2 maps but there are 1 predictions"):
        evaluate_depth_maps([np.full((5, 5), 0.1)], [gt, gt], "eigen")
    with pytest.raises(DataError, match="no image"):
        evaluate_depth_maps([], [], "eigen")


def test_image_without_valid_gt_is_named():
    good = np.full((375, 1242), 20.0)
    bad = np.zeros((375, 1242))
    bad[:100] = 20.0  # only above the Garg crop
    disps = [np.full((6, 20), 0.1)] * 2
    with pytest.raises(DataError, match="GT map 1 has no pixel"):
        evaluate_depth_maps(disps, [good, bad], "eigen")
    assert evaluate_depth_maps(disps, [good, bad], "eigen_benchmark").num_images == 2


def test_post_process_blend_columns():
    width = 41  # linspace step 1/40: columns 0-2 sit at l <= 0.05, column 3 halfway up the ramp
    disp = np.full((2, 3, width), 1.0)
    flipped_back = np.full((2, 3, width), 3.0)
    out = post_process_disparity(disp, flipped_back)
    assert out.shape == disp.shape and out.dtype == disp.dtype
    row = out[0, 0]
    np.testing.assert_allclose(row[:3], 3.0)  # l_mask = 1: disp_flipped_back alone
    np.testing.assert_allclose(row[3], 0.5 * 3.0 + 0.5 * 2.0)  # l_mask = 0.5, rest the mean
    np.testing.assert_allclose(row[4:-4], 2.0)  # both masks 0: the mean
    np.testing.assert_allclose(row[-4], 0.5 * 1.0 + 0.5 * 2.0)  # r_mask = 0.5
    np.testing.assert_allclose(row[-3:], 1.0)  # r_mask = 1: disp alone
    np.testing.assert_array_equal(
        out, np.broadcast_to(row, out.shape)
    )  # the same along every row and image


def test_post_process_numpy_and_torch_agree():
    rng = np.random.default_rng(4)
    disp = rng.random((2, 1, 8, 30)).astype(np.float32)
    flipped_back = rng.random((2, 1, 8, 30)).astype(np.float32)
    from_numpy = post_process_disparity(disp, flipped_back)
    from_torch = post_process_disparity(torch.from_numpy(disp), torch.from_numpy(flipped_back))
    assert isinstance(from_torch, torch.Tensor) and from_torch.dtype == torch.float32
    assert isinstance(from_numpy, np.ndarray) and from_numpy.dtype == np.float32
    np.testing.assert_allclose(from_torch.numpy(), from_numpy, rtol=1e-6)


def test_post_process_shape_mismatch():
    with pytest.raises(DataError, match="same shape"):
        post_process_disparity(np.zeros((4, 8)), np.zeros((4, 9)))
