"""Learning tests: training really improves depth on held-out drives of the procedural world.

A tiny Monodepth2 is trained on stereo pairs (Monodepth2's "S" mode) of the tiny world for three
epochs at 1e-3, its disparity heads started at ``INITIAL_DISPARITY`` (``initial_disparity``), then
evaluated on the held-out test drive with the Eigen protocol. Measured (one thread of a 2-core
CPU): abs rel 0.486 -> 0.222, a1 0.265 -> 0.735 (seeds 1 and 2: 0.198 and 0.238). From
PyTorch's initialisation the same run ends at 0.249 / 0.592 and six epochs at 5e-4 at 0.229 /
0.626; eight epochs at 1e-3 from there once settled on a degenerate disparity whose loss fell
while the depth stayed at the untrained level (abs rel 0.513), depending on float rounding. The tiny hybrid
(ALIGN concat, 3 epochs at 1e-3, its heads at ``INITIAL_DISPARITY`` too: from a zero bias it
stayed at 0.487 on this seed) goes 0.483 -> 0.213, a1 0.267 -> 0.740 (5 epochs: 0.192, a1 0.746).

ManyDepth w/ Hybrid-depth (tiny) then trains from that run as its teacher (the reference's
``--mono_weights_folder``), on the stereo pair and the previous and next frames (M+S): from
random weights, monocular pose and depth do not converge in a CPU test's few hundred steps, but
with a teacher whose depth already makes sense the pose net learns and the multi-frame net with
it. Measured (2 epochs at 5e-4, teacher and pose frozen for the second, one thread):
multi-frame abs rel 0.486 -> 0.265, a1 0.265 -> 0.636 with the previous frame (0.266 with a zero
cost volume: in so few steps the net does not yet exploit the matching); its teacher 0.223,
having started from the stereo run's 0.222 (3 epochs, frozen for the last: 0.234 and teacher
0.216). At 1e-3 the multi-frame a1 ended 0.45-0.51. Training this short is chaotic: thread
counts and float rounding move these numbers by a few hundredths, hence the margins of the
assertions.

Mono-ViFI w/ Hybrid-depth (tiny) starts from the tiny hybrid's run (``vifi.start_from``: its
single-frame path and both decoders; the pose net and the fusion untrained) with an interpolator
trained for one epoch, and trains one epoch monocular, at 5e-5. Monocular training on this world
drifts away from a stereo start: plain Monodepth2 M fine-tuning of an M+S hybrid run (abs rel
0.228) ends at 0.593 (1e-4) or 0.417 (2e-5) after 54 steps, the side facades pushed far.
Mono-ViFI's single-frame path drifts there too and its fused path, from its untrained fusion,
learns to the same place: measured (one thread) in one epoch (27 steps) fused abs rel 0.430 ->
0.353 (x0.82), a1 +0.09, the single-frame path 0.213 -> 0.334; from the 5-epoch hybrid run
(0.192) fused 0.423 -> 0.340 (x0.80), a1 +0.13, single 0.331 (at 1e-4: fused 0.353, single
0.366); in two epochs, four runs: fused 0.42-0.46 -> 0.34-0.36 (x0.73-0.85), a1 +0.06 to +0.12,
single 0.34-0.35, and without the consistency terms the paths ended 0.12 apart (fused 0.77,
single 0.65).
"""

from pathlib import Path

import pytest

from hybriddepth.config import VFIConfig, config_to_dict, load_config
from hybriddepth.data.kitti import export_ground_truth
from hybriddepth.data.synthetic import generate_world, resolve_config
from hybriddepth.eval import evaluate_checkpoint
from hybriddepth.models import create_depth_net, create_pose_net
from hybriddepth.models.contract import INITIAL_DISPARITY
from hybriddepth.train.monovifi import MonoViFiTask
from hybriddepth.train.run import copy_test_interpolator, export_networks, train
from hybriddepth.train.vfi import train_vfi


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


