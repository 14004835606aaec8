"""The interpolator's training: triplets and their augmentation, the cosine schedule, and a run of
``train_vfi`` on the tiny world that learns its triplets and writes what a run writes."""

from __future__ import annotations

import csv
import json
import math
import random

import numpy as np
import pytest
import torch

from hybriddepth.checkpoint import VFI_FILE, load_network
from hybriddepth.config import OptimConfig, VFIConfig, load_config
from hybriddepth.data.io import read_rgb
from hybriddepth.data.kitti import read_split_file
from hybriddepth.data.vfi import TripletAugmentation, TripletDataset
from hybriddepth.losses import psnr
from hybriddepth.train.task import build_optimizers
from hybriddepth.train.vfi import SCORES, train_vfi

NONE = dict(
    crop=None,
    channel_flip_prob=0.0,
    vertical_flip_prob=0.0,
    horizontal_flip_prob=0.0,
    time_reversal_prob=0.0,
)


def _frames() -> torch.Tensor:
    return torch.rand(3, 3, 8, 12, generator=torch.Generator().manual_seed(0))


def test_each_augmentation_moves_all_three_frames_alike():
    frames = _frames()
    assert torch.equal(TripletAugmentation(**NONE)(frames), frames)
    for key, expected in (
        ("channel_flip_prob", frames[:, [2, 1, 0]]),
        ("vertical_flip_prob", frames.flip(-2)),
        ("horizontal_flip_prob", frames.flip(-1)),
        ("time_reversal_prob", frames[[2, 1, 0]]),  # the middle frame stays the middle
    ):
        assert torch.equal(TripletAugmentation(**{**NONE, key: 1.0})(frames), expected), key


def test_one_crop_window_for_the_three_frames_anywhere_in_the_frame():
    frames = torch.arange(3 * 3 * 8 * 12, dtype=torch.float32).reshape(3, 3, 8, 12)
    crop = TripletAugmentation(**{**NONE, "crop": (4, 5)})
    random.seed(0)
    corners = set()
    for _ in range(1000):
        out = crop(frames)
        assert out.shape == (3, 3, 4, 5)
        top, left = divmod(int(out[0, 0, 0, 0].item()), 12)
        assert torch.equal(out, frames[..., top : top + 4, left : left + 5])
        corners.add((top, left))
    assert corners == {(t, u) for t in range(5) for u in range(8)}  # every window, by chance


def test_triplets_are_the_previous_middle_and_next_frames_of_a_line(world):
    split = world / "splits/synthetic/val_files.txt"
    entry = read_split_file(split)[0]
    image = read_rgb(world / "kitti" / entry.folder / "image_02/data" / f"{entry.frame:010d}.png")
    width, height = image.size  # at its own size: nothing resized
    triplets = TripletDataset(world / "kitti", str(split), height, width)
    frames = triplets[0]["frames"]
    folder = world / "kitti" / entry.folder / f"image_0{2 if entry.side == 'l' else 3}/data"
    for i, offset in enumerate((-1, 0, 1)):
        png = read_rgb(folder / f"{entry.frame + offset:010d}.png")
        expected = torch.from_numpy(np.array(png)).permute(2, 0, 1) / 255.0
        torch.testing.assert_close(frames[i], expected, atol=1e-6, rtol=0)


def test_the_cosine_schedule_anneals_per_step_to_its_floor():
    weight = torch.nn.Parameter(torch.zeros(1))
    optim = OptimConfig(optimizer="adamw", lr=1e-3, scheduler="cosine", cosine_min_lr=1e-4)
    built = build_optimizers([weight], optim, total_steps=10)
    optimizer, scheduler = built["optimizer"], built["lr_scheduler"]["scheduler"]
    assert built["lr_scheduler"]["interval"] == "step"
    for step in range(11):
        expected = 1e-4 + (1e-3 - 1e-4) * (1 + math.cos(math.pi * step / 10)) / 2
        assert optimizer.param_groups[0]["lr"] == pytest.approx(expected, rel=1e-9), step
        optimizer.step()
        scheduler.step()


@pytest.mark.e2e
def test_a_run_learns_its_triplets_and_beats_frame_copying_held_out(world, tmp_path):
    """Its eight training triplets (four frames, two cameras), unaugmented, as the held-out set
    of the run (they show that it learns in a CPU test's few steps: 24, eight per epoch from the
    lines listed four times); then the exported net on another drive's triplets."""
    lines = (world / "splits/synthetic/train_files.txt").read_text()
    assert lines.count("\n") == 8
    train = tmp_path / "train_x4.txt"
    train.write_text(lines * 4)
    config = load_config(
        "vfi_tiny",
        [
            f"data.data_path={world / 'kitti'}",
            f"data.train_split={train}",
            f"data.val_split={world / 'splits/synthetic/train_files.txt'}",
            f"run_dir={tmp_path / 'run'}",
            "data.crop=[]",
            *(f"data.{k}=0" for k in NONE if k.endswith("prob")),
            "optim.epochs=3",
        ],
        VFIConfig,
    )
    run = train_vfi(config)

    metrics = json.loads((run / "metrics.json").read_text())
    before, after = metrics["untrained"], metrics["trained"]
    assert set(before) == set(after) == set(SCORES)
    print(f"training triplets: PSNR {before['psnr']:.2f} -> {after['psnr']:.2f} dB, {after}")
    assert after["psnr"] > before["psnr"] + 2.0
    assert after["psnr"] > after["psnr_blend"] + 1.0  # it moves pixels, not only averages
    with open(run / "csv/version_0/metrics.csv") as f:
        losses = [float(r["train/loss"]) for r in csv.DictReader(f) if r.get("train/loss")]
    assert len(losses) == 24 and sum(losses[-8:]) < 0.8 * sum(losses[:8])  # epoch 3 against 1
    net, card = load_network(run / VFI_FILE, kind="vfi")
    assert (card.name, card.height, card.width, card.epoch) == ("ifrnet_tiny", 64, 192, 2)

    held_out = TripletDataset(
        world / "kitti", str(world / "splits/synthetic/val_files.txt"), 64, 192
    )
    frames = torch.stack([held_out[i]["frames"] for i in range(len(held_out))])
    before, middle, after = frames.unbind(1)
    with torch.no_grad():
        interpolated = net(before, after).image
    print(
        f"held out: {psnr(interpolated, middle).mean():.2f} dB, copy {psnr(before, middle).mean():.2f}"
    )
    assert psnr(interpolated, middle).mean() > psnr(before, middle).mean() + 1.0


def test_a_run_stopped_before_its_validation_records_no_trained_scores(world, tmp_path):
    """``metrics.json`` says what was measured: the untrained net's scores, and none for a run
    whose one step ended it before the epoch's validation (not the untrained scores again)."""
    lines = world / "splits/synthetic/train_files.txt"
    overrides = [f"data.data_path={world / 'kitti'}", f"data.train_split={lines}"]
    overrides += [f"data.val_split={lines}", f"run_dir={tmp_path / 'run'}", "trainer.max_steps=1"]
    config = load_config("vfi_tiny", overrides, VFIConfig)
    metrics = json.loads((train_vfi(config) / "metrics.json").read_text())
    assert set(metrics["untrained"]) == set(SCORES) and metrics["trained"] == {}
