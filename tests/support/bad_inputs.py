"""The bad-input matrix's machinery: the shared inputs the cases build on (``Env``), the helpers
they build with, the case registry and the check every case gets.

A case builds its bad input in ``tmp_path``, calls the real public entry point (a reader, a
dataset, a task constructor, ``DepthPredictor``, ``evaluate_checkpoint`` or the ``hybrid-depth``
command) and expects a ``HybridDepthError`` subclass (or the command's exit status and stderr)
with a message that names the file, line or key at fault and, where the code gives one, the
remedy. The cases live beside the tests of the modules they reach (``test_bad_*.py``).
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from hybriddepth.checkpoint import (
    DEPTH_FILE,
    POSE_FILE,
    NetworkCard,
    save_network,
    save_stage1,
)
from hybriddepth.cli import main
from hybriddepth.config import CoarseConfig, config_to_dict, load_config
from hybriddepth.data.kitti import (
    KittiRawDataset,
    export_ground_truth,
)
from hybriddepth.data.synthetic import generate_world, resolve_config
from hybriddepth.errors import HybridDepthError
from hybriddepth.eval import evaluate_checkpoint
from hybriddepth.inference import DepthPredictor
from hybriddepth.models import create_depth_net, create_pose_net
from hybriddepth.train.coarse import CoarseDepthTask
from hybriddepth.train.multiframe import MultiFrameDepthTask
from hybriddepth.train.task import SelfSupervisedDepthTask

SRC = Path(__file__).resolve().parents[2] / "src"
DATE = "2030_01_01"  # the procedural world's one date folder
DRIVE = f"{DATE}/{DATE}_drive_0001_sync"
TINY_CARD = {"kind": "depth", "name": "monodepth2_tiny", "options": {}, "height": 64, "width": 192}


@dataclass(frozen=True)
class Env:
    """What the cases build on: a tiny world and our own network files (never modified)."""

    root: Path
    world: Path  # generate_world's output: kitti/, kitti_odom/, tusimple/, splits/
    mono: Path  # a run directory holding a monodepth2_tiny depth_net.safetensors
    hybrid: Path  # a hybrid_tiny depth_net.safetensors
    manydepth: Path  # a manydepth_tiny depth_net.safetensors without a pose net beside it
    pose: Path  # a posenet_tiny pose_net.safetensors
    stage1: Path  # a hybrid_tiny stage-1 checkpoint
    stage1_no_dino: Path  # a stage-1 checkpoint of hybrid_tiny {use_dino: false}
    gt: Path  # export-gt of the world's test split
    test_split: Path
    relabel: Callable[..., Path]  # the conftest fixture: a file's tensors under a changed card

    @property
    def mono_file(self) -> Path:
        return self.mono / DEPTH_FILE

    @property
    def image(self) -> Path:
        return self.world / "kitti" / DRIVE / "image_02" / "data" / "0000000002.png"


def build_env(root: Path, write_depth_net, relabel) -> Env:
    """The shared inputs, built under ``root`` (the ``bad_input_env`` fixture of conftest)."""
    world = root / "world"
    generate_world(world, resolve_config("tiny", seed=0, drives=3, frames=6), progress=False)
    write_depth_net(root / "mono" / DEPTH_FILE, "monodepth2_tiny")
    write_depth_net(root / "hybrid" / DEPTH_FILE, "hybrid_tiny")
    write_depth_net(root / "manydepth" / DEPTH_FILE, "manydepth_tiny", matching_frames=1)
    pose = save_network(
        root / "posenet" / POSE_FILE,
        create_pose_net("posenet_tiny"),
        NetworkCard("pose", "posenet_tiny", {}, height=64, width=192),
    )
    stage1 = save_stage1(
        root / "coarse" / "stage1.safetensors",
        create_depth_net("hybrid_tiny").stage1_modules(),
        {"depth_net": "hybrid_tiny", "depth_args": {}},
    )
    stage1_no_dino = save_stage1(
        root / "coarse_no_dino" / "stage1.safetensors",
        create_depth_net("hybrid_tiny", use_dino=False).stage1_modules(),
        {"depth_net": "hybrid_tiny", "depth_args": {"use_dino": False}},
    )
    test_split = world / "splits" / "synthetic" / "test_files.txt"
    gt = export_ground_truth(world / "kitti", test_split, root / "gt.npz", progress=False)
    return Env(
        root=root,
        world=world,
        mono=root / "mono",
        hybrid=root / "hybrid" / DEPTH_FILE,
        manydepth=root / "manydepth" / DEPTH_FILE,
        pose=pose,
        stage1=stage1,
        stage1_no_dino=stage1_no_dino,
        gt=gt,
        test_split=test_split,
        relabel=relabel,
    )


def write(path: Path, content: str | bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    return path


def raw_tree(tmp: Path, env: Env, frames=range(6), velodyne: bool = True) -> Path:
    """A private KITTI raw root: the world's calibration and some frames of its first drive."""
    root = tmp / "kitti"
    source = env.world / "kitti"
    (root / DATE).mkdir(parents=True)
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        shutil.copy(source / DATE / name, root / DATE / name)
    folders = [("image_02/data", ".png")] + ([("velodyne_points/data", ".bin")] if velodyne else [])
    for folder, ext in folders:
        (root / DRIVE / folder).mkdir(parents=True)
        for frame in frames:
            name = f"{frame:010d}{ext}"
            shutil.copy(source / DRIVE / folder / name, root / DRIVE / folder / name)
    return root