def _config(world: dict, preset: str, run: Path, *overrides: str, stereo: bool = True):
    w = world["world"]
    return load_config(
        preset,
        [
            f"data.data_path={w / 'kitti'}",
            f"data.train_split={w / 'splits/synthetic/train_files.txt'}",
            f"run_dir={run}",
            "data.val_split=",  # evaluated once at the end, on the test drive
            f"data.stereo={str(stereo).lower()}",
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
    return _learn(
        world,
        "tiny",
        "tiny",
        "data.frame_ids=[0]",
        "optim.epochs=3",
        "optim.lr=1e-3",
        f"model.depth_args={{initial_disparity: {INITIAL_DISPARITY}}}",
    )


def _check_learnt(before: dict, run: Path, world: dict) -> None:
    after = _metrics(world, run)
    print(
        f"abs_rel {before['abs_rel']:.3f} -> {after['abs_rel']:.3f}, a1 {before['a1']:.3f} -> {after['a1']:.3f}"
    )
    assert after["abs_rel"] <= 0.7 * before["abs_rel"]
    assert after["a1"] > before["a1"]


# One worker runs the module: its tests share the world and the stereo run.
pytestmark = [pytest.mark.e2e, pytest.mark.xdist_group("learning")]


@pytest.mark.slow
def test_tiny_monodepth2_learns_depth_on_the_tiny_world(world, stereo_run):
    before, run = stereo_run
    _check_learnt(before, run, world)


@pytest.fixture(scope="module")
def hybrid_run(world) -> tuple[dict, Path]:
    # With random towers the hybrid's prompt embeddings are nearly parallel, so the paper's
    # ALIGN-replace learns slowly; the authors' ALIGN-concat is what learns within a minute.
    return _learn(
        world,
        "hybrid_tiny",
        "hybrid_tiny",
        "data.frame_ids=[0]",
        "optim.epochs=3",
        "model.depth_args={align: concat}",
    )


@pytest.mark.slow
def test_tiny_hybrid_learns_depth_on_the_tiny_world(world, hybrid_run):
    before, run = hybrid_run
    _check_learnt(before, run, world)


@pytest.mark.slow
def test_manydepth_hybrid_learns_from_its_teacher_on_the_tiny_world(world, stereo_run):
    _, teacher_run = stereo_run
    before, run = _learn(
        world,
        "manydepth_hybrid_tiny",
        "manydepth_hybrid",
        "data.frame_ids=[0, -1, 1]",
        "optim.epochs=2",
        "optim.lr=5e-4",
        "multi.freeze_epoch=1",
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


@pytest.mark.slow
def test_mono_vifi_hybrid_learns_its_fused_depth_from_a_single_frame_run(world, hybrid_run):
    _, start = hybrid_run
    w = world["world"]
    vfi = train_vfi(
        load_config(
            "vfi_tiny",
            [
                f"data.data_path={w / 'kitti'}",
                f"data.train_split={w / 'splits/synthetic/train_files.txt'}",
                "data.val_split=",
                f"run_dir={world['root'] / 'vfi'}",
            ],
            VFIConfig,
        )
    )
    config = _config(
        world,
        "monovifi_hybrid_tiny",
        world["root"] / "monovifi_hybrid",
        f"vifi.vfi_from={vfi}",
        f"vifi.start_from={start}",
        "optim.epochs=1",
        "optim.lr=5e-5",
        stereo=False,  # Mono-ViFI trains on frames -1, 0, +1 only
    )
    initial = world["root"] / "monovifi_hybrid_initial"  # the started net, its fusion untrained
    task = MonoViFiTask(config_to_dict(config))
    export_networks(initial, config, task.depth_net, task.pose_net)
    copy_test_interpolator(config, initial)
    modes = ("neighbours", "single_frame")
    before = {mode: _metrics(world, initial, mode) for mode in modes}
    run = train(config)
    after = {mode: _metrics(world, run, mode) for mode in modes}
    print(
        ", ".join(
            f"{mode} abs_rel {before[mode]['abs_rel']:.3f} -> {after[mode]['abs_rel']:.3f}, "
            f"a1 {before[mode]['a1']:.3f} -> {after[mode]['a1']:.3f}"
            for mode in modes
        )
    )
    fused, was = after["neighbours"], before["neighbours"]
    assert fused["abs_rel"] <= 0.9 * was["abs_rel"]
    assert fused["a1"] > was["a1"] + 0.03
    # both paths drift to where monocular training takes them here (see the module), together:
    # without the consistency terms they end 0.12 apart
    assert abs(fused["abs_rel"] - after["single_frame"]["abs_rel"]) < 0.05
