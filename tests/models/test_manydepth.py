"""ManyDepth's matching machinery: depth bins, the adaptive range, the cost volume on the
procedural world with the true pose, its masks."""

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


def test_missing_values_take_the_pixels_largest_cost(frames):
    bins = depth_bins(1.0, 80.0, 96, "inverse")
    cost, missing = _match(frames, frames["pose"], bins)
    partly = (missing.sum(1) > 0) & (missing.sum(1) < 96)
    assert partly.any()
    b, y, x = [int(i[0]) for i in partly.nonzero(as_tuple=True)]
    column, gaps = cost[b, :, y, x], missing[b, :, y, x] > 0
    assert torch.all(column[gaps] == column[~gaps].max())


# --- the multi-frame nets ---------------------------------------------------------------------


def _camera(batch: int, height: int, width: int) -> PinholeCamera:
    """KITTI's normalised intrinsics in pixels of a (height, width) grid."""
    K = torch.eye(4)
    K[0, 0], K[0, 2] = 0.58 * width, 0.5 * width
    K[1, 1], K[1, 2] = 1.92 * height, 0.5 * height
    return PinholeCamera.from_K(K.expand(batch, 4, 4).clone())


def test_the_encoders_split_into_stem_and_trunk_without_changing_the_features():
    from hybriddepth.models.resnet import ResnetEncoder
    from hybriddepth.models.towers import ClipVisualTower, create_clip

    torch.manual_seed(0)
    images = torch.rand(2, 3, 64, 96)
    resnet = ResnetEncoder("resnet18", layers=(1, 1, 1, 1), channels=(8, 16, 32, 64)).eval()
    stem = resnet.stem(images)
    assert [s.shape[-1] for s in stem] == [48, 24]  # strides 2 and 4
    for whole, part in zip(resnet(images), [*stem, *resnet.trunk(stem[1])], strict=True):
        assert torch.equal(whole, part)
    clip = ClipVisualTower.from_clip(create_clip("RN50", tiny=True)).eval()
    first = clip.stem(images)
    assert first.shape[-2:] == (16, 24)
    for whole, part in zip(clip(images), [first, *clip.trunk(first)], strict=True):
        assert torch.equal(whole, part)


