"""Tiny fake KITTI trees for the KITTI tests: synthetic calibration with round numbers (so
expected pixels and intrinsics can be worked out by hand), 32x16 images and velodyne scans of a
few points. The real calibration files in tests/fixtures are used where the point is the real
format."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch
import torchvision.transforms.functional as TF
from PIL import Image

from hybriddepth.data.kitti import (
    KittiRawDataset,
    SplitEntry,
)

REAL_CALIB = Path(__file__).resolve().parents[1] / "fixtures/kitti_calib/2011_09_26"

DATE = "2011_09_26"
DRIVE = f"{DATE}/{DATE}_drive_0001_sync"
# Synthetic rectified cameras: 64x32 images, 40 px focal length, right camera 0.54 m to the right.
CALIB_W, CALIB_H = 64, 32
FOCAL, CX_LEFT, CX_RIGHT, CY = 40.0, 30.2, 33.6, 15.4
# LiDAR axes (x forward, y left, z up) turned into camera axes; the camera sits 0.5 m ahead.
VELO_R = [0, -1, 0, 0, 0, -1, 1, 0, 0]
VELO_T = [0, 0, -0.5]
IMAGE_W, IMAGE_H = 32, 16  # the images on disk, and the datasets' scale-0 size
SCALES = 4


def write_calib(date_dir: Path, drop: Iterable[str] = ()) -> None:
    """Writes calib_cam_to_cam.txt and calib_velo_to_cam.txt, leaving out the keys in ``drop``."""
    cam = {
        "calib_time": "09-Jan-2012 13:57:47",
        "S_rect_02": [CALIB_W, CALIB_H],
        "R_rect_00": np.eye(3).ravel(),
        "P_rect_02": [FOCAL, 0, CX_LEFT, 0, 0, FOCAL, CY, 0, 0, 0, 1, 0],
        "S_rect_03": [CALIB_W, CALIB_H],
        "P_rect_03": [FOCAL, 0, CX_RIGHT, -0.54 * FOCAL, 0, FOCAL, CY, 0, 0, 0, 1, 0],
    }
    velo = {"calib_time": "15-Mar-2012 11:37:16", "R": VELO_R, "T": VELO_T}
    date_dir.mkdir(parents=True, exist_ok=True)
    for name, calib in (("calib_cam_to_cam.txt", cam), ("calib_velo_to_cam.txt", velo)):
        lines = [
            f"{key}: {format_values(value)}" for key, value in calib.items() if key not in drop
        ]
        (date_dir / name).write_text("\n".join(lines) + "\n")


def format_values(value: str | Iterable[float]) -> str:
    return value if isinstance(value, str) else " ".join(f"{float(x):.6e}" for x in value)


def write_image(path: Path, pixels: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.clip(pixels, 0, 255).astype(np.uint8)).save(path)


def write_scan(path: Path, xyz: Iterable[Iterable[float]]) -> None:
    """Writes a velodyne .bin of the given points (reflectance 0.5)."""
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.concatenate([xyz, np.full((len(xyz), 1), 0.5, np.float32)], axis=1).tofile(path)


def scan_of_frame(frame: int) -> list[tuple[float, float, float]]:
    """A point straight ahead at 10 + frame metres and one up and to the left."""
    return [(10.0 + frame, 0.0, 0.0), (8.5, 1.0, 0.5)]


def make_raw_tree(
    root: Path,
    frames: Iterable[int] = range(5),
    ext: str = ".png",
    same_image: bool = False,
    calib: bool = True,
) -> Path:
    """A KITTI raw root with one drive; frame f's images are a texture shifted by 10*f (+7 right)."""
    if calib:
        write_calib(root / DATE)
    texture = np.random.default_rng(0).integers(0, 200, (IMAGE_H, IMAGE_W, 3))
    for camera, shift in (("image_02", 0), ("image_03", 7)):
        for frame in frames:
            shade = 0 if same_image else 10 * frame + shift
            write_image(root / DRIVE / camera / "data" / f"{frame:010d}{ext}", texture + shade)
    for frame in frames:
        write_scan(
            root / DRIVE / "velodyne_points" / "data" / f"{frame:010d}.bin", scan_of_frame(frame)
        )
    return root


def write_split(path: Path, lines: Iterable[str]) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


def raw_dataset(root: Path, entries: Iterable[tuple[int, str]], **options) -> KittiRawDataset:
    split = [SplitEntry(DRIVE, frame, side) for frame, side in entries]
    return KittiRawDataset(root, split, IMAGE_H, IMAGE_W, **options)


def image_tensor(root: Path, frame: int, side: str) -> torch.Tensor:
    camera = "image_02" if side == "l" else "image_03"
    return TF.to_tensor(Image.open(root / DRIVE / camera / "data" / f"{frame:010d}.png"))