def frame_file(root: Path, frame: int, folder: str = "image_02/data", ext: str = ".png") -> Path:
    return root / DRIVE / folder / f"{frame:010d}{ext}"


def split(tmp: Path, *lines: str, name: str = "split.txt") -> Path:
    return write(tmp / name, "\n".join(lines) + "\n")


def raw_dataset(root: Path, split_file: Path, **options) -> KittiRawDataset:
    return KittiRawDataset(root, split_file, 64, 192, **options)


def edit_calib(root: Path, name: str, drop: str = "", append: str = "") -> Path:
    path = root / DATE / name
    lines = [line for line in path.read_text().splitlines() if not (drop and line.startswith(drop))]
    return write(path, "\n".join(lines + ([append] if append else [])) + "\n")


def png_bytes() -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(np.full((24, 32, 3), 90, np.uint8)).save(buffer, format="PNG")
    return buffer.getvalue()


def label_line(**change: Any) -> str:
    """One valid TuSimple line (two rows, one lane) with keys changed (None drops a key)."""
    label = {"raw_file": "clips/a/20.jpg", "h_samples": [10, 20], "lanes": [[5.0, 6.0]]} | change
    return json.dumps({k: v for k, v in label.items() if v is not None})


def labels(tmp: Path, *lines: str) -> Path:
    return write(tmp / "labels.json", "\n".join(lines) + "\n")


def task(preset: str, *overrides: str, cls=SelfSupervisedDepthTask):
    return cls(config_to_dict(load_config(preset, list(overrides))))


def coarse_task(*overrides: str) -> CoarseDepthTask:
    return CoarseDepthTask(
        config_to_dict(load_config("coarse_tiny", list(overrides), CoarseConfig))
    )


def start_teacher(tmp: Path, teacher_from: str | Path) -> None:
    """A multi-frame task's start of fit, where ``model.teacher_from`` is read."""
    import lightning as L

    multi = task("manydepth_tiny", f"model.teacher_from={teacher_from}", cls=MultiFrameDepthTask)
    multi.trainer = L.Trainer(
        accelerator="cpu",
        devices=1,
        max_epochs=2,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp,
    )
    multi.on_fit_start()


def truncated(tmp: Path, source: Path, fraction: float = 0.5) -> Path:
    data = source.read_bytes()
    return write(tmp / "truncated.safetensors", data[: int(len(data) * fraction)])


def poisoned(tmp: Path, source: Path, value: float, pick: str = "weight") -> Path:
    """``source`` (a safetensors file, metadata kept) with ``value`` written into element 0 of
    its first tensor whose name ends with ``pick``."""
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    with safe_open(str(source), framework="pt") as f:
        metadata = f.metadata()
    state = load_file(str(source))
    name = next(k for k in state if k.endswith(pick) and state[k].is_floating_point())
    state[name].view(-1)[0] = value
    path = tmp / "poisoned" / source.name
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(state, str(path), metadata=metadata)
    return path


def predictor(path: Path) -> DepthPredictor:
    return DepthPredictor.from_checkpoint(path, device="cpu")


