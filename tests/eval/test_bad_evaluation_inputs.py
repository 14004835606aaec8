"""What evaluation is given, made bad: checkpoints, modes, ground truth, splits.

The machinery and the shared inputs are in ``support/bad_inputs.py``."""

from __future__ import annotations

from hybriddepth.errors import ConfigError, DataError
from support.bad_inputs import (
    case,
    evaluate,
    evaluate_cli,
    matrix_tests,
    write,
)

case(
    "evaluate/stage1",
    DataError,
    r"{env}/coarse/stage1\.safetensors: a stage-1 \(coarse\) checkpoint",
    r"train the fine stage from it \(hybrid-depth train \.\.\. model\.init_from=\.\.\.\)",
)(lambda tmp, env: evaluate(env, env.stage1))

case(
    "evaluate/lightning-ckpt",
    DataError,
    r"{tmp}/last\.ckpt: a Lightning training checkpoint \(for resuming\); pass the run directory",
)(lambda tmp, env: evaluate(env, write(tmp / "last.ckpt", b"")))

case(
    "evaluate/pose-net",
    DataError,
    r"{env}/posenet/pose_net\.safetensors: holds a pose net \(posenet_tiny\), not a depth net",
)(lambda tmp, env: evaluate(env, env.pose))

case(
    "evaluate/other-architecture",
    DataError,
    r"{tmp}/relabelled\.safetensors: its weights do not fit a hybrid_tiny",
)(
    lambda tmp, env: evaluate(
        env, env.relabel(env.mono_file, tmp / "relabelled.safetensors", name="hybrid_tiny")
    )
)

case(
    "evaluate/multi-frame-without-pose-net",
    DataError,
    r"{env}/manydepth/pose_net\.safetensors not found: a multi-frame net runs with its run's "
    r"pose net beside its depth file; pass the run directory",
)(lambda tmp, env: evaluate(env, env.manydepth))

case(
    "evaluate/teacher-mode-single-frame",
    ConfigError,
    r"{env}/mono/depth_net\.safetensors: monodepth2_tiny is a single-frame net; the teacher mode",
)(lambda tmp, env: evaluate(env, env.mono, mode="teacher"))

case(
    "evaluate/unknown-mode",
    ConfigError,
    r"--mode='next': choose one of \('previous', ",
)(lambda tmp, env: evaluate(env, env.mono, mode="next"))

case(
    "evaluate/gt-of-another-split",
    DataError,
    r"{env}/gt\.npz does not match {env}/world/splits/synthetic/val_files\.txt: 6 vs 4 lines",
    r"Export the GT for this split: hybrid-depth export-gt --split-file",
)(lambda tmp, env: evaluate(env, env.mono, split_file=env.world / "splits/synthetic/val_files.txt"))

case(
    "evaluate/gt-missing",
    DataError,
    r"{tmp}/gt\.npz: ground-truth file not found; create it with `hybrid-depth export-gt",
)(lambda tmp, env: evaluate(env, env.mono, gt=tmp / "gt.npz"))

case(
    "evaluate/gt-not-an-export",
    DataError,
    r"{tmp}/gt\.npz: not a ground-truth export .*create it with `hybrid-depth export-gt",
)(lambda tmp, env: evaluate(env, env.mono, gt=write(tmp / "gt.npz", "text")))

case(
    "evaluate/cli-stage1",
    2,
    r"^hybrid-depth evaluate: error: {env}/coarse/stage1\.safetensors: a stage-1 \(coarse\)",
)(lambda tmp, env: evaluate_cli(env, env.stage1))

case("evaluate/batch-size-zero", ConfigError, r"--batch-size 0: give 1 or more")(
    lambda tmp, env: evaluate(env, env.mono, batch_size=0)
)


# the module's part of the matrix: its categories and how many cases they hold
(
    test_the_matrix_covers_every_kind_of_input_here,
    test_a_bad_input_gets_a_specific_helpful_message,
) = matrix_tests({"evaluate"}, 12)
