"""KITTI calibration files and LiDAR scans: reading them, and projecting a scan into a depth map
as Monodepth2 does."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from hybriddepth.data.io import read_text
from hybriddepth.errors import ConfigError, DataError

PathLike = str | os.PathLike[str]
PathLike = str | os.PathLike[str]

DUPLICATE_MODES = ("reference", "exact")


def read_calib_file(path: PathLike) -> dict[str, np.ndarray | str]:
    """Reads a KITTI calibration file of ``key: values`` lines.

    Returns:
        Key -> float64 1-D array when every value parses as a number, else the stripped text
        (e.g. ``calib_time``).

    Raises:
        DataError: the file is missing, or a non-blank line has no colon.
    """
    path = Path(path)
    calib: dict[str, np.ndarray | str] = {}
    for number, line in enumerate(read_text(path, "calibration file").splitlines(), start=1):
        if not line.strip():
            continue
        key, colon, value = line.partition(":")
        if not colon:
            raise DataError(
                f"{path}:{number}: expected 'key: values', got {line.strip()!r}; "
                "restore the file from the KITTI calibration archive"
            )
        calib[key.strip()] = _parse_calib_value(value.strip())
    return calib


def _parse_calib_value(value: str) -> np.ndarray | str:
    try:
        numbers = [float(token) for token in value.split()]
    except ValueError:
        return value
    return np.array(numbers, dtype=np.float64) if numbers else value


def calib_matrix(
    calib: dict[str, np.ndarray | str], key: str, path: Path, shape: tuple[int, ...]
) -> np.ndarray:
    """``calib[key]`` reshaped to ``shape``; DataError naming the file and key otherwise."""
    value = calib.get(key)
    if value is None:
        raise DataError(
            f"{path}: missing key '{key}'; restore the file from the KITTI calibration archive"
        )
    size = int(np.prod(shape))
    if isinstance(value, str) or value.size != size:
        raise DataError(f"{path}: key '{key}' must hold {size} numbers, got {value!r}")
    return value.reshape(shape)


def load_velodyne_points(path: PathLike) -> np.ndarray:
    """Reads a KITTI velodyne scan as stored on disk.

    Returns:
        (N, 4) float32: x forward, y left, z up (metres, LiDAR frame) and reflectance.

    Raises:
        DataError: the file is missing or empty, or its size is not a whole number of points.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: velodyne scan not found")
    size = path.stat().st_size
    if size == 0:
        raise DataError(
            f"{path}: empty velodyne scan (0 bytes); the download or extraction was cut off: "
            "restore it from the KITTI archive"
        )
    if size % 16:
        raise DataError(
            f"{path}: {size} bytes is not a multiple of 16 (four float32 per point); "
            "the file is truncated or not a KITTI velodyne scan"
        )
    # KITTI scans are little-endian whatever the machine reading them.
    return np.fromfile(path, dtype="<f4").astype(np.float32, copy=False).reshape(-1, 4)


def generate_depth_map(
    calib_dir: PathLike,
    velo_path: PathLike,
    cam: int = 2,
    vel_depth: bool = False,
    duplicates: str = "reference",
) -> np.ndarray:
    """Projects a velodyne scan into a rectified camera as a sparse depth map (Monodepth2's).

    Args:
        calib_dir: the date folder holding calib_cam_to_cam.txt and calib_velo_to_cam.txt.
        velo_path: the scan (.bin).
        cam: rectified camera index (2 = left colour, 3 = right colour).
        vel_depth: store the LiDAR x (distance ahead of the scanner) instead of the camera z; the
            Eigen ground truth uses True.
        duplicates: how points landing on one pixel merge (into their minimum depth).
            "reference" indexes pixels as the reference code does, v*(w-1)+u-1, which also merges
            the last pixel of a row with the first of the next: bit-identical to the published
            ground truth. "exact" merges points on the same pixel only.

    Returns:
        (H, W) float64 depth in metres, 0 where no point lands; (H, W) is S_rect_02.

    Raises:
        DataError: a calibration file or one of its keys, or the scan, is missing or malformed.
        ConfigError: ``duplicates`` is not a known mode.
    """
    if duplicates not in DUPLICATE_MODES:
        raise ConfigError(f"duplicates must be one of {DUPLICATE_MODES}, got {duplicates!r}")
    projection, shape = _velodyne_to_image(Path(calib_dir), cam)
    scan = load_velodyne_points(velo_path)
    scan = scan[scan[:, 0] >= 0]  # a point behind the scanner is behind the camera too
    homogeneous = np.concatenate([scan[:, :3], np.ones((len(scan), 1), np.float32)], axis=1)
    image = (projection @ homogeneous.T).T  # (N, 3): u*z, v*z, z
    # z = 0 gives inf or nan coordinates, which the bounds test below drops.
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.round(image[:, 0] / image[:, 2]) - 1
        v = np.round(image[:, 1] / image[:, 2]) - 1
    depth = scan[:, 0].astype(np.float64) if vel_depth else image[:, 2]
    height, width = shape
    keep = (u >= 0) & (v >= 0) & (u < width) & (v < height)
    return _scatter_depth(
        u[keep].astype(np.int64), v[keep].astype(np.int64), depth[keep], shape, duplicates
    )


def _velodyne_to_image(calib_dir: Path, cam: int) -> tuple[np.ndarray, tuple[int, int]]:
    """The (3, 4) projection of homogeneous LiDAR points into camera ``cam``, and (H, W)."""
    cam_path = calib_dir / "calib_cam_to_cam.txt"
    velo_path = calib_dir / "calib_velo_to_cam.txt"
    cam_calib = read_calib_file(cam_path)
    velo_calib = read_calib_file(velo_path)
    velo_to_cam = np.eye(4)
    velo_to_cam[:3, :3] = calib_matrix(velo_calib, "R", velo_path, (3, 3))
    velo_to_cam[:3, 3] = calib_matrix(velo_calib, "T", velo_path, (3,))
    rectify = np.eye(4)
    rectify[:3, :3] = calib_matrix(cam_calib, "R_rect_00", cam_path, (3, 3))
    rectified_to_image = calib_matrix(cam_calib, f"P_rect_0{cam}", cam_path, (3, 4))
    # S_rect_02 for every camera, as the reference does: KITTI's rectified images share one size.
    width, height = calib_matrix(cam_calib, "S_rect_02", cam_path, (2,)).astype(np.int32)
    return rectified_to_image @ rectify @ velo_to_cam, (int(height), int(width))


def _scatter_depth(
    u: np.ndarray, v: np.ndarray, depth: np.ndarray, shape: tuple[int, int], duplicates: str
) -> np.ndarray:
    """Vectorised form of the reference's per-point loop, with the same result bit for bit.

    The loop writes points in order (the last one on a pixel wins), then, for every linear index
    shared by several points, gives the pixel of the first such point their minimum depth.
    """
    width = shape[1]
    out = np.zeros(shape)
    pixel = v * width + u
    # The first occurrence in reversed order is each pixel's last point.
    _, first_reversed = np.unique(pixel[::-1], return_index=True)
    last = len(pixel) - 1 - first_reversed
    out.flat[pixel[last]] = depth[last]
    linear = v * (width - 1) + u - 1 if duplicates == "reference" else pixel
    _, first, group, counts = np.unique(
        linear, return_index=True, return_inverse=True, return_counts=True
    )
    minimum = np.full(len(first), np.inf)
    np.minimum.at(minimum, group, depth)
    merged = counts > 1
    out.flat[pixel[first[merged]]] = minimum[merged]
    out[out < 0] = 0
    return out
