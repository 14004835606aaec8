"""The BEVDet nets: shapes, the stride-16 features of both image encoders, learning one batch."""

from __future__ import annotations

import pytest
import torch

from hybriddepth.bev.centerhead import encode_targets, head_loss
from hybriddepth.bev.data import NuScenesBEVDataset, collate
from hybriddepth.bev.model import create_bev_net
from hybriddepth.data.synthetic import nuscenes as N
from hybriddepth.errors import ConfigError


@pytest.fixture(scope="module")
def batch(nuscenes_world):
    data = NuScenesBEVDataset(
        nuscenes_world, N.VERSION, "synthetic_train", (64, 176), ("car", "pedestrian")
    )
    return collate([data[0], data[1]])


@pytest.mark.parametrize("name", ["bevdet_r50_tiny", "bevdet_hybrid_tiny"])
def test_each_tiny_bevdet_maps_six_cameras_to_its_bev_maps(name, batch):
    torch.manual_seed(0)
    net = create_bev_net(name)
    features = net.image_encoder(batch["images"].flatten(0, 1))
    assert features.shape == (12, net.config.feature_channels, 4, 11)  # stride 16
    outputs = net(batch["images"], batch["geometry"])
    assert [tuple(o["heatmap"].shape) for o in outputs] == [(2, 2, 64, 64)]  # one task
    with pytest.raises(ConfigError, match="takes 64x176 images, got 96x176"):
        net(torch.rand(2, 6, 3, 96, 176), batch["geometry"])


def test_the_full_size_bevdet_r50_is_bevdets_shape():
    net = create_bev_net("bevdet_r50", pretrained=False)
    assert net.config.grid.size == (128, 128, 1) and net.view_transformer.depth_bins == 59
    assert net.view_transformer.depth_net.out_channels == 59 + 64
    body = sum(p.numel() for p in net.image_encoder.body.parameters())
    assert 23.4e6 < body < 23.6e6  # ResNet-50's stages up to layer4, no classifier


def test_a_tiny_bevdet_learns_a_batch(batch):
    torch.manual_seed(0)
    net = create_bev_net("bevdet_r50_tiny")
    config = net.config
    targets = encode_targets(batch["boxes"], batch["labels"], config.grid, config.head)
    optimizer = torch.optim.AdamW(net.parameters(), lr=2e-3)
    losses = []
    for _ in range(8):
        loss = sum(
            head_loss(net(batch["images"], batch["geometry"]), targets, config.head).values()
        )
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert sum(losses[-2:]) < 0.7 * sum(losses[:2]), losses


def test_the_hybrid_encoder_starts_from_a_stage_1_file_or_a_trained_stage_2_run(
    tmp_path, write_depth_net
):
    from hybriddepth.checkpoint import CheckpointError, save_stage1
    from hybriddepth.models import create_depth_net

    torch.manual_seed(1)
    coarse = create_depth_net("hybrid_tiny")
    stage1 = save_stage1(tmp_path / "coarse/stage1.safetensors", coarse.stage1_modules(), {})
    run = tmp_path / "fine"
    run.mkdir()
    fine = write_depth_net(run / "depth_net.safetensors", "hybrid_tiny")
    for source, expected, parts in (
        (stage1, coarse, ("encoder.",)),
        (stage1.parent, coarse, ("encoder.",)),
        (run, fine, ("encoder.", "prompts.tokens")),
    ):
        net = create_bev_net("bevdet_hybrid_tiny", init_from=str(source)).image_encoder.net
        theirs = expected.state_dict()
        for key, value in net.state_dict().items():
            if key.startswith(parts):
                torch.testing.assert_close(value, theirs[key], rtol=0, atol=0)
    other = tmp_path / "other"
    other.mkdir()
    write_depth_net(other / "depth_net.safetensors", "monodepth2_tiny")
    with pytest.raises(CheckpointError, match="monodepth2_tiny"):
        create_bev_net("bevdet_hybrid_tiny", init_from=str(other))
