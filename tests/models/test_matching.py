"""ManyDepth's matching: depth bins, the tracker, masks and the cost volume on hand-built
cases and on a frame pair of the procedural world."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hybriddepth.data import kitti
from hybriddepth.data.io import read_uint16_png
from hybriddepth.data.synthetic import generate_world, resolve_config
from hybriddepth.errors import ConfigError
from hybriddepth.geometry import PinholeCamera
from hybriddepth.models.matching import (
    DepthBinTracker,
    confidence_mask,
    cost_volume,
    depth_bins,
    lowest_cost_depth,
    matching_mask,
)


def test_linear_and_inverse_bins():
    linear = depth_bins(1.0, 10.0, 10, "linear")
    torch.testing.assert_close(linear, torch.arange(1.0, 11.0))
    inverse = depth_bins(2.0, 8.0, 4, "inverse")
    # evenly spaced in 1/depth from 1/8 to 1/2, returned nearest first
    torch.testing.assert_close(1 / inverse, torch.tensor([0.5, 0.375, 0.25, 0.125]))
    assert torch.all(inverse[1:] > inverse[:-1])
    with pytest.raises(ConfigError, match="binning='log'"):
        depth_bins(1.0, 10.0, binning="log")
    with pytest.raises(ConfigError, match="0 < min_depth < max_depth"):
        depth_bins(5.0, 1.0)


def test_the_tracker_follows_the_teacher_with_the_reference_average():
    tracker = DepthBinTracker()
    assert (float(tracker.min_depth), float(tracker.max_depth)) == pytest.approx((0.1, 10.0))
    assert tracker.min_depth.dtype == torch.float32  # every device, MPS included, has float32
    depth = torch.full((2, 1, 4, 6), 5.0)
    depth[0, 0, 0, 0], depth[1, 0, 0, 0] = 3.0, 1.0  # per-image minima 3 and 1: mean 2
    depth[0, 0, 1, 1] = 7.0  # per-image maxima 7 and 5: mean 6
    tracker.update(depth)
    assert float(tracker.min_depth) == pytest.approx(0.99 * 0.1 + 0.01 * 2 * 0.9)
    assert float(tracker.max_depth) == pytest.approx(0.99 * 10 + 0.01 * 6 * 1.1)
    tracker.update(torch.full((1, 1, 2, 2), 0.05), floor=0.2)  # below the floor: the floor counts
    assert float(tracker.min_depth) == pytest.approx(0.99 * (0.99 * 0.1 + 0.01 * 1.8) + 0.01 * 0.2)
    # the range is part of the state: checkpoints keep it
    restored = DepthBinTracker()
    restored.load_state_dict(tracker.state_dict())
    assert float(restored.max_depth) == float(tracker.max_depth)
    assert set(tracker.state_dict()) == {"min_depth", "max_depth"}


def test_masks_on_constructed_cases():
    teacher = torch.full((1, 1, 1, 4), 10.0)
    matching = torch.tensor([[[[15.0, 25.0, 4.0, 5.5]]]])
    # within 100% of each other both ways: 15 and 5.5; 25 (+150%) and 4 (teacher +150%) are not
    assert matching_mask(teacher, matching).tolist() == [[[[True, False, False, True]]]]
    cost = torch.tensor([[[[0.0, 0.5]], [[0.2, 0.4]], [[0.3, 0.0]]]])  # (1, D=3, 1, 2)
    missing = torch.zeros_like(cost)
    assert confidence_mask(cost, missing).tolist() == [[[0.0, 0.0]]]
    bins = torch.tensor([1.0, 2.0, 3.0])
    assert lowest_cost_depth(cost, bins).tolist() == [[[2.0, 2.0]]]  # zeros are not minima
    full = torch.ones(1, 3, 1, 2)
    missing[0, 1, 0, 1] = 1
    assert confidence_mask(full, missing).tolist() == [[[1.0, 0.0]]]


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> dict:
    """Frame 1 of a small-world drive and its previous frame at stride 4, with the true pose
    (camera 2 of frame 1 -> camera 2 of frame 0) and the true depth."""
    out = tmp_path_factory.mktemp("world")
    generate_world(out, resolve_config("small", seed=3, drives=3, frames=3), progress=False)
    entry = next(
        e for e in kitti.read_split_file(out / "splits/synthetic/train_files.txt") if e.frame == 1
    )
    sample = kitti.KittiRawDataset(out / "kitti", [entry], 192, 640, frame_ids=(0, -1))[0]
    poses = kitti.read_poses_file(out / "kitti" / entry.folder / "poses.txt")  # camera 0 -> world
    calib = kitti.read_calib_file(out / "kitti" / kitti.raw_date(entry) / "calib_cam_to_cam.txt")
    P2 = calib["P_rect_02"].reshape(3, 4)
    to_camera2 = np.eye(4)
    to_camera2[0, 3] = P2[0, 3] / P2[0, 0]
    pose = to_camera2 @ np.linalg.inv(poses[0]) @ poses[1] @ np.linalg.inv(to_camera2)
    depth = read_uint16_png(kitti.raw_annotated_path(out / "kitti", entry)) / 256.0
    return {
        "current": sample["color"][2][0],
        "previous": sample["color"][2][1],
        "camera": PinholeCamera(sample["K"][2:3], sample["inv_K"][2:3]),
        "pose": torch.from_numpy(pose).float(),
        "depth": depth[2::4, 2::4],  # the stride-4 grid's pixel centres
    }


def _match(frames: dict, pose: torch.Tensor, bins: torch.Tensor):
    return cost_volume(
        frames["current"][None],
        frames["previous"][None, None],
        pose[None, None],
        frames["camera"],
        bins,
    )


def test_the_cost_volume_finds_the_true_depth_with_the_true_pose(frames):
    bins = depth_bins(1.0, 80.0, 96, "inverse")
    cost, missing = _match(frames, frames["pose"], bins)
    assert cost.shape == missing.shape == (1, 96, 48, 160)
    truth = frames["depth"]
    confident = confidence_mask(cost, missing)[0].numpy() > 0
    gray = frames["current"].mean(0).numpy()
    gradient = np.hypot(*np.gradient(gray))
    valid = (truth > 0) & confident
    textured = valid & (gradient > np.median(gradient[valid]))

    def within_10_percent(estimate):
        return float((np.abs(estimate - truth) / np.maximum(truth, 1e-6) < 0.1)[textured].mean())

    found = within_10_percent(lowest_cost_depth(cost, bins)[0].numpy())
    values = bins.numpy()
    chance = float(np.mean([(np.abs(values - d) / d < 0.1).mean() for d in truth[textured]]))
    backwards = frames["pose"].clone()
    backwards[:3, 3] *= -1  # the camera moving the wrong way
    wrong = within_10_percent(
        lowest_cost_depth(_match(frames, backwards, bins)[0], bins)[0].numpy()
    )
    # measured: 0.109 with the true pose, chance 0.014, the wrong-way pose 0.038
    assert textured.sum() > 2000
    assert found > 5 * chance and found > 2 * wrong and found > 0.08


def test_a_missing_lookup_frame_is_skipped(frames):
    bins = depth_bins(1.0, 80.0, 8)
    cost, missing = _match(frames, torch.zeros(4, 4), bins)
    assert bool(missing.all()) and float(cost.abs().max()) == 0
    assert float(confidence_mask(cost, missing).max()) == 0
    # the reference masks two pixels at every border of the current frame
    cost, missing = _match(frames, frames["pose"], bins)
    assert bool(missing[..., :2, :].all()) and bool(missing[..., :, -2:].all())


def test_the_cost_volume_measures_exactly_the_pixels_two_inside_every_border():
    """Constant features, the lookup one higher, one depth bin (2 m) and a pose that moves every
    pixel by half a pixel right and down (fx * t / z = 8 * 0.125 / 2): each pixel of the current
    grid lands well inside the lookup, so what is measured is the reference's mask of the current
    frame alone: rows and columns 2 .. n-3, at a cost of exactly 1."""
    height, width = 8, 10
    current = torch.full((1, 3, height, width), 0.3)
    camera = PinholeCamera.from_K(
        torch.tensor([[[8.0, 0, 4.5, 0], [0, 8.0, 3.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]]])
    )
    pose = torch.eye(4)
    pose[0, 3] = pose[1, 3] = 0.125
    cost, missing = cost_volume(
        current, (current + 1)[:, None], pose[None, None], camera, torch.tensor([2.0])
    )
    measured = torch.zeros(height, width, dtype=torch.bool)
    measured[2 : height - 2, 2 : width - 2] = True
    assert torch.equal(missing[0, 0] == 0, measured)
    torch.testing.assert_close(cost[0, 0][measured], torch.ones(int(measured.sum())))


def test_missing_values_take_the_pixels_largest_cost(frames):
    bins = depth_bins(1.0, 80.0, 96, "inverse")
    cost, missing = _match(frames, frames["pose"], bins)
    partly = (missing.sum(1) > 0) & (missing.sum(1) < 96)
    assert partly.any()
    b, y, x = [int(i[0]) for i in partly.nonzero(as_tuple=True)]
    column, gaps = cost[b, :, y, x], missing[b, :, y, x] > 0
    assert torch.all(column[gaps] == column[~gaps].max())


def test_the_cost_volume_stays_float32_under_bf16_autocast(frames):
    # under autocast the bins and the geometry would otherwise be rounded to bf16
    bins = depth_bins(1.0, 80.0, 96, "inverse")
    current, previous = frames["current"].bfloat16(), frames["previous"].bfloat16()
    args = (frames["pose"][None, None], frames["camera"], bins)
    exact = cost_volume(current[None].float(), previous[None, None].float(), *args)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        mixed = cost_volume(current[None], previous[None, None], *args)
    assert mixed[0].dtype == torch.float32
    assert torch.equal(mixed[0], exact[0]) and torch.equal(mixed[1], exact[1])
