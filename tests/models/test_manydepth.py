"""ManyDepth's multi-frame nets: the stem/trunk split, the depth-net contract, saving the
tracked range, the stage-1 parts, lookup poses, the evaluation modes, the full-size nets."""

from __future__ import annotations

import pytest
import torch

from hybriddepth.errors import ConfigError
from hybriddepth.geometry import PinholeCamera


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
