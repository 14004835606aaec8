"""KITTI calibration files, velodyne scans and the depth maps projected from them."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from hybriddepth.data.kitti import (
    generate_depth_map,
    load_velodyne_points,
    read_calib_file,
)
from hybriddepth.errors import DataError
from support.kitti_files import (
    CALIB_H,
    CALIB_W,
    REAL_CALIB,
    write_calib,
    write_scan,
)


def test_read_calib_file_on_real_files() -> None:
    cam = read_calib_file(REAL_CALIB / "calib_cam_to_cam.txt")
    velo = read_calib_file(REAL_CALIB / "calib_velo_to_cam.txt")
    assert cam["P_rect_02"].shape == (12,) and cam["P_rect_02"].dtype == np.float64
    assert cam["P_rect_02"][0] == pytest.approx(721.5377)
    np.testing.assert_array_equal(cam["S_rect_02"], [1242, 375])
    assert cam["calib_time"] == "09-Jan-2012 13:57:47"
    assert velo["R"].shape == (9,) and velo["T"].shape == (3,)


def test_read_calib_file_errors(tmp_path: Path) -> None:
    with pytest.raises(DataError, match=r"nowhere\.txt: calibration file not found"):
        read_calib_file(tmp_path / "nowhere.txt")
    bad = tmp_path / "calib_cam_to_cam.txt"
    bad.write_text("calib_time: 09-Jan-2012 13:57:47\n\nS_rect_02 1242 375\n")
    with pytest.raises(DataError, match=r"calib_cam_to_cam\.txt:3: expected 'key: values'"):
        read_calib_file(bad)


def test_load_velodyne_points_round_trip(tmp_path: Path) -> None:
    points = np.random.default_rng(1).normal(size=(7, 4)).astype(np.float32)
    points.tofile(tmp_path / "scan.bin")
    loaded = load_velodyne_points(tmp_path / "scan.bin")
    assert loaded.dtype == np.float32
    np.testing.assert_array_equal(loaded, points)  # reflectance kept, as on disk


def test_load_velodyne_points_rejects_partial_points(tmp_path: Path) -> None:
    path = tmp_path / "0000000000.bin"
    path.write_bytes(b"\0" * 20)
    with pytest.raises(DataError, match=r"0000000000\.bin: 20 bytes.*not a KITTI velodyne scan"):
        load_velodyne_points(path)


# --- generate_depth_map -------------------------------------------------------------------------


def reference_depth_map(
    calib_dir: Path, velo_path: Path, cam: int, vel_depth: bool, duplicates: str
) -> np.ndarray:
    """The reference algorithm, spelled out with a Python loop over points."""
    cam_calib = read_calib_file(calib_dir / "calib_cam_to_cam.txt")
    velo_calib = read_calib_file(calib_dir / "calib_velo_to_cam.txt")
    velo_to_cam = np.vstack(
        [np.hstack([velo_calib["R"].reshape(3, 3), velo_calib["T"][:, None]]), [0, 0, 0, 1.0]]
    )
    rectify = np.eye(4)
    rectify[:3, :3] = cam_calib["R_rect_00"].reshape(3, 3)
    projection = np.dot(np.dot(cam_calib[f"P_rect_0{cam}"].reshape(3, 4), rectify), velo_to_cam)
    height, width = cam_calib["S_rect_02"][::-1].astype(np.int32)

    scan = np.fromfile(velo_path, dtype=np.float32).reshape(-1, 4)
    scan = scan[scan[:, 0] >= 0].copy()
    scan[:, 3] = 1.0
    image = np.dot(projection, scan.T).T
    with np.errstate(divide="ignore", invalid="ignore"):
        image[:, :2] = image[:, :2] / image[:, 2:3]
    if vel_depth:
        image[:, 2] = scan[:, 0]

    kept = []
    for x, y, depth in image:
        u, v = np.round(x) - 1, np.round(y) - 1
        if 0 <= u < width and 0 <= v < height:
            kept.append((int(u), int(v), depth))
    depth_map = np.zeros((height, width))
    for u, v, depth in kept:
        depth_map[v, u] = depth
    members = defaultdict(list)
    for number, (u, v, _) in enumerate(kept):
        linear = v * (width - 1) + u - 1 if duplicates == "reference" else v * width + u
        members[linear].append(number)
    for group in members.values():
        if len(group) > 1:
            u, v, _ = kept[group[0]]
            depth_map[v, u] = min(kept[number][2] for number in group)
    depth_map[depth_map < 0] = 0
    return depth_map


def colliding_scan(calib_dir: Path, rng: np.random.Generator) -> np.ndarray:
    """(N, 4) float32 points crowding a few pixels (row ends included), plus random ones."""
    cam_calib = read_calib_file(calib_dir / "calib_cam_to_cam.txt")
    velo_calib = read_calib_file(calib_dir / "calib_velo_to_cam.txt")
    velo_to_cam = np.eye(4)
    velo_to_cam[:3, :3] = velo_calib["R"].reshape(3, 3)
    velo_to_cam[:3, 3] = velo_calib["T"]
    rectify = np.eye(4)
    rectify[:3, :3] = cam_calib["R_rect_00"].reshape(3, 3)
    projection = cam_calib["P_rect_02"].reshape(3, 4) @ rectify @ velo_to_cam
    width, height = cam_calib["S_rect_02"].astype(int)
    # The last pixel of a row and the first of the next share the reference's linear index.
    targets = np.array([(width - 1, 10), (0, 11), (5, 5), (6, 5), (width - 1, height - 2), (0, 0)])
    count = 3000
    pixels = targets[rng.integers(len(targets), size=count)] + 1  # the map stores round(uv) - 1
    uv = pixels + rng.uniform(-0.45, 0.45, size=(count, 2))
    z = rng.uniform(2.0, 60.0, size=count)
    camera = np.stack([uv[:, 0] * z, uv[:, 1] * z, z], axis=1) - projection[:, 3]
    crowded = np.linalg.solve(projection[:, :3], camera.T).T
    scattered = rng.uniform([-5, -30, -3], [80, 30, 3], size=(1000, 3))  # behind, outside, inside
    xyz = np.concatenate([crowded, scattered])[rng.permutation(count + 1000)]
    return np.concatenate([xyz, rng.uniform(size=(len(xyz), 1))], axis=1).astype(np.float32)


@pytest.mark.parametrize("vel_depth", [False, True])
def test_generate_depth_map_matches_loop_reference(tmp_path: Path, vel_depth: bool) -> None:
    scan_path = tmp_path / "scan.bin"
    colliding_scan(REAL_CALIB, np.random.default_rng(7)).tofile(scan_path)
    maps = {}
    for mode in ("reference", "exact"):
        maps[mode] = generate_depth_map(REAL_CALIB, scan_path, 2, vel_depth, mode)
        expected = reference_depth_map(REAL_CALIB, scan_path, 2, vel_depth, mode)
        assert maps[mode].dtype == np.float64 and maps[mode].shape == (375, 1242)
        np.testing.assert_array_equal(maps[mode], expected)
    assert not np.array_equal(maps["reference"], maps["exact"])  # row ends merged only by one


def test_generate_depth_map_hand_built_scan(tmp_path: Path) -> None:
    write_calib(tmp_path)
    behind = (-5.0, 0.0, 0.0)  # would land on the principal point with depth -5.5 if kept
    outside = (10.0, -20.0, 0.0)  # 80 px right of the principal point: off the 64 px image
    write_scan(tmp_path / "scan.bin", [(10.0, 0.0, 0.0), (8.5, 1.0, 0.5), behind, outside])

    depth = generate_depth_map(tmp_path, tmp_path / "scan.bin")
    assert depth.shape == (CALIB_H, CALIB_W)
    # Straight ahead: the principal point (30.2, 15.4) rounds to (30, 15), minus one.
    assert depth[14, 29] == pytest.approx(9.5)  # camera z: 0.5 m less than the LiDAR x
    # (-1, -0.5, 8) in camera axes: u = 40 * -1/8 + 30.2 = 25.2, v = 40 * -0.5/8 + 15.4 = 12.9.
    assert depth[12, 24] == pytest.approx(8.0)
    assert np.count_nonzero(depth) == 2

    lidar_depth = generate_depth_map(tmp_path, tmp_path / "scan.bin", vel_depth=True)
    assert lidar_depth[14, 29] == 10.0 and lidar_depth[12, 24] == 8.5


def test_generate_depth_map_keeps_the_nearest_of_duplicates(tmp_path: Path) -> None:
    write_calib(tmp_path)
    write_scan(tmp_path / "scan.bin", [(12.0, 0.0, 0.0), (10.0, 0.0, 0.0), (11.0, 0.0, 0.0)])
    for mode in ("reference", "exact"):
        depth = generate_depth_map(tmp_path, tmp_path / "scan.bin", vel_depth=True, duplicates=mode)
        assert depth[14, 29] == 10.0


@pytest.mark.parametrize(
    ("key", "file"),
    [
        ("R", "calib_velo_to_cam"),
        ("T", "calib_velo_to_cam"),
        ("P_rect_02", "calib_cam_to_cam"),
        ("R_rect_00", "calib_cam_to_cam"),
        ("S_rect_02", "calib_cam_to_cam"),
    ],
)
def test_generate_depth_map_missing_calib_key(tmp_path: Path, key: str, file: str) -> None:
    write_calib(tmp_path, drop=[key])
    write_scan(tmp_path / "scan.bin", [(10.0, 0.0, 0.0)])
    with pytest.raises(DataError, match=rf"{file}\.txt: missing key '{key}'"):
        generate_depth_map(tmp_path, tmp_path / "scan.bin")