@pytest.mark.parametrize("name", ["manydepth_tiny", "manydepth_hybrid_tiny"])
def test_a_multi_frame_net_honours_the_depth_net_contract(name):
    from hybriddepth.models import create_depth_net, is_multi_frame

    torch.manual_seed(0)
    net = create_depth_net(name).eval()
    assert is_multi_frame(name) and not is_multi_frame("monodepth2_tiny")
    images = torch.rand(2, 3, 64, 192)
    camera = _camera(2, 16, 48)
    with torch.no_grad():
        alone = net(images)
        disps, matching = net.forward_matching(images)
        assert {s: tuple(d.shape) for s, d in alone.items()} == {
            s: (2, 1, 64 // 2**s, 192 // 2**s) for s in range(4)
        }
        # no lookups is the zero cost volume: every pose zero gives the same disparities
        zero = net(images, torch.rand(2, 1, 3, 64, 192), torch.zeros(2, 1, 4, 4), camera)
        pose = torch.eye(4).expand(2, 1, 4, 4).clone()
        pose[..., 2, 3] = -0.3  # the camera moved forward
        moved = net(images, torch.rand(2, 1, 3, 64, 192), pose, camera)
    assert all(torch.equal(alone[s], disps[s]) and torch.equal(alone[s], zero[s]) for s in alone)
    assert not torch.equal(alone[0], moved[0])
    assert matching.confidence.shape == (2, 16, 48) and float(matching.confidence.max()) == 0
    assert torch.all(matching.lowest_cost_depth == net.bins()[0])
    keys = net.state_dict()
    assert keys["tracker.min_depth"].item() == pytest.approx(0.1)
    assert keys["tracker.max_depth"].item() == pytest.approx(10.0)


def test_the_tracked_bin_range_is_saved_and_restored_with_the_net(tmp_path):
    from hybriddepth.checkpoint import NetworkCard, load_network, save_network
    from hybriddepth.models import create_depth_net

    net = create_depth_net("manydepth_tiny", binning="inverse")
    net.tracker.update(torch.full((2, 1, 4, 4), 3.0))
    card = NetworkCard(
        "depth", "manydepth_tiny", {"binning": "inverse"}, height=64, width=96, matching_frames=1
    )
    path = save_network(tmp_path / "net.safetensors", net, card)
    loaded, _ = load_network(path)
    assert loaded.tracker.min_depth.item() == net.tracker.min_depth.item() != pytest.approx(0.1)
    assert torch.equal(loaded.bins(), net.bins())
    assert loaded.bins()[0] > 0.1  # the moved range, inverse-spaced
    with pytest.raises(ConfigError, match="binning"):
        create_depth_net("manydepth_tiny", binning="log")


def test_the_hybrid_multi_frame_net_loads_the_single_frame_nets_stage1_parts(tmp_path):
    from hybriddepth.checkpoint import load_stage1, save_stage1
    from hybriddepth.models import create_depth_net

    single = create_depth_net("hybrid_tiny", align="concat")
    path = save_stage1(tmp_path / "stage1.safetensors", single.stage1_modules(), {})
    multi = create_depth_net("manydepth_hybrid_tiny", align="concat", dino_trainable="none")
    load_stage1(multi, path)
    for group, module in single.stage1_modules().items():
        theirs = multi.stage1_modules()[group].state_dict()
        assert all(torch.equal(v, theirs[k]) for k, v in module.state_dict().items()), group
    dino = multi.hybrid.encoder.dino
    assert not any(p.requires_grad for p in dino.parameters())
    assert any(p.requires_grad for p in multi.hybrid.encoder.clip.parameters())
    multi.train()
    assert not dino.training and multi.hybrid.encoder.clip.training


class _FixedPose(torch.nn.Module):
    """A pose net that answers every pair with the same motion: 1 unit forward per frame."""

    def forward(self, pair: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        batch = len(pair)
        translation = torch.tensor([0.0, 0.0, 1.0]).expand(batch, 1, 3)
        return torch.zeros(batch, 1, 3), translation


def test_lookup_poses_chain_the_consecutive_pairs_and_zero_the_absent_frames():
    from hybriddepth.models.matching import lookup_frame_ids, lookup_poses

    assert lookup_frame_ids(3) == (-1, -2, -3)
    with pytest.raises(ConfigError, match="at least 1"):
        lookup_frame_ids(0)
    current, lookups = torch.rand(2, 3, 8, 8), torch.rand(2, 3, 3, 8, 8)
    present = torch.tensor([[True, True, True], [True, False, False]])
    poses = lookup_poses(_FixedPose(), current, lookups, present)
    # the pose net maps the earlier camera to the later one (1 forward); inverted and chained,
    # the current camera sits 1, 2, 3 units ahead of frames -1, -2, -3
    assert poses.shape == (2, 3, 4, 4)
    assert poses[0, :, 2, 3].tolist() == [-1.0, -2.0, -3.0]
    assert torch.equal(poses[0, :, :3, :3], torch.eye(3).expand(3, 3, 3))
    assert poses[1, 0, 2, 3].item() == -1.0 and float(poses[1, 1:].abs().max()) == 0
    given = torch.eye(4).expand(2, 4, 4).clone()
    given[:, 2, 3] = -5.0
    assert lookup_poses(_FixedPose(), current, lookups, first=given)[0, :, 2, 3].tolist() == [
        -5.0,
        -6.0,
        -7.0,
    ]


def test_the_evaluation_modes_match_as_the_reference_does():
    from hybriddepth.models import create_depth_net
    from hybriddepth.models.matching import infer_with_lookups

    torch.manual_seed(0)
    net = create_depth_net("manydepth_tiny").eval()
    images, lookups = torch.rand(2, 3, 64, 192), torch.rand(2, 1, 3, 64, 192)
    camera = _camera(2, 16, 48)
    with torch.no_grad():
        zero = infer_with_lookups(
            net, _FixedPose(), images, lookups, camera, mode="zero_cost_volume"
        )
        previous = infer_with_lookups(net, _FixedPose(), images, lookups, camera)
        static = infer_with_lookups(
            net, _FixedPose(), images, lookups, camera, mode="static_camera"
        )
        same = infer_with_lookups(
            net, _FixedPose(), images, images[:, None], camera, mode="previous"
        )
        absent = infer_with_lookups(
            net, _FixedPose(), images, lookups, camera, torch.tensor([[False], [True]])
        )
    assert torch.equal(zero[0], net(images)[0])
    assert not torch.equal(previous[0], zero[0])
    assert torch.equal(static[0], same[0])  # the current frame as the lookup
    assert torch.equal(absent[0][0], zero[0][0]) and torch.equal(absent[0][1], previous[0][1])
    with pytest.raises(ConfigError, match="matching mode"):
        infer_with_lookups(net, _FixedPose(), images, lookups, camera, mode="future")


@pytest.mark.slow
@pytest.mark.parametrize("name, stem_channels", [("manydepth_r18", 64), ("manydepth_hybrid", 256)])
def test_full_size_multi_frame_nets_match_the_previous_frame_at_640x192(name, stem_channels):
    from hybriddepth.models import create_depth_net

    torch.manual_seed(0)
    net = create_depth_net(name).eval()
    assert net.reduce[0].in_channels == stem_channels + 96
    assert net.reduce[0].out_channels == stem_channels
    images, lookups = torch.rand(1, 3, 192, 640), torch.rand(1, 1, 3, 192, 640)
    camera = _camera(1, 48, 160)
    pose = torch.eye(4)[None, None].clone()
    pose[..., 2, 3] = -0.2
    with torch.no_grad():
        disps, matching = net.forward_matching(images, lookups, pose, camera)
    assert {s: tuple(d.shape) for s, d in disps.items()} == {
        s: (1, 1, 192 // 2**s, 640 // 2**s) for s in range(4)
    }
    assert matching.confidence.shape == matching.lowest_cost_depth.shape == (1, 48, 160)
    assert 0 < float(matching.confidence.mean()) < 1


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
