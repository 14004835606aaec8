"""Every user-facing input, made bad, and the message it gets (issue 8, item 4).

One parametrised test walks the inputs a user hands the package — images, LiDAR scans,
calibration, split and TuSimple label files, configs, checkpoints, intrinsics and what
``predict`` is pointed at. Each case builds its bad input in ``tmp_path``, calls the real public
entry point (a reader, a dataset, a task constructor, ``DepthPredictor``, ``evaluate_checkpoint``
or the ``hybrid-depth`` command) and checks the error: a ``HybridDepthError`` subclass (or the
command's exit status and stderr), with a message that names the file, line or key at fault and,
where the code gives one, the remedy. A last test checks that no ``torch.load`` in ``src/``
unpickles.
"""

from __future__ import annotations

import ast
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
import torch
from PIL import Image
from safetensors.torch import save_file

from hybriddepth.checkpoint import (
    DEPTH_FILE,
    FORMAT,
    POSE_FILE,
    NetworkCard,
    load_network,
    load_stage1,
    read_card,
    save_network,
    save_stage1,
)
from hybriddepth.cli import main
from hybriddepth.config import CoarseConfig, config_to_dict, load_config
from hybriddepth.data.kitti import (
    KittiOdomDataset,
    KittiRawDataset,
    export_ground_truth,
    load_velodyne_points,
    read_calib_file,
    read_poses_file,
    read_split_file,
)
from hybriddepth.data.lanes import LanePatchDataset
from hybriddepth.data.synthetic import generate_world, resolve_config
from hybriddepth.data.tusimple import TuSimpleDataset, read_tusimple_labels
from hybriddepth.errors import ConfigError, DataError, HybridDepthError
from hybriddepth.eval import evaluate_checkpoint
from hybriddepth.inference import DepthPredictor, predict_files, read_intrinsics
from hybriddepth.models import create_depth_net, create_pose_net
from hybriddepth.train.coarse import CoarseDepthTask
from hybriddepth.train.data import make_loader
from hybriddepth.train.multiframe import MultiFrameDepthTask
from hybriddepth.train.run import make_trainer, start_run
from hybriddepth.train.task import SelfSupervisedDepthTask

SRC = Path(__file__).resolve().parents[1] / "src"
DATE = "2030_01_01"  # the procedural world's one date folder
DRIVE = f"{DATE}/{DATE}_drive_0001_sync"
TINY_CARD = {"kind": "depth", "name": "monodepth2_tiny", "options": {}, "height": 64, "width": 192}


# --- shared, read-only inputs -----------------------------------------------------------------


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


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory, write_depth_net, relabel) -> Env:
    root = tmp_path_factory.mktemp("bad_inputs")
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


# --- helpers the cases build with -------------------------------------------------------------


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
    Image.fromarray(np.full((16, 32, 3), 90, np.uint8)).save(buffer, format="PNG")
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


# --- the matrix -------------------------------------------------------------------------------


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

# images


@case("image/corrupt-png", DataError, r"{tmp}/kitti/.*/0000000002\.png: " + DECODE)
def _(tmp, env):
    root = raw_tree(tmp, env, frames=[2])
    write(frame_file(root, 2), b"\x89PNG\r\n\x1a\n" + b"garbage" * 20)
    raw_dataset(root, split(tmp, f"{DRIVE} 2 l"), frame_ids=(0,))[0]


