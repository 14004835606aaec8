"""Split lists (the shipped ones and bad lines) and odometry poses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hybriddepth.data.kitti import (
    SplitEntry,
    list_standard_splits,
    read_poses_file,
    read_split_file,
    standard_split_path,
)
from hybriddepth.errors import DataError
from support.kitti_files import (
    DRIVE,
    write_split,
)


def test_shipped_eigen_test_split() -> None:
    path = standard_split_path("eigen", "test")
    assert path.name == "test_files.txt" and path.parent.name == "eigen"
    entries = read_split_file(path)
    assert len(entries) == 697
    assert entries[0] == SplitEntry("2011_09_26/2011_09_26_drive_0002_sync", 69, "l")
    assert entries[0].location == f"{path}:1"


def test_shipped_eigen_zhou_train_split() -> None:
    entries = read_split_file(standard_split_path("eigen_zhou", "train"))
    assert len(entries) == 39810
    assert {entry.side for entry in entries} == {"l", "r"}


def test_list_standard_splits() -> None:
    splits = list_standard_splits()
    assert splits["eigen"] == ["test"]
    assert splits["odom"] == ["test_09", "test_10", "train", "val"]
    assert standard_split_path("odom", "test_09").name == "test_files_09.txt"
    with pytest.raises(DataError, match="eigen_zhou"):
        standard_split_path("eigne", "test")
    with pytest.raises(DataError, match="available: test"):
        standard_split_path("eigen", "train")


def test_read_split_file_skips_blank_lines(tmp_path: Path) -> None:
    split = write_split(tmp_path / "split.txt", [f"{DRIVE} 3 l", "", f"  {DRIVE}\t4 r  "])
    entries = read_split_file(split)
    assert entries == [SplitEntry(DRIVE, 3, "l"), SplitEntry(DRIVE, 4, "r")]
    assert entries[1].location == f"{split}:3"


@pytest.mark.parametrize(
    ("line", "message"),
    [
        (f"{DRIVE} 3", "expected 'folder frame side', got 2 fields"),
        (f"{DRIVE} 3 l extra", "expected 'folder frame side', got 4 fields"),
        (f"{DRIVE} three l", "frame 'three' is not a non-negative integer"),
        (f"{DRIVE} 3 left", "side 'left' must be 'l' or 'r'"),
    ],
)
def test_read_split_file_rejects_bad_lines(tmp_path: Path, line: str, message: str) -> None:
    split = write_split(tmp_path / "split.txt", [f"{DRIVE} 1 l", line])
    with pytest.raises(DataError, match=rf"split\.txt:2: '{line}': {message}"):
        read_split_file(split)


def test_read_poses_file(tmp_path: Path) -> None:
    path = tmp_path / "09.txt"
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0.5 0 1 0 0 0 0 1 2.5\n")
    poses = read_poses_file(path)
    assert poses.shape == (2, 4, 4) and poses.dtype == np.float64
    np.testing.assert_array_equal(poses[1, :, 3], [0.5, 0, 2.5, 1])
    np.testing.assert_array_equal(poses[:, 3], [[0, 0, 0, 1], [0, 0, 0, 1]])


def test_read_poses_file_rejects_wrong_count(tmp_path: Path) -> None:
    path = tmp_path / "09.txt"
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(DataError, match=r"09\.txt:2: expected 12 numbers"):
        read_poses_file(path)
