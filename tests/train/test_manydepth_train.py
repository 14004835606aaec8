"""ManyDepth training through the real entry point on the tiny procedural world: the teacher and
pose net freeze at their epoch, the tracked bin range, the optimiser restart, the matching
augmentations, more than one matching frame, and bad configs."""

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from hybriddepth.checkpoint import read_card
from hybriddepth.cli import main
from hybriddepth.config import config_to_dict, load_config
from hybriddepth.errors import ConfigError
from hybriddepth.train.multiframe import MultiFrameDepthTask
from hybriddepth.train.run import train

pytestmark = pytest.mark.e2e  # runs of the commands, end to end


def _checkpoint(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def _group(state: dict, prefix: str) -> dict:
    return {k: v for k, v in state["state_dict"].items() if k.startswith(prefix)}


def test_the_teacher_and_pose_net_freeze_and_the_schedule_restarts(world_paths, tmp_path):
    run = tmp_path / "run"
    args = ["train", "--config", "manydepth_tiny", *world_paths, f"run_dir={run}"]
    assert main([*args, "optim.epochs=3", "optim.lr_step_epochs=1", "multi.freeze_epoch=2"]) == 0
    for name in ("depth_net", "pose_net", "teacher_net"):
        assert (run / f"{name}.safetensors").is_file(), name
    card = read_card(run / "depth_net.safetensors")
    assert card.name == "manydepth_tiny" and card.matching_frames == 1
    assert read_card(run / "teacher_net.safetensors").name == "monodepth2_tiny"
    epochs = [_checkpoint(run / f"checkpoints/epoch{e:02d}.ckpt") for e in range(3)]
    # trained in epochs 0 and 1, frozen from epoch 2: the teacher's and pose net's weights stop
    # (their BatchNorm statistics still move, as in the reference); the multi-frame net trains on
    for prefix in ("teacher.", "pose_net."):
        first, later = _group(epochs[1], prefix), _group(epochs[2], prefix)
        weights = [k for k in first if k.endswith(".weight") and "bn" not in k]
        assert weights and all(torch.equal(first[k], later[k]) for k in weights), prefix
        start = _group(epochs[0], prefix)
        assert any(not torch.equal(start[k], first[k]) for k in weights)  # epoch 1 trained
    depth = [_group(e, "depth_net.") for e in epochs]
    assert not torch.equal(
        depth[1]["depth_net.reduce.0.weight"], depth[2]["depth_net.reduce.0.weight"]
    )
    # the bin range follows the teacher while it trains, then stays
    ranges = [
        (
            e["state_dict"]["depth_net.tracker.min_depth"].item(),
            e["state_dict"]["depth_net.tracker.max_depth"].item(),
        )
        for e in epochs
    ]
    assert (
        ranges[0] != pytest.approx((0.1, 10.0))
        and ranges[1] != ranges[0]
        and ranges[2] == ranges[1]
    )
    saved = load_file(str(run / "depth_net.safetensors"))
    assert saved["tracker.max_depth"].item() == ranges[2][1]
    # StepLR x0.1 each epoch, started again at the freeze epoch (the reference's new optimiser)
    rows = (run / "csv/version_0/metrics.csv").read_text().splitlines()
    header = rows[0].split(",")
    rates = [
        float(r.split(",")[header.index("lr-Adam")])
        for r in rows[1:]
        if r.split(",")[header.index("lr-Adam")]
    ]
    assert rates == pytest.approx([1e-3, 1e-4, 1e-3])
    # Adam's moments start afresh at the freeze: after epochs 0, 1 and 2 its step counts are
    # n, 2n and n (not 3n)
    steps = [
        max(float(s["step"]) for s in e["optimizer_states"][0]["state"].values()) for e in epochs
    ]
    assert steps[0] > 0 and steps[1] == 2 * steps[0] and steps[2] == steps[0]
    # the checkpoint says the restart happened, so resuming inside epoch 2 would not repeat it
    assert [e["optimizer_restarted"] for e in epochs] == [False, False, True]
    assert (
        main(
            [*args, "--resume", "optim.epochs=4", "optim.lr_step_epochs=1", "multi.freeze_epoch=2"]
        )
        == 0
    )
    resumed = _checkpoint(run / "checkpoints/epoch03.ckpt")
    assert resumed["state_dict"]["depth_net.tracker.max_depth"].item() == ranges[2][1]


def test_a_teacher_frozen_from_the_start_keeps_its_weights_and_the_initial_range(
    world_paths, tmp_path, write_depth_net
):
    # The reference initialises its tracker only when the teacher trains, so this fails there.
    teacher = tmp_path / "mono" / "depth_net.safetensors"
    write_depth_net(teacher, "monodepth2_tiny")
    overrides = [*world_paths, f"run_dir={tmp_path / 'run'}", "multi.freeze_epoch=0"]
    run = train(load_config("manydepth_tiny", [*overrides, f"model.teacher_from={teacher.parent}"]))
    saved = load_file(str(run / "depth_net.safetensors"))
    assert saved["tracker.min_depth"].item() == pytest.approx(0.1)
    assert saved["tracker.max_depth"].item() == pytest.approx(10.0)
    given, kept = load_file(str(teacher)), load_file(str(run / "teacher_net.safetensors"))
    weights = [k for k in given if k.endswith("conv.weight") or k.endswith("conv1.weight")]
    assert weights and all(torch.equal(given[k], kept[k]) for k in weights)
    # a resume takes the teacher from the checkpoint: the file it started from may be gone
    teacher.unlink()
    resumed = train(
        load_config(
            "manydepth_tiny", [*overrides, "optim.epochs=2", f"model.teacher_from={teacher.parent}"]
        ),
        resume=True,
    )
    assert (resumed / "checkpoints/epoch01.ckpt").is_file()
    with pytest.raises(ConfigError, match=r"model\.teacher_from"):
        MultiFrameDepthTask(config_to_dict(load_config("manydepth_tiny", overrides)))


@pytest.mark.parametrize(
    "overrides",
    [
        ["model.depth_net=manydepth_hybrid_tiny", "model.depth_args={align: concat}"],
        ["multi.num_matching_frames=2", "multi.matching_augmentation=false"],
        ["multi.motion_masking=false", "multi.static_camera_prob=1.0", "multi.zero_pose_prob=0.0"],
    ],
)
def test_training_steps_of_the_variants(world_paths, tmp_path, overrides):
    config = load_config(
        "manydepth_tiny",
        [*world_paths, f"run_dir={tmp_path / 'run'}", "trainer.max_steps=2", *overrides],
    )
    run = train(config)
    assert (run / "depth_net.safetensors").is_file()
    frames = read_card(run / "depth_net.safetensors").matching_frames
    assert frames == config.multi.num_matching_frames


def test_the_augmentations_replace_lookups_or_zero_their_poses(world_paths):
    config = load_config("manydepth_tiny", world_paths)
    task = MultiFrameDepthTask(config_to_dict(config))
    lookups, poses = torch.rand(2, 1, 3, 64, 192), torch.rand(2, 1, 4, 4) + 1
    batch = {"color": {0: torch.rand(2, 3, 3, 64, 192)}}
    task.train()
    task.config.multi.static_camera_prob, task.config.multi.zero_pose_prob = 1.0, 0.0
    mask = task._augment(batch, lookups, poses)
    assert mask.flatten().tolist() == [1.0, 1.0]
    assert torch.equal(lookups[:, 0], batch["color"][0][:, 0])  # the un-augmented current frame
    task.config.multi.static_camera_prob, task.config.multi.zero_pose_prob = 0.0, 1.0
    mask = task._augment(batch, lookups, poses)
    assert mask.flatten().tolist() == [1.0, 1.0] and float(poses.abs().max()) == 0
    task.eval()  # never when validating
    assert float(task._augment(batch, lookups, poses).max()) == 0


def test_bad_multi_frame_configs_are_refused(world_paths):
    def task(*overrides):
        return MultiFrameDepthTask(
            config_to_dict(load_config("manydepth_tiny", [*world_paths, *overrides]))
        )

    with pytest.raises(ConfigError, match="single-frame net"):
        task("model.depth_net=monodepth2_tiny")
    with pytest.raises(ConfigError, match="previous frame -1"):
        task("data.frame_ids=[0, 1]")
    with pytest.raises(ConfigError, match="teacher must be a single-frame net"):
        task("model.teacher_net=manydepth_tiny")
    with pytest.raises(ConfigError, match="at most 1"):
        task("multi.static_camera_prob=0.6", "multi.zero_pose_prob=0.6")
    with pytest.raises(ConfigError, match="freeze_epoch"):
        task("multi.freeze_epoch=-1")
    with pytest.raises(ConfigError, match="unknown config key"):
        load_config("manydepth_tiny", ["multi.freeze_epochs=3"])


@pytest.mark.parametrize(
    "devices, strategy", [(2, "ddp"), (2, "ddp_spawn"), (2, "ddp_fork"), (2, "auto"), (1, "ddp")]
)
def test_plain_ddp_is_refused_before_training_when_the_teacher_will_freeze(
    world_paths, tmp_path, capsys, monkeypatch, devices, strategy
):
    from support.spawn import no_launch

    overrides = [f"trainer.devices={devices}", f"trainer.strategy={strategy}"]
    overrides.append("multi.freeze_epoch=1")
    args = ["train", "--config", "manydepth_tiny", *world_paths, f"run_dir={tmp_path / 'run'}"]
    with no_launch(monkeypatch):  # refused before DDP starts its processes
        assert main([*args, "optim.epochs=2", *overrides]) == 2
    assert "trainer.strategy=ddp_find_unused_parameters_true" in capsys.readouterr().err
    assert not (tmp_path / "run/checkpoints").exists()


@pytest.mark.parametrize(
    "devices, strategy, freeze_epoch",
    [
        (2, "ddp_find_unused_parameters_true", 1),  # DDP that lets parameters go unused
        (2, "ddp", 2),  # the run ends before the freeze
        (1, "auto", 1),  # one process, no DDP
    ],
)
def test_runs_plain_ddp_cannot_break_are_not_refused(
    world_paths, tmp_path, devices, strategy, freeze_epoch
):
    from hybriddepth.train.run import make_trainer

    config = load_config(
        "manydepth_tiny",
        [
            *world_paths,
            f"run_dir={tmp_path}",
            "optim.epochs=2",
            f"trainer.devices={devices}",
            f"trainer.strategy={strategy}",
            f"multi.freeze_epoch={freeze_epoch}",
        ],
    )
    task = MultiFrameDepthTask(config_to_dict(config))
    task.refuse_plain_ddp(make_trainer(config, []))
