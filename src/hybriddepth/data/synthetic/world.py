"""Generation of the procedural driving world in the KITTI raw, KITTI odometry and TuSimple layouts.

Layout written under ``out``::

    kitti/<date>/calib_cam_to_cam.txt, calib_velo_to_cam.txt, calib_imu_to_velo.txt
    kitti/<date>/<date>_drive_<nnnn>_sync/
        image_02/data/%010d.png          (image_03 too with stereo)
        velodyne_points/data/%010d.bin   float32 (N, 4): x, y, z, reflectance
        proj_depth/groundtruth/image_02/%010d.png   uint16 depth * 256, 0 = no depth (sky)
        semantic/image_02/%010d.png      uint8 class ids of every pixel (scene.CLASS_NAMES)
        poses.txt                        rectified camera 0 -> world, KITTI odometry format
    kitti_odom/sequences/%02d/image_2/%06d.png, calib.txt, times.txt; kitti_odom/poses/%02d.txt
    tusimple/clips/<drive>/%010d/20.jpg; label_data_train.json, label_data_val.json, test_label.json
    splits/synthetic/{train,val,test}_files.txt; splits/synthetic_odom/test_files_%02d.txt
    world.json                           what was generated, with the seed and the preset

World poses are relative to each drive's first frame, as in KITTI odometry.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from hybriddepth.data.io import write_uint16_png
from hybriddepth.data.kitti.splits import CAMERA
from hybriddepth.data.synthetic import calib, render
from hybriddepth.data.synthetic import scene as S
from hybriddepth.data.tusimple import write_tusimple_labels
from hybriddepth.errors import ConfigError, DataError, check_choice
from hybriddepth.files import out_folder

DATE = "2030_01_01"
LIDAR_ELEVATIONS = np.linspace(-24.9, 2.0, 64)  # degrees, HDL-64E-like
MAX_TUSIMPLE_DEPTH = 60.0  # m, lane points beyond this are marked absent


@dataclass(frozen=True)
class WorldConfig:
    """What to generate. Presets below; every field can be overridden."""

    width: int  # image width, pixels
    height: int  # image height, pixels
    drives: int  # number of drives; split into disjoint train / val / test drives
    frames: int  # frames per drive, 10 Hz
    lidar_azimuths: int  # LiDAR samples per revolution and beam
    moving_objects: int = (
        0  # cars driving in other lanes per drive (break the static-scene assumption)
    )
    stereo: bool = False  # also render image_03 (0.54 m baseline)
    seed: int = 0


PRESETS: dict[str, WorldConfig] = {
    "tiny": WorldConfig(width=208, height=64, drives=3, frames=6, lidar_azimuths=512),
    "small": WorldConfig(
        width=640, height=192, drives=4, frames=16, lidar_azimuths=1024, moving_objects=1
    ),
    "kitti": WorldConfig(
        width=1242, height=375, drives=4, frames=30, lidar_azimuths=2048, moving_objects=2
    ),
}


def resolve_config(preset: str, **overrides) -> WorldConfig:
    """A preset with the given non-None fields replaced, validated."""
    check_choice("world preset", preset, sorted(PRESETS))
    config = replace(PRESETS[preset], **{k: v for k, v in overrides.items() if v is not None})
    if config.drives < 3:
        raise ConfigError(
            f"drives={config.drives}: at least 3 are needed for disjoint train/val/test splits"
        )
    if config.frames < 3:
        raise ConfigError(
            f"frames={config.frames}: at least 3 are needed (train frames need both neighbours)"
        )
    if config.width < 16 or config.height < 16:
        raise ConfigError(
            f"image size {config.width}x{config.height} is too small (16x16 at least)"
        )
    return config


def drive_name(index: int) -> str:
    return f"{DATE}_drive_{index + 1:04d}_sync"


def split_roles(n_drives: int) -> list[str]:
    """Role of each drive: the last ~20% test, the ~10% before them val, the rest train."""
    n_test = max(1, round(0.2 * n_drives))
    n_val = max(1, round(0.1 * n_drives))
    return ["train"] * (n_drives - n_test - n_val) + ["val"] * n_val + ["test"] * n_test


def lane_labels(
    scene: S.Scene, pose: np.ndarray, K: np.ndarray, depth: np.ndarray, rows: np.ndarray
) -> tuple[list, list]:
    """TuSimple lanes of one view: x per row for every lane line, -2 where absent or occluded.

    Each lane line is the road-frame line X = x_m on the road plane; the row equation
    (v - cy) z = fy y is linear in the line parameter, so each row has a closed-form solution.

    Returns:
        lanes (L lists of len(rows) x values), depths (the same layout, camera z in metres).
    """
    width = depth.shape[1]
    R, c = pose[:3, :3], pose[:3, 3]
    along = R.T @ np.array([0.0, 0.0, 1.0])
    lanes, depths = [], []
    for xm in scene.markings:
        a = R.T @ (np.array([xm, scene.camera_height, 0.0]) - c)
        dv = rows - K[1, 2]
        denom = dv * along[2] - K[1, 1] * along[1]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (K[1, 1] * a[1] - dv * a[2]) / denom
        p = a[None, :] + s[:, None] * along[None, :]
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K[0, 0] * p[:, 0] / z + K[0, 2]
        ok = (dv > 0) & (z > 1.0) & (z < MAX_TUSIMPLE_DEPTH) & (u >= 0) & (u <= width - 1)
        ui = np.clip(np.round(u), 0, width - 1).astype(int)
        vi = rows.astype(int)
        ok &= depth[vi, ui] > 0.9 * np.where(ok, z, 0.0)  # occluded by a car or a pole
        if ok.sum() >= 2:
            lanes.append(np.where(ok, np.round(u, 1), -2.0).tolist())
            depths.append(np.where(ok, np.round(z, 3), -2.0).tolist())
    return lanes, depths


def tusimple_rows(height: int, cy: float) -> np.ndarray:
    """h_samples: TuSimple's 10-pixel spacing at 720 rows, scaled, from just below the horizon."""
    step = max(1, round(height / 72))
    start = int(np.ceil((cy + 0.05 * height) / step) * step)
    return np.arange(start, height, step)


