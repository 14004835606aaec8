"""Ground truth exported to .npz and read back."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hybriddepth.data.io import write_uint16_png
from hybriddepth.data.kitti import (
    export_ground_truth,
    generate_depth_map,
    load_ground_truth,
    load_ground_truth_lines,
)
from hybriddepth.errors import DataError
from support.kitti_files import (
    CALIB_H,
    CALIB_W,
    DATE,
    DRIVE,
    write_split,
)


def test_export_lidar_ground_truth_round_trip(raw_root: Path, tmp_path: Path) -> None:
    split = write_split(tmp_path / "split.txt", [f"{DRIVE} 1 l", f"{DRIVE} 0000000002 r"])
    out = export_ground_truth(raw_root, split, tmp_path / "gt" / "gt.npz", progress=False)
    assert out == tmp_path / "gt" / "gt.npz"
    assert [p.name for p in out.parent.iterdir()] == ["gt.npz"]  # no temporary file left
    maps = load_ground_truth(out)
    for depth, (frame, cam) in zip(maps, [(1, 2), (2, 3)], strict=True):
        scan = raw_root / DRIVE / "velodyne_points" / "data" / f"{frame:010d}.bin"
        expected = generate_depth_map(raw_root / DATE, scan, cam, vel_depth=True)
        assert depth.dtype == np.float32
        np.testing.assert_array_equal(depth, expected.astype(np.float32))
    assert maps[0][14, 29] == 11.0  # LiDAR x of frame 1's point straight ahead
    assert load_ground_truth_lines(out) == [f"{DRIVE} 1 l", f"{DRIVE} 2 r"]
    with np.load(out, allow_pickle=False) as npz:
        assert npz["lines"].dtype.kind == "U"
        assert str(npz["source"]) == "lidar" and str(npz["duplicates"]) == "reference"


def test_export_annotated_ground_truth_round_trip(raw_root: Path, tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    stored = {}
    for frame in (1, 3):
        stored[frame] = rng.integers(0, 20000, (CALIB_H, CALIB_W)).astype(np.uint16)
        path = raw_root / DRIVE / "proj_depth" / "groundtruth" / "image_02" / f"{frame:010d}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_uint16_png(path, stored[frame])
    split = write_split(tmp_path / "split.txt", [f"{DRIVE} 3 l", f"{DRIVE} 1 l"])
    out = export_ground_truth(
        raw_root, split, tmp_path / "gt.npz", source="annotated", progress=False
    )
    maps = load_ground_truth(out)
    for depth, frame in zip(maps, (3, 1), strict=True):
        assert depth.dtype == np.float32
        np.testing.assert_array_equal(depth, stored[frame].astype(np.float32) / 256)
    with np.load(out, allow_pickle=False) as npz:
        assert str(npz["source"]) == "annotated"


def test_export_reports_missing_inputs_before_writing(raw_root: Path, tmp_path: Path) -> None:
    (raw_root / DRIVE / "velodyne_points" / "data" / "0000000002.bin").unlink()
    split = write_split(tmp_path / "split.txt", [f"{DRIVE} 1 l", f"{DRIVE} 2 l"])
    with pytest.raises(DataError, match=r"split\.txt:2: .*0000000002\.bin"):
        export_ground_truth(raw_root, split, tmp_path / "gt.npz", progress=False)
    with pytest.raises(DataError, match=r"proj_depth/groundtruth/image_02/0000000001\.png"):
        export_ground_truth(
            raw_root, split, tmp_path / "gt.npz", source="annotated", progress=False
        )
    assert not (tmp_path / "gt.npz").exists()


def test_export_rejects_odometry_lines(raw_root: Path, tmp_path: Path) -> None:
    split = write_split(tmp_path / "split.txt", ["9 0 l"])
    with pytest.raises(DataError, match=r"split\.txt:1: .*odometry.*no LiDAR ground truth"):
        export_ground_truth(raw_root, split, tmp_path / "gt.npz", progress=False)


def test_load_ground_truth_rejects_other_files(tmp_path: Path) -> None:
    np.savez(tmp_path / "bad.npz", data=np.zeros(3))
    with pytest.raises(
        DataError, match=r"bad\.npz: .*key 'lines' is missing.*hybrid-depth export-gt"
    ):
        load_ground_truth(tmp_path / "bad.npz")
    np.savez(tmp_path / "pickled.npz", lines=np.array([f"{DRIVE} 1 l"], dtype=object))
    with pytest.raises(DataError, match=r"pickled\.npz: key 'lines' cannot be read safely"):
        load_ground_truth(tmp_path / "pickled.npz")
    (tmp_path / "text.npz").write_text("not an archive")
    with pytest.raises(DataError, match=r"text\.npz: not a ground-truth export"):
        load_ground_truth(tmp_path / "text.npz")
