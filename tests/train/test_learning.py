"""Learning tests: training really improves depth on held-out drives of the procedural world.

A tiny Monodepth2 is trained on stereo pairs (Monodepth2's "S" mode) of the tiny world for about
a minute of CPU time, then evaluated on the held-out test drive with the Eigen protocol.
Measured when written (seed 0, 2-core CPU, ~50 s): abs rel 0.487 -> 0.164, a1 0.265 -> 0.803.

ManyDepth w/ Hybrid-depth (tiny) then trains from that run as its teacher (the reference's
``--mono_weights_folder``), on the stereo pair and the previous and next frames (M+S): from
random weights, monocular pose and depth do not converge in a CPU test's few hundred steps, but
with a teacher whose depth already makes sense the pose net learns and the multi-frame net with
it. Measured when written (8 epochs, one thread, ~3 min): multi-frame abs rel 0.490 -> 0.253
with the previous frame (0.248 with a zero cost volume: in so few steps the net does not yet
exploit the matching); its teacher 0.204, having started from the stereo run's 0.164. Training
this short is chaotic: with two threads the same run gives 0.223 and 0.180.
"""

from pathlib import Path

import pytest

from hybriddepth.config import load_config
from hybriddepth.data.kitti import export_ground_truth
from hybriddepth.data.synthetic import generate_world, resolve_config
from hybriddepth.eval import evaluate_checkpoint
from hybriddepth.models import create_depth_net, create_pose_net
from hybriddepth.train.run import export_networks, train


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("learning")
    world = root / "world"
    generate_world(
        world, resolve_config("tiny", seed=0, drives=5, frames=20, stereo=True), progress=False
    )
    split = world / "splits/synthetic/test_files.txt"
    gt = export_ground_truth(world / "kitti", split, root / "gt.npz", progress=False)
    return {"root": root, "world": world, "split": split, "gt": gt}


def _config(world: dict, preset: str, run: Path, *overrides: str):
    w = world["world"]
    return load_config(
        preset,
        [
            f"data.data_path={w / 'kitti'}",
            f"data.train_split={w / 'splits/synthetic/train_files.txt'}",
            f"data.val_split={w / 'splits/synthetic/val_files.txt'}",
            f"run_dir={run}",
            "data.stereo=true",
            "data.batch_size=4",
            "optim.lr_step_epochs=100",
            *overrides,
        ],
    )


def _metrics(world: dict, network: Path, mode: str = "previous") -> dict:
    row = evaluate_checkpoint(
        network, world["world"] / "kitti", world["split"], world["gt"], progress=False, mode=mode
    )
    return row["metrics"]


def _learn(world: dict, preset: str, name: str, *overrides: str) -> tuple[dict, Path]:
    """Trains ``preset``; returns the held-out metrics of its untrained net and the run."""
    config = _config(world, preset, world["root"] / name, *overrides)
    model = config.model
    pose_net = create_pose_net(model.pose_net, **model.pose_args) if "many" in preset else None
    export_networks(
        world["root"] / f"{name}_initial",
        config,
        create_depth_net(model.depth_net, **model.depth_args),
        pose_net,
    )
    before = _metrics(world, world["root"] / f"{name}_initial")
    return before, train(config)


@pytest.fixture(scope="module")
def stereo_run(world) -> tuple[dict, Path]:
    return _learn(world, "tiny", "tiny", "data.frame_ids=[0]", "optim.epochs=8")


@pytest.mark.slow
# With random towers the hybrid's prompt embeddings are nearly parallel, so the paper's
# ALIGN-replace learns slowly; the authors' ALIGN-concat is what learns within a minute.
@pytest.mark.parametrize("preset", ["tiny", "hybrid_tiny"])
def test_tiny_net_learns_depth_on_the_tiny_world(world, stereo_run, preset):
    if preset == "tiny":
        before, run = stereo_run
    else:
        before, run = _learn(
            world,
            preset,
            preset,
            "data.frame_ids=[0]",
            "optim.epochs=8",
            "model.depth_args={align: concat}",
        )
    after = _metrics(world, run)
    print(
        f"abs_rel {before['abs_rel']:.3f} -> {after['abs_rel']:.3f}, a1 {before['a1']:.3f} -> {after['a1']:.3f}"
    )
    assert after["abs_rel"] <= 0.7 * before["abs_rel"]
    assert after["a1"] > before["a1"]


@pytest.mark.slow
def test_manydepth_hybrid_learns_from_its_teacher_on_the_tiny_world(world, stereo_run):
    _, teacher_run = stereo_run
    before, run = _learn(
        world,
        "manydepth_hybrid_tiny",
        "manydepth_hybrid",
        "data.frame_ids=[0, -1, 1]",
        "optim.epochs=8",
        "multi.freeze_epoch=6",
        f"model.teacher_from={teacher_run}",
    )
    after = {
        mode: _metrics(world, run, mode) for mode in ("previous", "zero_cost_volume", "teacher")
    }
    print(
        f"multi-frame abs_rel {before['abs_rel']:.3f} -> {after['previous']['abs_rel']:.3f} "
        f"(zero cost volume {after['zero_cost_volume']['abs_rel']:.3f}), teacher "
        f"{after['teacher']['abs_rel']:.3f}"
    )
    assert after["previous"]["abs_rel"] <= 0.7 * before["abs_rel"]
    assert after["previous"]["a1"] > before["a1"] + 0.2
    assert after["teacher"]["abs_rel"] < 0.25  # the teacher kept what it had learnt