def semantic_path(image_folder: str, frame: int) -> str:
    """A rendered label map's path inside its drive: ``semantic/image_02/%010d.png``."""
    return f"semantic/image_{image_folder}/{frame:010d}.png"


def read_labels(data_path: str | Path, folder: str, frame: int, side: str = "l") -> np.ndarray:
    """A view's (H, W) uint8 class ids (``CLASS_NAMES``), from the drive ``folder`` of the world's
    KITTI tree at ``data_path``."""
    path = Path(data_path) / folder / semantic_path(f"{CAMERA[side]:02d}", frame)
    if not path.is_file():
        raise DataError(
            f"{path}: no label map; label maps come with worlds generated by this version "
            "(hybrid-depth synth)"
        )
    return np.asarray(Image.open(path))


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.exists():
        dst.unlink()
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def _save_png(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.round(image * 255).astype(np.uint8)).save(path, compress_level=3)


def _depth_png(depth: np.ndarray) -> np.ndarray:
    scaled = np.where(np.isfinite(depth), np.round(depth * 256.0), 0.0)
    return np.where(scaled <= 65535, scaled, 0).astype(np.uint16)


def _generate_drive(config: WorldConfig, rig: calib.Rig, index: int, out: Path) -> dict:
    """Renders and writes one drive; returns its manifest entry (with the labels for TuSimple)."""
    rng = np.random.default_rng([config.seed, index])
    scene = S.make_scene(rng, config.frames, config.moving_objects)
    name = drive_name(index)
    drive_dir = out / "kitti" / DATE / name
    sides = {"02": 2, "03": 3} if config.stereo else {"02": 2}
    rows = tusimple_rows(config.height, rig.K[1, 2])
    first = np.linalg.inv(S.camera_to_road(scene, 0))
    poses, labels = [], []
    lidar_points = 0
    for frame in range(config.frames):
        cam0 = S.camera_to_road(scene, frame)
        poses.append(first @ cam0)
        for folder, cam in sides.items():
            pose = cam0 @ rig.camera_in_rect0(cam)
            image, depth, classes = render.render_view(
                scene, frame, pose, rig.K, config.height, config.width
            )
            _save_png(drive_dir / f"image_{folder}/data/{frame:010d}.png", image)
            label_png = drive_dir / semantic_path(folder, frame)
            label_png.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(classes).save(label_png, compress_level=3)
            png = drive_dir / f"proj_depth/groundtruth/image_{folder}/{frame:010d}.png"
            png.parent.mkdir(parents=True, exist_ok=True)
            write_uint16_png(png, _depth_png(depth))
            if cam == 2:
                lanes, lane_depths = lane_labels(
                    scene, pose, rig.K, np.where(np.isfinite(depth), depth, 1e9), rows
                )
                raw_file = f"clips/{name}/{frame:010d}/20.jpg"
                jpg = out / "tusimple" / raw_file
                jpg.parent.mkdir(parents=True, exist_ok=True)
                Image.fromarray(np.round(image * 255).astype(np.uint8)).save(jpg, quality=95)
                labels.append(
                    {
                        "lanes": lanes,
                        "h_samples": rows.tolist(),
                        "raw_file": raw_file,
                        "depths": lane_depths,
                    }
                )
        velo_pose = cam0 @ rig.velo_to_rect0()
        scan = render.scan_lidar(scene, frame, velo_pose, LIDAR_ELEVATIONS, config.lidar_azimuths)
        scan_path = drive_dir / f"velodyne_points/data/{frame:010d}.bin"
        scan_path.parent.mkdir(parents=True, exist_ok=True)
        scan.tofile(scan_path)
        lidar_points += len(scan)
    (drive_dir / "poses.txt").write_text(calib.format_poses(np.asarray(poses)))
    return {
        "name": name,
        "index": index,
        "lanes": scene.n_lanes,
        "frames": config.frames,
        "lidar_points_per_scan": lidar_points / config.frames,
        "tusimple": labels,
    }


