"""A learning test: training really improves depth on held-out drives of the procedural world.

A tiny Monodepth2 is trained on stereo pairs (Monodepth2's "S" mode) of the tiny world for about
a minute of CPU time, then evaluated on the held-out test drive with the Eigen protocol.
Measured when written (seed 0, 2-core CPU, ~50 s): abs rel 0.487 -> 0.164, a1 0.265 -> 0.803.
"""

import pytest

from hybriddepth.config import load_config
from hybriddepth.data.kitti import export_ground_truth
from hybriddepth.data.synthetic import generate_world, resolve_config
from hybriddepth.eval import evaluate_checkpoint
from hybriddepth.models import create_depth_net
from hybriddepth.train.run import export_networks, train


@pytest.mark.slow
# With random towers the hybrid's prompt embeddings are nearly parallel, so the paper's
# ALIGN-replace learns slowly; the authors' ALIGN-concat is what learns within a minute.
@pytest.mark.parametrize(
    "preset, model_overrides",
    [("tiny", []), ("hybrid_tiny", ["model.depth_args={align: concat}"])],
)
def test_tiny_net_learns_depth_on_the_tiny_world(tmp_path, preset, model_overrides):
    world = tmp_path / "world"
    generate_world(
        world, resolve_config("tiny", seed=0, drives=5, frames=20, stereo=True), progress=False
    )
    split = world / "splits/synthetic/test_files.txt"
    gt = export_ground_truth(world / "kitti", split, tmp_path / "gt.npz", progress=False)
    config = load_config(
        preset,
        [
            f"data.data_path={world / 'kitti'}",
            f"data.train_split={world / 'splits/synthetic/train_files.txt'}",
            f"data.val_split={world / 'splits/synthetic/val_files.txt'}",
            f"run_dir={tmp_path / 'run'}",
            "data.stereo=true",
            "data.frame_ids=[0]",
            "data.batch_size=4",
            "optim.epochs=8",
            "optim.lr_step_epochs=100",
            *model_overrides,
        ],
    )
    export_networks(
        tmp_path / "initial",
        config,
        create_depth_net(config.model.depth_net, **config.model.depth_args),
    )
    run = train(config)
    before = evaluate_checkpoint(tmp_path / "initial", world / "kitti", split, gt, progress=False)[
        "metrics"
    ]
    after = evaluate_checkpoint(run, world / "kitti", split, gt, progress=False)["metrics"]
    print(
        f"abs_rel {before['abs_rel']:.3f} -> {after['abs_rel']:.3f}, a1 {before['a1']:.3f} -> {after['a1']:.3f}"
    )
    assert after["abs_rel"] <= 0.7 * before["abs_rel"]
    assert after["a1"] > before["a1"]