@case("image/truncated-png", DataError, r"{tmp}/kitti/.*/0000000003\.png: " + DECODE)
def _(tmp, env):
    root = raw_tree(tmp, env, frames=[3])
    data = frame_file(root, 3).read_bytes()
    write(frame_file(root, 3), data[: len(data) // 2])
    raw_dataset(root, split(tmp, f"{DRIVE} 3 l"), frame_ids=(0,))[0]


@case(
    "image/missing-neighbour",
    DataError,
    r"{tmp}/split\.txt:1: '.* 2 l' needs .*/0000000003\.png\|\.jpg \(frame 1\)",
    r"use frame_ids that they satisfy",
    RESTORE,
)
def _(tmp, env):
    root = raw_tree(tmp, env, frames=[1, 2])
    raw_dataset(root, split(tmp, f"{DRIVE} 2 l"))


@case("image/tusimple-corrupt-jpg", DataError, r"{tmp}/tusimple/clips/a/20\.jpg: " + DECODE)
def _(tmp, env):
    write(tmp / "tusimple" / "clips" / "a" / "20.jpg", b"\xff\xd8\xff not a jpeg")
    labels(tmp / "tusimple", label_line())
    TuSimpleDataset(tmp / "tusimple", "labels.json", 64, 192)[0]


@case(
    "image/tusimple-missing",
    DataError,
    r"1 of 1 image files named by the TuSimple labels are missing under {tmp}",
    r"check the dataset root or re-extract the clips",
    r"{tmp}/labels\.json:1: {tmp}/clips/a/20\.jpg",
)
def _(tmp, env):
    labels(tmp, label_line())
    TuSimpleDataset(tmp, "labels.json", 64, 192)


@case(
    "image/annotated-depth-not-16-bit",
    DataError,
    r"{tmp}/kitti/.*/proj_depth/groundtruth/image_02/0000000002\.png: "
    r"expected a single-channel 16-bit PNG, got shape \(16, 32, 3\)",
)
def _(tmp, env):
    root = raw_tree(tmp, env, frames=[2], velodyne=False)
    write(root / DRIVE / "proj_depth" / "groundtruth" / "image_02" / "0000000002.png", png_bytes())
    export_ground_truth(
        root, split(tmp, f"{DRIVE} 2 l"), tmp / "gt.npz", source="annotated", progress=False
    )


@case("image/predict-missing-file", DataError, r"{tmp}/missing\.jpg: image file not found")
def _(tmp, env):
    predictor(env.mono).infer(tmp / "missing.jpg")


@case("image/predict-float-out-of-range", DataError, r"float images must be in \[0, 1\]")
def _(tmp, env):
    predictor(env.mono).infer(np.full((8, 8, 3), 1.5, np.float32))


# LiDAR


@case(
    "lidar/truncated-bin",
    DataError,
    r"{tmp}/scan\.bin: 20 bytes is not a multiple of 16 \(four float32 per point\)",
    r"truncated or not a KITTI velodyne scan",
)
def _(tmp, env):
    load_velodyne_points(write(tmp / "scan.bin", b"\0" * 20))


@case(
    "lidar/truncated-bin-in-dataset",
    DataError,
    r"{tmp}/kitti/.*/velodyne_points/data/0000000004\.bin: \d+ bytes is not a multiple of 16",
    r"truncated or not a KITTI velodyne scan",
)
def _(tmp, env):
    root = raw_tree(tmp, env, frames=[4])
    scan = frame_file(root, 4, "velodyne_points/data", ".bin")
    write(scan, scan.read_bytes()[:-5])
    raw_dataset(root, split(tmp, f"{DRIVE} 4 l"), frame_ids=(0,), load_depth=True)[0]


@case(
    "lidar/missing-scan",
    DataError,
    r"{tmp}/split\.txt:1: .* needs {tmp}/kitti/.*/0000000001\.bin \(LiDAR scan\)",
    RESTORE,
)
def _(tmp, env):
    root = raw_tree(tmp, env, frames=[1])
    frame_file(root, 1, "velodyne_points/data", ".bin").unlink()
    raw_dataset(root, split(tmp, f"{DRIVE} 1 l"), frame_ids=(0,), load_depth=True)


@case(
    "lidar/export-gt-missing-scan",
    DataError,
    r"Split lines lacking lidar ground-truth inputs",
    r"{tmp}/split\.txt:1: .* needs {tmp}/kitti/.*/0000000003\.bin",
    r"Check --data-path, or restore these files from the KITTI archives",
)
def _(tmp, env):
    root = raw_tree(tmp, env, frames=[3], velodyne=False)
    export_ground_truth(root, split(tmp, f"{DRIVE} 3 l"), tmp / "gt.npz", progress=False)


# calibration


@case(
    "calib/malformed-line",
    DataError,
    r"{tmp}/calib_cam_to_cam\.txt:2: expected 'key: values', got 'P_rect_02 1 2 3'",
    r"restore the file from the KITTI calibration archive",
)
def _(tmp, env):
    read_calib_file(write(tmp / "calib_cam_to_cam.txt", "calib_time: 9:00\nP_rect_02 1 2 3\n"))


@case(
    "calib/malformed-line-in-dataset",
    DataError,
    r"Problems in the split \(1\)",
    r"{tmp}/kitti/2030_01_01/calib_cam_to_cam\.txt:\d+: expected 'key: values'",
    RESTORE,
)
def _(tmp, env):
    root = raw_tree(tmp, env, frames=[2], velodyne=False)
    edit_calib(root, "calib_cam_to_cam.txt", append="this line is broken")
    raw_dataset(root, split(tmp, f"{DRIVE} 2 l"), frame_ids=(0,))


@case(
    "calib/short-projection",
    DataError,
    r"{tmp}/kitti/2030_01_01/calib_cam_to_cam\.txt: key 'P_rect_02' must hold 12 numbers",
    RESTORE,
)
def _(tmp, env):
    root = raw_tree(tmp, env, frames=[2], velodyne=False)
    edit_calib(root, "calib_cam_to_cam.txt", drop="P_rect_02", append="P_rect_02: 1 2 3")
    raw_dataset(root, split(tmp, f"{DRIVE} 2 l"), frame_ids=(0,))


@case(
    "calib/missing-velo-key",
    DataError,
    r"{tmp}/kitti/2030_01_01/calib_velo_to_cam\.txt: missing key 'R'",
    r"restore the file from the KITTI calibration archive",
)
def _(tmp, env):
    root = raw_tree(tmp, env, frames=[2])
    edit_calib(root, "calib_velo_to_cam.txt", drop="R:")
    raw_dataset(root, split(tmp, f"{DRIVE} 2 l"), frame_ids=(0,), load_depth=True)[0]


@case(
    "calib/missing-file",
    DataError,
    r"{tmp}/kitti/2030_01_01/calib_cam_to_cam\.txt: calibration file not found",
    RESTORE,
)
def _(tmp, env):
    root = raw_tree(tmp, env, frames=[2], velodyne=False)
    (root / DATE / "calib_cam_to_cam.txt").unlink()
    raw_dataset(root, split(tmp, f"{DRIVE} 2 l"), frame_ids=(0,))


@case("calib/not-utf8", DataError, r"{tmp}/calib\.txt: cannot read calibration file \(")
def _(tmp, env):
    read_calib_file(write(tmp / "calib.txt", b"\xff\xfe R: 1\n"))


@case(
    "calib/odometry-malformed",
    DataError,
    r"{tmp}/odom/sequences/00/calib\.txt:1: expected 'key: values', got 'P2 0 0'",
    RESTORE,
)
def _(tmp, env):
    root = tmp / "odom"
    shutil.copytree(env.world / "kitti_odom" / "sequences" / "00", root / "sequences" / "00")
    write(root / "sequences" / "00" / "calib.txt", "P2 0 0\n")
    KittiOdomDataset(root, split(tmp, "0 1 l"), 64, 192, frame_ids=(0,))


@case(
    "calib/poses-wrong-count",
    DataError,
    r"{tmp}/00\.txt:2: expected 12 numbers \(a 3x4 row-major pose\), got '1 2 3'",
)
def _(tmp, env):
    read_poses_file(write(tmp / "00.txt", "1 0 0 0 0 1 0 0 0 0 1 0\n1 2 3\n"))


# split files


def split_line_case(id: str, line: str, message: str) -> None:
    pattern = rf"{{tmp}}/split\.txt:2: '{re.escape(line)}': {message}"
    case(f"split/{id}", DataError, pattern)(
        lambda tmp, env: read_split_file(split(tmp, f"{DRIVE} 1 l", line))
    )


split_line_case("too-few-fields", f"{DRIVE} 1", r"expected 'folder frame side', got 2 fields")
split_line_case("too-many-fields", f"{DRIVE} 1 l x", r"expected 'folder frame side', got 4 fields")
split_line_case("non-integer-frame", f"{DRIVE} one l", r"frame 'one' is not a non-negative integer")
split_line_case("negative-frame", f"{DRIVE} -1 l", r"frame '-1' is not a non-negative integer")
split_line_case("bad-side", f"{DRIVE} 1 left", r"side 'left' must be 'l' or 'r'")


@case("split/missing-file", DataError, r"{tmp}/nowhere\.txt: split file not found")
def _(tmp, env):
    read_split_file(tmp / "nowhere.txt")


@case("split/empty", DataError, r"{tmp}/split\.txt: the split file has no lines")
def _(tmp, env):
    raw_dataset(env.world / "kitti", split(tmp, "", ""))


@case(
    "split/odometry-line-for-raw",
    DataError,
    r"{tmp}/split\.txt:1: '9 1 l': folder '9' is not '<date>/<date>_drive_<n>_sync'",
    r"odometry sequences load with KittiOdomDataset",
)
def _(tmp, env):
    raw_dataset(env.world / "kitti", split(tmp, "9 1 l"), frame_ids=(0,))


@case(
    "split/raw-line-for-odometry",
    DataError,
    r"{tmp}/split\.txt:1: '.*drive_0001_sync 1 l': folder .* is not a sequence number",
    r"raw drives load with KittiRawDataset",
)
def _(tmp, env):
    KittiOdomDataset(env.world / "kitti_odom", split(tmp, f"{DRIVE} 1 l"), 64, 192)


@case(
    "split/cli-export-gt-bad-line",
    2,
    r"^hybrid-depth export-gt: error: {tmp}/split\.txt:1: '.* x l': frame 'x' is not a non-negative",
)
def _(tmp, env):
    return cli(
        "export-gt",
        "--data-path",
        env.world / "kitti",
        "--split-file",
        split(tmp, f"{DRIVE} x l"),
        "--out",
        tmp / "gt.npz",
    )


# TuSimple labels


def label_case(id: str, line: str, message: str) -> None:
    case(f"tusimple/{id}", DataError, rf"{{tmp}}/labels\.json:2: {message}")(
        lambda tmp, env: read_tusimple_labels(labels(tmp, label_line(), line))
    )


label_case(
    "missing-lanes",
    label_line(lanes=None),
    r"missing key 'lanes'; every line needs raw_file, h_samples, lanes",
)
label_case(
    "lane-of-wrong-length",
    label_line(lanes=[[5.0, 6.0], [7.0]]),
    r"lane 1 has 1 x values but h_samples has 2; give one x per row \(-2 where the lane is absent\)",
)
label_case(
    "invalid-json",
    '{"raw_file": "clips/a/20.jpg",',
    r"not valid JSON \(.* at column \d+\); each line must be one JSON object",
)
label_case("not-an-object", "[1, 2]", r"expected a JSON object, got list")
label_case(
    "non-integer-row",
    label_line(h_samples=[10, 20.5]),
    r"h_samples\[1\] is 20\.5; expected an integer image row",
)
label_case(
    "non-finite-x",
    label_line().replace("6.0", "NaN"),
    r"lane 0, x\[1\] is nan; expected a finite number \(-2 where absent\)",
)
label_case("lanes-not-a-list", label_line(lanes=3), r"lanes must be a JSON list, got int")
label_case("empty-raw-file", label_line(raw_file=""), r"raw_file must be a non-empty path string")
label_case(
    "depths-per-lane",
    label_line(depths=[]),
    r"depths has 0 lanes but lanes has 1; give one depth list per lane",
)


@case(
    "tusimple/missing-file",
    DataError,
    r"{tmp}/label_data_0313\.json: label file not found; check the path or the dataset root",
)
def _(tmp, env):
    TuSimpleDataset(tmp, "label_data_0313.json", 64, 192)


@case(
    "tusimple/not-utf8",
    DataError,
    r"{tmp}/labels\.json: cannot read label file .*expected UTF-8 JSON lines",
)
def _(tmp, env):
    read_tusimple_labels(write(tmp / "labels.json", b"\xff\xfe{}"))


@case(
    "tusimple/no-usable-lane",
    DataError,
    r"{tmp}: none of the 1 labelled images .* has a lane with 7 visible rows; check the label files",
)
def _(tmp, env):
    write(tmp / "clips" / "a" / "20.jpg", png_bytes())
    LanePatchDataset(tmp, labels(tmp, label_line()), 64, 192)


# configs: keys, types, files


def config_case(id: str, expect, *patterns: str):
    return case(f"config/{id}", expect, *patterns)


config_case(
    "unknown-key-override",
    ConfigError,
    r"unknown config key\(s\) \['optim\.lrr'\]; valid keys under 'optim': \[.*'lr'",
)(lambda tmp, env: load_config("tiny", ["optim.lrr=1e-4"]))
config_case(
    "unknown-key-in-yaml",
    ConfigError,
    r"unknown config key\(s\) \['loss\.smoothnes_weight'\].*'smoothness_weight'",
)(
    lambda tmp, env: load_config(
        str(write(tmp / "run.yaml", "base: tiny\nloss:\n  smoothnes_weight: 0.1\n"))
    )
)
config_case(
    "unknown-top-level-key",
    ConfigError,
    r"unknown config key\(s\) \['optimiser'\]; valid keys at the top level: \[.*'optim'",
)(lambda tmp, env: load_config(str(write(tmp / "run.yaml", "optimiser: {lr: 1}\n"))))
config_case("wrong-type", ConfigError, r"config key 'data\.height': 'tall' is not of type int")(
    lambda tmp, env: load_config("tiny", ["data.height=tall"])
)
config_case(
    "wrong-type-list-item",
    ConfigError,
    r"config key 'data\.frame_ids\[1\]': 'x' is not of type int",
)(lambda tmp, env: load_config("tiny", ["data.frame_ids=[0, x]"]))
config_case("section-not-a-mapping", ConfigError, r"config key 'optim' must be a mapping")(
    lambda tmp, env: load_config(str(write(tmp / "run.yaml", "optim: 3\n")))
)
config_case("malformed-override", ConfigError, r"override 'optim' must look like key\.sub=value")(
    lambda tmp, env: load_config("tiny", ["optim"])
)
config_case("invalid-yaml", ConfigError, r"{tmp}/run\.yaml: not valid YAML")(
    lambda tmp, env: load_config(str(write(tmp / "run.yaml", "optim: [1\n")))
)
config_case("yaml-not-a-mapping", ConfigError, r"{tmp}/run\.yaml: a config file must be a mapping")(
    lambda tmp, env: load_config(str(write(tmp / "run.yaml", "- 1\n")))
)
config_case(
    "unknown-preset", ConfigError, r"unknown preset 'tinyy'; presets: .*tiny.* \(or a \.yaml file\)"
)(lambda tmp, env: load_config("tinyy"))
config_case("missing-yaml", ConfigError, r"config file {tmp}/none\.yaml not found")(
    lambda tmp, env: load_config(str(tmp / "none.yaml"))
)
config_case("base-cycle", ConfigError, r"{tmp}/self\.yaml: 'base' presets form a cycle")(
    lambda tmp, env: load_config(str(write(tmp / "self.yaml", "base: self.yaml\n")))
)
config_case(
    "coarse-config-to-train",
    2,
    r"^hybrid-depth train: error: coarse_tiny: 'coarse' config given to hybrid-depth train; "
    r"run it with hybrid-depth coarse",
)(lambda tmp, env: cli("train", "--config", "coarse_tiny"))
config_case(
    "fine-config-to-coarse",
    2,
    r"^hybrid-depth coarse: error: tiny: 'fine' config given to hybrid-depth coarse; "
    r"run it with hybrid-depth train",
)(lambda tmp, env: cli("coarse", "--config", "tiny"))
config_case(
    "cli-unknown-key",
    2,
    r"^hybrid-depth train: error: unknown config key\(s\) \['trainer\.max_step'\]",
)(lambda tmp, env: cli("train", "--config", "tiny", "trainer.max_step=1"))

# configs: values out of range or inconsistent

config_case(
    "height-not-a-multiple",
    ConfigError,
    r"data\.height x data\.width = 50x192: monodepth2_tiny needs multiples of 32",
)(lambda tmp, env: task("tiny", "data.height=50"))
config_case(
    "frame-ids-without-target",
    ConfigError,
    r"data\.frame_ids must start with 0 \(the target frame\), got \[1, 0\]",
)(lambda tmp, env: task("tiny", "data.frame_ids=[1, 0]"))
config_case(
    "no-source-frames",
    ConfigError,
    r"nothing to learn from: give source frames \(data\.frame_ids\) or data\.stereo=true",
)(lambda tmp, env: task("tiny", "data.frame_ids=[0]"))
config_case(
    "unknown-optimizer", ConfigError, r"optim\.optimizer='sgd': choose one of \['adam', 'adamw'\]"
)(lambda tmp, env: task("tiny", "optim.optimizer=sgd"))
config_case(
    "unknown-depth-net",
    ConfigError,
    r"unknown depth net 'monodepth9'; registered: .*monodepth2_r18",
)(lambda tmp, env: task("tiny", "model.depth_net=monodepth9"))
config_case(
    "unknown-depth-arg",
    ConfigError,
    r"depth net 'monodepth2_tiny' has no option\(s\) \['layers'\]; it accepts \[\]",
)(lambda tmp, env: task("tiny", "model.depth_args={layers: 3}"))
config_case(
    "max-nonfinite-steps-0",
    ConfigError,
    r"trainer\.max_nonfinite_steps=0: give 1 or more",
)(
    lambda tmp, env: make_trainer(
        load_config("tiny", ["trainer.max_nonfinite_steps=0", f"run_dir={tmp}/run"]), []
    )
)
config_case(
    "static-camera-prob-2",
    ConfigError,
    r"multi\.static_camera_prob=2\.0: give a probability",
)(lambda tmp, env: task("manydepth_tiny", "multi.static_camera_prob=2", cls=MultiFrameDepthTask))
config_case(
    "zero-pose-prob-negative",
    ConfigError,
    r"multi\.zero_pose_prob=-0\.1: give a probability",
)(lambda tmp, env: task("manydepth_tiny", "multi.zero_pose_prob=-0.1", cls=MultiFrameDepthTask))
config_case(
    "augmentation-probs-above-1",
    ConfigError,
    r"multi\.static_camera_prob \+ multi\.zero_pose_prob must be at most 1",
)(
    lambda tmp, env: task(
        "manydepth_tiny",
        "multi.static_camera_prob=0.6",
        "multi.zero_pose_prob=0.6",
        cls=MultiFrameDepthTask,
    )
)
config_case("freeze-epoch-negative", ConfigError, r"multi\.freeze_epoch=-1: give an epoch >= 0")(
    lambda tmp, env: task("manydepth_tiny", "multi.freeze_epoch=-1", cls=MultiFrameDepthTask)
)
config_case(
    "freeze-epoch-0-without-teacher",
    ConfigError,
    r"multi\.freeze_epoch=0 never trains the teacher .*model\.teacher_from=<run directory>",
)(lambda tmp, env: task("manydepth_tiny", "multi.freeze_epoch=0", cls=MultiFrameDepthTask))
config_case("matching-frames-0", ConfigError, r"num_matching_frames=0: at least 1 is needed")(
    lambda tmp, env: task("manydepth_tiny", "multi.num_matching_frames=0", cls=MultiFrameDepthTask)
)
config_case(
    "multi-frame-task-single-frame-net",
    ConfigError,
    r"model\.depth_net='monodepth2_tiny' is a single-frame net; .*needs a manydepth_\* net",
)(
    lambda tmp, env: task(
        "manydepth_tiny", "model.depth_net=monodepth2_tiny", cls=MultiFrameDepthTask
    )
)
config_case(
    "multi-frame-teacher",
    ConfigError,
    r"model\.teacher_net='manydepth_tiny': the teacher must be a single-frame net",
)(
    lambda tmp, env: task(
        "manydepth_tiny", "model.teacher_net=manydepth_tiny", cls=MultiFrameDepthTask
    )
)
config_case(
    "multi-frame-without-previous",
    ConfigError,
    r"data\.frame_ids=\[0, 1\]: multi-frame training needs the previous frame -1",
)(lambda tmp, env: task("manydepth_tiny", "data.frame_ids=[0, 1]", cls=MultiFrameDepthTask))
config_case(
    "coarse-unknown-intramodal",
    ConfigError,
    r"loss\.intramodal='pairs': choose one of \('two_view', 'authors'\)",
)(lambda tmp, env: coarse_task("loss.intramodal=pairs"))
config_case(
    "coarse-negative-weight",
    ConfigError,
    r"loss\.language_weight=-1\.0, loss\.intramodal_weight=1\.0: weights must be >= 0",
)(lambda tmp, env: coarse_task("loss.language_weight=-1"))
config_case(
    "coarse-single-frame-net",
    ConfigError,
    r"model\.depth_net must be hybrid_rn50_vitb14, hybrid_tiny",
)(lambda tmp, env: coarse_task("model.depth_net=monodepth2_tiny"))
config_case(
    "coarse-one-rank-word",
    ConfigError,
    r"rank_words \['far'\]: at least 2 rank words are needed",
)(lambda tmp, env: coarse_task("model.rank_words=[far]"))


# configs: the switches of the paper and the authors' code, one case per kind of mistake


def hybrid_task(options: str, *overrides: str):
    return task("hybrid_tiny", f"model.depth_args={{{options}}}", *overrides)


for option, value, choices in (
    ("fusion", "sum", r"\('project', 'authors'\)"),
    ("decoder", "dpt", r"\('hybrid', 'authors'\)"),
    ("text_norm", "l1", r"\('row', 'frobenius'\)"),
    ("text_trainable", "some", r"\('none', 'authors', 'all'\)"),
    ("dino_trainable", "half", r"\('all', 'last_block', 'none'\)"),
    ("clip_normalisation", "laion", r"\['clip', 'imagenet', 'none'\]"),
    ("dino_normalisation", "clip2", r"\['clip', 'imagenet', 'none'\]"),
):
    config_case(
        f"net-unknown-{option}", ConfigError, rf"{option}='{value}': choose one of {choices}"
    )(lambda tmp, env, option=option, value=value: hybrid_task(f"{option}: {value}"))
config_case(
    "net-align-scale-0", ConfigError, r"align_scale=0\.0: give a positive similarity scale"
)(lambda tmp, env: hybrid_task("align_scale: 0.0"))
config_case(
    "net-authors-fusion-one-tower",
    ConfigError,
    r"fusion='authors' concatenates DINO and CLIP: keep use_clip and use_dino",
)(lambda tmp, env: hybrid_task("fusion: authors, use_dino: false"))
config_case(
    "net-authors-decoder-without-dino",
    ConfigError,
    r"decoder='authors' reads every level on the DINO patch grid: keep use_dino",
)(lambda tmp, env: hybrid_task("decoder: authors, use_dino: false"))
config_case(
    "net-authors-decoder-size",
    ConfigError,
    r"data\.height x data\.width = 64x192: hybrid_tiny needs multiples of 14",
)(lambda tmp, env: hybrid_task("decoder: authors"))
config_case(
    "pose-unknown-normalisation",
    ConfigError,
    r"input_normalisation='imagenet': choose one of \('monodepth2', 'none'\)",
)(lambda tmp, env: task("tiny", "model.pose_args={input_normalisation: imagenet}"))
for key, value, pattern in (
    ("model.patch_feature", "mean", r"model\.patch_feature='mean': choose one of"),
    (
        "data.patch_rows",
        "random",
        r"data\.patch_rows='random': choose one of \('runs', 'authors'\)",
    ),
    ("data.point_scaling", "corners", r"point_scaling='corners': choose one of"),
    ("loss.text_norm", "l2", r"loss\.text_norm='l2': choose one of \('row', 'frobenius'\)"),
    ("loss.language_average", "pixels", r"loss\.language_average='pixels': choose one of"),
    ("loss.logit_scale", "-1", r"loss\.logit_scale=-1\.0: give a positive scale"),
):
    config_case(f"coarse-{key}", (ConfigError,), pattern)(
        lambda tmp, env, key=key, value=value: _coarse_setup(f"{key}={value}")
    )
config_case(
    "unknown-scheduler",
    ConfigError,
    r"optim\.scheduler='cosine': choose one of \('step', 'onecycle'\)",
)(lambda tmp, env: task("tiny", "optim.scheduler=cosine"))
config_case(
    "onecycle-div-factor",
    ConfigError,
    r"optim\.onecycle_div_factor=0\.5: give a factor of 1 or more",
)(lambda tmp, env: task("tiny", "optim.onecycle_div_factor=0.5"))
config_case(
    "gradient-clip-negative",
    ConfigError,
    r"trainer\.gradient_clip_val=-1\.0, trainer\.gradient_clip_algorithm='norm': give a value >= 0",
)(
    lambda tmp, env: make_trainer(
        load_config("tiny", ["trainer.gradient_clip_val=-1", f"run_dir={tmp}/run"]), []
    )
)
config_case(
    "onecycle-with-optimiser-restart",
    ConfigError,
    r"optim\.scheduler=onecycle runs over the whole run's steps: it takes no optimiser restart "
    r"at the freeze; set multi\.restart_optimizer_at_freeze=false",
)(lambda tmp, env: task("manydepth_tiny", "optim.scheduler=onecycle", cls=MultiFrameDepthTask))


def _coarse_setup(*overrides: str) -> None:
    """A coarse task and its data module set up, where the data options are read."""
    from hybriddepth.train.coarse import LanePatchDataModule

    coarse = coarse_task(*overrides)
    LanePatchDataModule(coarse.config.data, coarse.model.num_patches).setup()


def train_cli(tmp: Path, env: Env, *overrides: str) -> tuple[int, str]:
    world = env.world
    return cli(
        "train",
        "--config",
        "tiny",
        f"run_dir={tmp}/run",
        f"data.data_path={world}/kitti",
        f"data.train_split={world}/splits/synthetic/train_files.txt",
        "data.val_split=",
        "trainer.max_steps=1",
        *overrides,
    )


config_case(
    "duplicate-frame-ids",
    2,
    r"^hybrid-depth train: error: frame_ids must be distinct integer offsets or 's' \(stereo\), "
    r"got \(0, 1, 1\)",
)(lambda tmp, env: train_cli(tmp, env, "data.frame_ids=[0, 1, 1]"))
config_case(
    "unknown-image-extension",
    2,
    r"^hybrid-depth train: error: img_ext must be 'png', 'jpg' or None \(detect\), got 'gif'",
)(lambda tmp, env: train_cli(tmp, env, "data.img_ext=gif"))
config_case(
    "missing-train-split",
    2,
    r"^hybrid-depth train: error: split '{tmp}/none\.txt': no such file, and not a shipped split",
)(lambda tmp, env: train_cli(tmp, env, f"data.train_split={tmp}/none.txt"))
config_case(
    "resume-without-checkpoint",
    2,
    r"^hybrid-depth train: error: --resume: {tmp}/run/checkpoints/last\.ckpt not found; "
    r"start the run without --resume",
)(lambda tmp, env: cli("train", "--config", "tiny", "--resume", f"run_dir={tmp}/run"))


@config_case(
    "run-directory-taken",
    2,
    r"^hybrid-depth train: error: {tmp}/run already holds a run; pass --resume to continue it, "
    r"or set name=\.\.\. for a new run",
)
def _(tmp, env):
    write(tmp / "run" / "checkpoints" / "last.ckpt", b"")
    return cli("train", "--config", "tiny", f"run_dir={tmp}/run")


# checkpoints: model.init_from, model.teacher_from, pretrained weights


def init_from(path) -> Any:
    return task("hybrid_tiny", f"model.init_from={path}")


case(
    "checkpoint/init-from-depth-net",
    DataError,
    r"{env}/hybrid/depth_net\.safetensors: not a stage-1 checkpoint",
    r"model\.init_from takes the stage1\.safetensors of a coarse run",
)(lambda tmp, env: init_from(env.hybrid))
case(
    "checkpoint/init-from-other-architecture",
    DataError,
    r"{env}/coarse_no_dino/stage1\.safetensors: the stage-1 checkpoint \(built for hybrid_tiny "
    r"\{'use_dino': False\}\) does not fit this HybridDepthNet: encoder: \d+ missing keys",
    r"Give the fine stage the model\.depth_net and depth_args the coarse stage used",
)(lambda tmp, env: init_from(env.stage1_no_dino))
case(
    "checkpoint/init-from-into-single-frame-net",
    ConfigError,
    r"model\.init_from={env}/coarse/stage1\.safetensors: EncoderDecoderDepthNet has no "
    r"Hybrid-depth encoder.*use a hybrid_\* depth net",
)(lambda tmp, env: task("tiny", f"model.init_from={env.stage1}"))
case(
    "checkpoint/init-from-missing",
    DataError,
    r"{tmp}/nothing: stage-1 checkpoint not found; run hybrid-depth coarse first",
    r"or set model\.init_from=null",
)(lambda tmp, env: init_from(tmp / "nothing"))
case(
    "checkpoint/init-from-truncated",
    DataError,
    r"{tmp}/truncated\.safetensors: not a safetensors file",
)(lambda tmp, env: init_from(truncated(tmp, env.stage1)))
case(
    "checkpoint/teacher-from-other-architecture",
    DataError,
    r"{env}/hybrid/depth_net\.safetensors: holds the depth net 'hybrid_tiny', not the depth net "
    r"'monodepth2_tiny' it should start",
    r"configure that net \(with its options\) or give a file of this one",
)(lambda tmp, env: start_teacher(tmp, env.hybrid))
case(
    "checkpoint/teacher-from-stage1",
    DataError,
    r"{env}/coarse/stage1\.safetensors: a stage-1 \(coarse\) checkpoint",
    r"use that run's depth_net\.safetensors",
)(lambda tmp, env: start_teacher(tmp, env.stage1))
case(
    "checkpoint/teacher-from-lightning-ckpt",
    DataError,
    r"{tmp}/last\.ckpt: a Lightning training checkpoint; pass the run directory or its "
    r"depth_net\.safetensors",
)(lambda tmp, env: start_teacher(tmp, write(tmp / "last.ckpt", b"")))
case(
    "checkpoint/teacher-from-unfinished-run",
    DataError,
    r"{tmp}/run: run directory without depth_net\.safetensors; has training finished\?",
)(lambda tmp, env: (tmp / "run").mkdir() or start_teacher(tmp, tmp / "run"))
case(
    "checkpoint/pretrained-file-missing",
    ConfigError,
    r"pretrained weights file {tmp}/resnet18\.pth not found",
)(
    lambda tmp, env: task(
        "tiny",
        "model.depth_net=monodepth2_r18",
        f"model.depth_args={{pretrained: {tmp}/resnet18.pth}}",
    )
)

# checkpoints: what DepthPredictor, load_network and read_card are given

case(
    "checkpoint/predict-other-architecture",
    DataError,
    r"{tmp}/relabelled\.safetensors: its weights do not fit a hybrid_tiny \{\}: \d+ missing keys",
)(
    lambda tmp, env: predictor(
        env.relabel(env.mono_file, tmp / "relabelled.safetensors", name="hybrid_tiny")
    )
)
case(
    "checkpoint/predict-truncated",
    DataError,
    r"{tmp}/truncated\.safetensors: not a safetensors file",
)(lambda tmp, env: predictor(truncated(tmp, env.mono_file)))
case(
    "checkpoint/predict-last-byte-missing",
    DataError,
    r"{tmp}/truncated\.safetensors: not a safetensors file",
)(lambda tmp, env: predictor(truncated(tmp, env.mono_file, fraction=0.9999)))
case(
    "checkpoint/predict-png-renamed",
    DataError,
    r"{tmp}/image\.safetensors: not a safetensors file",
)(lambda tmp, env: predictor(write(tmp / "image.safetensors", env.image.read_bytes())))


@case(
    "checkpoint/predict-pickle-renamed",
    DataError,
    r"{tmp}/model\.safetensors: not a safetensors file",
)
def _(tmp, env):
    torch.save({"weight": torch.zeros(2)}, tmp / "model.safetensors")
    predictor(tmp / "model.safetensors")


@case(
    "checkpoint/foreign-safetensors",
    DataError,
    r"{tmp}/plain\.safetensors: not a hybrid-depth network file \(metadata format None",
    r"export one with hybrid-depth train",
)
def _(tmp, env):
    save_file({"weight": torch.zeros(3)}, str(tmp / "plain.safetensors"))
    predictor(tmp / "plain.safetensors")


case(
    "checkpoint/corrupt-metadata",
    DataError,
    r"{tmp}/relabelled\.safetensors: corrupt hybrid-depth metadata \(.*\); re-export the network",
)(
    lambda tmp, env: read_card(
        env.relabel(env.mono_file, tmp / "relabelled.safetensors", raw={"card": "{b"})
    )
)
case(
    "checkpoint/predict-lightning-ckpt",
    DataError,
    r"{tmp}/last\.ckpt: a Lightning training checkpoint \(for resuming\); pass the run directory "
    r"or its depth_net\.safetensors",
)(lambda tmp, env: predictor(write(tmp / "last.ckpt", b"PK")))
case(
    "checkpoint/predict-stage1",
    DataError,
    r"{env}/coarse/stage1\.safetensors: a stage-1 \(coarse\) checkpoint.*train the fine stage",
)(lambda tmp, env: predictor(env.stage1))
case(
    "checkpoint/predict-pose-net",
    DataError,
    r"{env}/posenet/pose_net\.safetensors: holds a pose net \(posenet_tiny\), not a depth net; "
    r"pass the depth_net\.safetensors beside it",
)(lambda tmp, env: predictor(env.pose))
case(
    "checkpoint/predict-multi-frame-without-pose-net",
    DataError,
    r"{env}/manydepth/pose_net\.safetensors not found: a multi-frame net runs with its run's "
    r"pose net beside its depth file; pass the run directory",
)(lambda tmp, env: predictor(env.manydepth))
case(
    "checkpoint/predict-onnx",
    DataError,
    r"{tmp}/model\.onnx: an ONNX graph; run it with onnxruntime",
)(lambda tmp, env: predictor(write(tmp / "model.onnx", b"\x08\x07")))
case(
    "checkpoint/predict-empty-folder",
    DataError,
    r"{tmp}: neither an export bundle \(config\.json\) nor a training run "
    r"\(depth_net\.safetensors\)",
)(lambda tmp, env: predictor(tmp))
case(
    "checkpoint/bundle-unreadable-config",
    DataError,
    r"{tmp}/config\.json: unreadable bundle config \(.*\); export again",
)(lambda tmp, env: write(tmp / "config.json", "{not json") and predictor(tmp))
case(
    "checkpoint/bundle-without-weights",
    DataError,
    r"{tmp}/model\.safetensors: missing from the bundle; export it again",
)(
    lambda tmp, env: (
        write(tmp / "config.json", json.dumps({"format": FORMAT, "card": TINY_CARD}))
        and predictor(tmp)
    )
)
case(
    "checkpoint/load-network-wrong-kind",
    DataError,
    r"{env}/mono/depth_net\.safetensors: holds a depth net, expected a pose net",
)(lambda tmp, env: load_network(env.mono_file, "pose"))
case(
    "checkpoint/load-stage1-given-depth-net",
    DataError,
    r"{env}/mono/depth_net\.safetensors: not a stage-1 checkpoint",
)(lambda tmp, env: load_stage1(create_depth_net("hybrid_tiny"), env.mono_file))
case(
    "checkpoint/cli-export-lightning-ckpt",
    2,
    r"^hybrid-depth export: error: {tmp}/last\.ckpt: a Lightning training checkpoint",
)(
    lambda tmp, env: cli(
        "export", "--checkpoint", write(tmp / "last.ckpt", b"PK"), "--out", tmp / "bundle"
    )
)

# checkpoints and ground truth given to evaluate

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
)(
    lambda tmp, env: cli(
        "evaluate",
        "--checkpoint",
        env.stage1,
        "--data-path",
        env.world / "kitti",
        "--split-file",
        env.test_split,
        "--gt",
        env.gt,
        "--device",
        "cpu",
    )
)

# intrinsics files

SHAPES = r'intrinsics must be a 3x3 matrix, \{"K": matrix\} or \{"fx", "fy", "cx", "cy"\}'
for name, text, expected in [
    ("malformed", "{not json", r"cannot read intrinsics JSON \(Expecting property name"),
    (
        "negative-focal",
        '{"fx": -700, "fy": 700, "cx": 320, "cy": 96}',
        r"focal lengths must be positive, got fx=-700\.0",
    ),
    (
        "zero-focal",
        '{"fx": 700, "fy": 0, "cx": 320, "cy": 96}',
        r"focal lengths must be positive, got fx=700\.0, fy=0\.0",
    ),
    ("missing-key", '{"fx": 700, "fy": 700, "cx": 320}', SHAPES + r" \('cy'\)"),
    ("matrix-2x2", "[[1, 0], [0, 1]]", SHAPES + r" \(K has shape \(2, 2\), not 3x3\)"),
    ("K-2x3", '{"K": [[1, 0, 0], [0, 1, 0]]}', SHAPES + r" \(K has shape \(2, 3\), not 3x3\)"),
    (
        "text-value",
        '{"fx": "wide", "fy": 700, "cx": 320, "cy": 96}',
        SHAPES + r" \(could not convert",
    ),
    ("null", "null", SHAPES),
]:
    case(f"intrinsics/{name}", DataError, r"{tmp}/camera\.json: " + expected)(
        lambda tmp, env, text=text: read_intrinsics(intrinsics(tmp, text))
    )

case(
    "intrinsics/absent",
    DataError,
    r"{tmp}/camera\.json: cannot read intrinsics JSON \(.*No such file",
)(lambda tmp, env: read_intrinsics(tmp / "camera.json"))
case(
    "intrinsics/cli-negative-focal",
    2,
    r"^hybrid-depth predict: error: {tmp}/camera\.json: focal lengths must be positive",
)(
    lambda tmp, env: predict_cli(
        env,
        tmp,
        env.image,
        options=["--intrinsics", intrinsics(tmp, "[[-5, 0, 3], [0, 5, 2], [0, 0, 1]]")],
    )
)

# predict inputs: each bad one is skipped with a warning, and the command exits 1

case(
    "predict/missing-path",
    1,
    r"warning: skipped {tmp}/nowhere\.jpg: not found",
    r"1 input\(s\) failed: {tmp}/nowhere\.jpg",
)(lambda tmp, env: predict_cli(env, tmp, tmp / "nowhere.jpg"))
case(
    "predict/empty-folder",
    1,
    r"warning: skipped {tmp}/empty: folder without images or videos",
)(lambda tmp, env: (tmp / "empty").mkdir() or predict_cli(env, tmp, tmp / "empty"))
case(
    "predict/glob-matching-nothing",
    1,
    r"warning: skipped {tmp}/\*\.tiff: no file matches this pattern",
)(lambda tmp, env: predict_cli(env, tmp, f"{tmp}/*.tiff"))
case(
    "predict/text-file-named-jpg",
    1,
    r"warning: skipped {tmp}/notes\.jpg: {tmp}/notes\.jpg: " + DECODE,
    r"1 input\(s\) failed: {tmp}/notes\.jpg\n",  # and the good image beside it was predicted
)(lambda tmp, env: predict_cli(env, tmp, write(tmp / "notes.jpg", "not an image"), env.image))
case(
    "predict/corrupt-video",
    1,
    r"warning: skipped {tmp}/clip\.mp4: cannot open the video \(",
)(lambda tmp, env: predict_cli(env, tmp, write(tmp / "clip.mp4", b"not a video" * 8)))
case(
    "predict/unknown-save-format",
    ConfigError,
    r"--save exr: choose among npy,png16,color,ply",
)(
    lambda tmp, env: predict_files(
        env.mono, [str(env.image)], tmp / "out", ["exr"], device="cpu", progress=False
    )
)
case(
    "predict/ply-without-intrinsics",
    2,
    r"^hybrid-depth predict: error: --save ply needs camera intrinsics: --intrinsics FILE\.json",
)(lambda tmp, env: predict_cli(env, tmp, env.image, options=["--save", "ply"]))
case(
    "predict/cli-lightning-ckpt",
    2,
    r"^hybrid-depth predict: error: {tmp}/last\.ckpt: a Lightning training checkpoint",
)(
    lambda tmp, env: cli(
        "predict",
        "--checkpoint",
        write(tmp / "last.ckpt", b"PK"),
        "--out",
        tmp / "out",
        env.image,
    )
)


# --- inputs whose answers were added with this matrix ---------------------------------------


for _key, _value, _want in (
    ("lr", "-1", r"optim\.lr=-1\.0: give a positive rate"),
    ("weight_decay", "-1", r"optim\.weight_decay=-1\.0: give 0 or more"),
    ("lr_step_epochs", "0", r"optim\.lr_step_epochs=0: give 1 or more"),
    ("lr_gamma", "2", r"optim\.lr_gamma=2\.0: give a factor in \(0, 1\]"),
):
    case(f"config/optim-{_key}-out-of-range", ConfigError, _want)(
        lambda tmp, env, k=_key, v=_value: task("tiny", f"optim.{k}={v}")
    )
case(
    "config/depth-range-inverted",
    ConfigError,
    r"model\.min_depth=200\.0, model\.max_depth=100\.0: give 0 < min_depth < max_depth",
)(lambda tmp, env: task("tiny", "model.min_depth=200"))
case("config/batch-size-zero", ConfigError, r"data\.batch_size=0, data\.num_workers=0: give")(
    lambda tmp, env: make_loader(range(4), load_config("tiny", ["data.batch_size=0"]).data, True)
)
case("config/trainer-precision", ConfigError, r"trainer\.\* settings .*'bogus'")(
    lambda tmp, env: make_trainer(
        load_config("tiny", [f"run_dir={tmp}", "trainer.precision=bogus"]), []
    )
)
case(
    "checkpoint/resume-from-a-cut-off-last-ckpt",
    DataError,
    r"--resume: {tmp}/run/checkpoints/last\.ckpt is not a readable checkpoint .*copy the newest",
)(
    lambda tmp, env: start_run(
        load_config("tiny", [f"run_dir={tmp / 'run'}"]),
        resume=bool(write(tmp / "run" / "checkpoints" / "last.ckpt", b"PK\x03\x04 cut")),
    )
)
case(
    "checkpoint/teacher-from-missing",
    ConfigError,
    r"model\.teacher_from={tmp}/nowhere: not found; give a single-frame run directory",
)(lambda tmp, env: start_teacher(tmp, tmp / "nowhere"))
case(
    "checkpoint/pretrained-file-corrupt",
    ConfigError,
    r"cannot read weights file {tmp}/r18\.safetensors \(.*\): it must be a safetensors file or a "
    r"plain torch state dict .*; download it again",
)(
    lambda tmp, env: create_depth_net(
        "monodepth2_r18", pretrained=str(write(tmp / "r18.safetensors", b"not safetensors"))
    )
)
case("intrinsics/not-finite", DataError, r"{tmp}/camera\.json: intrinsics must be finite")(
    lambda tmp, env: read_intrinsics(
        intrinsics(tmp, '{"fx": NaN, "fy": 1.92, "cx": 0.5, "cy": 0.5}')
    )
)
case("predict/out-is-a-file", DataError, r"--out {tmp}/out\.txt: a file, not a folder")(
    lambda tmp, env: predict_files(
        env.mono, [str(env.image)], write(tmp / "out.txt", "x"), device="cpu", progress=False
    )
)
case("predict/bad-device", ConfigError, r"--device 'tpu9': not a device")(
    lambda tmp, env: DepthPredictor.from_checkpoint(env.mono, device="tpu9")
)
case("evaluate/batch-size-zero", ConfigError, r"--batch-size 0: give 1 or more")(
    lambda tmp, env: evaluate(env, env.mono, batch_size=0)
)


def _category(case: Case) -> str:
    return case.id.partition("/")[0]


def test_the_matrix_covers_every_kind_of_input() -> None:
    ids = [c.id for c in CASES]
    assert len(ids) == len(set(ids)), "case ids must be unique"
    categories = {_category(c) for c in CASES}
    assert categories == {
        "image",
        "lidar",
        "calib",
        "split",
        "tusimple",
        "config",
        "checkpoint",
        "evaluate",
        "intrinsics",
        "predict",
    }
    assert len(CASES) >= 40


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_a_bad_input_gets_a_specific_helpful_message(case: Case, env: Env, tmp_path: Path) -> None:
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


# --- nothing unpickles ------------------------------------------------------------------------


def _torch_load_calls(tree: ast.AST) -> list[ast.Call]:
    """Calls of ``torch.load`` (``torch`` under any alias), ``torch.serialization.load``, or a
    ``load`` imported from either."""
    modules = {"torch": {"torch"}, "torch.serialization": {"torch.serialization"}}
    functions = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name in modules:
                    modules[alias.name].add(alias.asname or alias.name)
        elif isinstance(node, ast.ImportFrom):
            for alias in node.names:
                if node.module in modules and alias.name == "load":
                    functions.add(alias.asname or "load")
                if node.module == "torch" and alias.name == "serialization":
                    modules["torch.serialization"].add(alias.asname or "serialization")
    loaders = {f"{name}.load" for name in modules["torch"]}
    loaders |= {f"{name}.serialization.load" for name in modules["torch"]}
    loaders |= {f"{name}.load" for name in modules["torch.serialization"]}
    return [
        node
        for node in ast.walk(tree)
        if isinstance(node, ast.Call)
        and (
            ast.unparse(node.func) in loaders
            or (isinstance(node.func, ast.Name) and node.func.id in functions)
        )
    ]


def test_every_torch_load_in_src_passes_weights_only_true() -> None:
    files = sorted(SRC.rglob("*.py"))
    assert files
    found, unsafe = 0, []
    for path in files:
        for call in _torch_load_calls(ast.parse(path.read_text(), str(path))):
            found += 1
            weights_only = [k for k in call.keywords if k.arg == "weights_only"]
            safe = (
                len(weights_only) == 1
                and isinstance(weights_only[0].value, ast.Constant)
                and weights_only[0].value.value is True
            )
            if not safe:
                unsafe.append(f"{path.relative_to(SRC)}:{call.lineno}: {ast.unparse(call)}")
    assert not unsafe, "torch.load without weights_only=True:\n" + "\n".join(unsafe)
    assert found >= 1  # the one reader of published weights files (models/weights.py)


def test_the_torch_load_scan_catches_an_unsafe_call() -> None:
    source = (
        "import torch as th\nfrom torch import load as read\n"
        "th.load('a', weights_only=True)\nth.load('b')\nread('c', weights_only=False)\n"
    )
    calls = _torch_load_calls(ast.parse(source))
    assert [call.lineno for call in calls] == [3, 4, 5]