def _write_odometry(out: Path, rig: calib.Rig, drive: dict, stereo: bool) -> None:
    """The same drive in the odometry layout (images hard-linked, not copied, where possible)."""
    seq = out / "kitti_odom" / "sequences" / f"{drive['index']:02d}"
    raw = out / "kitti" / DATE / drive["name"]
    for raw_folder, odom_folder in [("image_02", "image_2"), ("image_03", "image_3")][
        : 2 if stereo else 1
    ]:
        for frame in range(drive["frames"]):
            _link_or_copy(
                raw / f"{raw_folder}/data/{frame:010d}.png", seq / f"{odom_folder}/{frame:06d}.png"
            )
    calib.write_odometry_calibration(rig, seq / "calib.txt")
    (seq / "times.txt").write_text(
        "".join(f"{f * S.FRAME_DT:.6e}\n" for f in range(drive["frames"]))
    )
    poses_dir = out / "kitti_odom" / "poses"
    poses_dir.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(raw / "poses.txt", poses_dir / f"{drive['index']:02d}.txt")


def _write_splits(out: Path, drives: list[dict], stereo: bool) -> dict[str, int]:
    lines: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    for drive in drives:
        folder = f"{DATE}/{drive['name']}"
        n = drive["frames"]
        if drive["role"] == "train":
            sides = ("l", "r") if stereo else ("l",)
            lines["train"] += [f"{folder} {f} {s}" for f in range(1, n - 1) for s in sides]
        elif drive["role"] == "val":
            lines["val"] += [f"{folder} {f} l" for f in range(1, n - 1)]
        else:
            lines["test"] += [f"{folder} {f:010d} l" for f in range(n)]
            odom = out / "splits" / "synthetic_odom" / f"test_files_{drive['index']:02d}.txt"
            odom.parent.mkdir(parents=True, exist_ok=True)
            # Pose evaluation reads frame pairs (t, t+1): every line has its successor.
            odom.write_text("".join(f"{drive['index']} {f} l\n" for f in range(n - 1)))
    split_dir = out / "splits" / "synthetic"
    split_dir.mkdir(parents=True, exist_ok=True)
    for role, role_lines in lines.items():
        (split_dir / f"{role}_files.txt").write_text("".join(line + "\n" for line in role_lines))
    return {role: len(role_lines) for role, role_lines in lines.items()}


def run_drives(
    function: Callable[..., dict],
    jobs: list[tuple],
    workers: int,
    desc: str,
    progress: bool,
    unit: str = "drive",
) -> list[dict]:
    """``function(*job)`` of every job, in ``workers`` processes (each job has its own random
    stream, so the results do not depend on how many), in order, with a progress bar."""
    bar = tqdm(total=len(jobs), desc=desc, unit=unit, disable=not progress)
    results = []
    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for future in [pool.submit(function, *job) for job in jobs]:
                results.append(future.result())
                bar.update()
    else:
        for job in jobs:
            results.append(function(*job))
            bar.update()
    bar.close()
    return results


def generate_world(
    out: str | Path, config: WorldConfig, workers: int = 1, progress: bool = True
) -> dict:
    """Generates the world described by ``config`` under ``out`` and returns its manifest.

    Deterministic: the same config gives byte-identical files. Each drive has its own random
    stream (seeded by ``(seed, drive index)``), so adding drives leaves the existing ones unchanged.
    """
    out = out_folder(out)
    date_dir = out / "kitti" / DATE
    date_dir.mkdir(parents=True, exist_ok=True)
    rig = calib.make_rig(
        np.random.default_rng([config.seed, 1_000_003]), config.width, config.height
    )
    calib.write_raw_calibration(rig, date_dir)

    start = time.perf_counter()
    jobs = [(config, rig, i, out) for i in range(config.drives)]
    drives = run_drives(_generate_drive, jobs, workers, "rendering drives", progress)
    seconds = time.perf_counter() - start

    labels: dict[str, list] = {"train": [], "val": [], "test": []}
    for drive, role in zip(drives, split_roles(config.drives), strict=True):
        drive["role"] = role
        labels[role] += drive.pop("tusimple")
        _write_odometry(out, rig, drive, config.stereo)
    label_files = {
        "train": "label_data_train.json",
        "val": "label_data_val.json",
        "test": "test_label.json",
    }
    for role, name in label_files.items():
        write_tusimple_labels(out / "tusimple" / name, labels[role])

    n_frames = config.drives * config.frames
    manifest = {
        "config": asdict(config),
        "date": DATE,
        "intrinsics": rig.K.tolist(),
        "classes": list(S.CLASS_NAMES),
        "drives": drives,
        "split_lines": _write_splits(out, drives, config.stereo),
        "tusimple_labels": {role: len(v) for role, v in labels.items()},
        "render_seconds": round(seconds, 3),
        "frames_per_second": round(n_frames / seconds, 3),
    }
    # Timing varies run to run; keep it out of world.json so the files stay byte-identical.
    stable = {k: v for k, v in manifest.items() if k not in ("render_seconds", "frames_per_second")}
    (out / "world.json").write_text(json.dumps(stable, indent=2) + "\n")
    return manifest