def evaluate(env: Env, checkpoint: Path, **options):
    options = {"device": "cpu", "progress": False} | options
    split_file = options.pop("split_file", env.test_split)
    gt = options.pop("gt", env.gt)
    return evaluate_checkpoint(checkpoint, env.world / "kitti", split_file, gt, **options)


def cli(*args: str | Path) -> tuple[int, str]:
    """``hybrid-depth ARGS``: the exit status and what it wrote to stderr."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        status = main([str(a) for a in args])
    return status, err.getvalue()


def evaluate_cli(env: Env, checkpoint: Path, *options: str | Path) -> tuple[int, str]:
    """``hybrid-depth evaluate`` of ``checkpoint`` on the world's test split, on the CPU."""
    return cli(
        "evaluate",
        "--checkpoint",
        checkpoint,
        "--data-path",
        env.world / "kitti",
        "--split-file",
        env.test_split,
        "--gt",
        env.gt,
        "--device",
        "cpu",
        *options,
    )


def predict_cli(env: Env, tmp: Path, *inputs: str | Path, options=()) -> tuple[int, str]:
    return cli(
        "predict",
        "--checkpoint",
        env.mono,
        "--out",
        tmp / "out",
        "--device",
        "cpu",
        *options,
        *inputs,
    )


def intrinsics(tmp: Path, text: str) -> Path:
    return write(tmp / "camera.json", text)


@dataclass(frozen=True)
class Case:
    """A bad input: ``build(tmp_path, env)`` makes it and hands it to the entry point, which must
    raise ``expect`` (or, for an int, return that exit status) with a message matching every
    pattern; ``{tmp}`` and ``{env}`` in a pattern stand for those folders."""

    id: str
    build: Callable[[Path, Env], Any]
    expect: type[HybridDepthError] | int
    patterns: tuple[str, ...]


def case(id: str, expect, *patterns: str):
    def register(build: Callable[[Path, Env], Any]) -> Callable[[Path, Env], Any]:
        CASES.append(Case(id, build, expect, patterns))
        return build

    return register


CASES: list[Case] = []

RESTORE = r"restore missing files from the KITTI archives"

DECODE = r"cannot decode image .*corrupt or truncated: re-extract or re-download it"


def cases_of(*categories: str) -> list[Case]:
    """The registered cases of ``categories`` (the part of an id before its "/")."""
    return [c for c in CASES if c.id.partition("/")[0] in categories]


def check_matrix(categories: set[str], minimum: int) -> None:
    """Each of ``categories`` has cases, at least ``minimum`` in all, and ids are unique."""
    ids = [c.id for c in CASES]
    assert len(ids) == len(set(ids)), "case ids must be unique"
    mine = cases_of(*categories)
    assert {c.id.partition("/")[0] for c in mine} == categories
    assert len(mine) >= minimum


def matrix_tests(categories: set[str], count: int):
    """The two tests of a module's part of the matrix, to be bound to ``test_*`` names there: its
    ``categories`` hold ``count`` cases (and ids are unique), and each case gets its message."""

    def test_the_matrix_covers_every_kind_of_input_here() -> None:
        check_matrix(categories, count)

    @pytest.mark.parametrize("case", cases_of(*categories), ids=lambda c: c.id)
    def test_a_bad_input_gets_a_specific_helpful_message(case: Case, bad_input_env, tmp_path):
        check_case(case, bad_input_env, tmp_path)

    return (
        test_the_matrix_covers_every_kind_of_input_here,
        test_a_bad_input_gets_a_specific_helpful_message,
    )


def check_case(case: Case, env: Env, tmp_path: Path) -> None:
    """Builds the bad input of ``case`` and checks the error class (or exit status) and message."""
    if isinstance(case.expect, int):  # the command: an exit status and its stderr
        status, message = case.build(tmp_path, env)
        assert status == case.expect, message
        assert "Traceback" not in message
    else:
        with pytest.raises(case.expect) as caught:
            case.build(tmp_path, env)
        assert isinstance(caught.value, HybridDepthError)
        message = str(caught.value)
    for pattern in case.patterns:
        pattern = pattern.replace("{tmp}", re.escape(str(tmp_path)))
        pattern = pattern.replace("{env}", re.escape(str(env.root)))
        assert re.search(pattern, message, re.MULTILINE), f"{pattern!r} not in:\n{message}"
