"""KITTI split lists (``folder frame side`` lines), the packaged standard splits, odometry poses
and where the raw layout keeps each frame's files."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from hybriddepth.data.io import read_text
from hybriddepth.errors import DataError

PathLike = str | os.PathLike[str]
PathLike = str | os.PathLike[str]

CAMERA = {"l": 2, "r": 3}
# --- split lists and poses ----------------------------------------------------------------------


@dataclass(frozen=True)
class SplitEntry:
    """One split-file line: a frame of a raw drive or odometry sequence, seen by one camera.

    Attributes:
        folder: ``<date>/<date>_drive_<n>_sync`` (raw) or the sequence number (odometry).
        frame: frame index within the drive or sequence.
        side: ``"l"`` (left colour camera) or ``"r"`` (right).
        source: the split file it was read from, "" when built in code; ignored by ``==``.
        line: its 1-based line number in ``source``; ignored by ``==``.
    """

    folder: str
    frame: int
    side: str
    source: str = field(default="", compare=False, repr=False)
    line: int = field(default=0, compare=False, repr=False)

    def __str__(self) -> str:
        return f"{self.folder} {self.frame} {self.side}"

    @property
    def location(self) -> str:
        """``file:line`` for messages."""
        return f"{self.source}:{self.line}" if self.source else "split entry"


def resolve_split(spec: PathLike) -> Path:
    """A split file from its path, or a packaged split by its name ``name/which``
    (``eigen/test``, ``eigen_zhou/train``: ``standard_split_path``), so the same names work from
    a wheel install as in the repository."""
    path = Path(spec)
    if path.is_file():
        return path
    name, slash, which = str(spec).partition("/")
    if slash and not path.suffix and "/" not in which and name in _standard_split_files():
        return standard_split_path(name, which)
    raise DataError(
        f"{spec}: split file not found, and not a packaged split such as 'eigen/test' or "
        f"'eigen_zhou/train' (packaged: {', '.join(sorted(_standard_split_files()))})"
    )


def read_split_file(path: PathLike) -> list[SplitEntry]:
    """Reads a split file of ``folder frame side`` lines (whitespace separated; blanks skipped);
    ``path`` may also name a packaged split (``resolve_split``).

    Raises:
        DataError: the file is missing, or a line is malformed (named as file:line, with its text).
    """
    path = resolve_split(path)
    entries = []
    for number, line in enumerate(read_text(path, "split file").splitlines(), start=1):
        fields = line.split()
        if fields:
            entries.append(_parse_split_line(fields, path, number, line))
    return entries


def _parse_split_line(fields: list[str], path: Path, number: int, line: str) -> SplitEntry:
    where = f"{path}:{number}: {line.strip()!r}"
    if len(fields) != 3:
        raise DataError(f"{where}: expected 'folder frame side', got {len(fields)} fields")
    folder, frame, side = fields
    if not (frame.isascii() and frame.isdigit()):
        raise DataError(f"{where}: frame {frame!r} is not a non-negative integer")
    if side not in CAMERA:
        raise DataError(f"{where}: side {side!r} must be 'l' or 'r'")
    return SplitEntry(folder, int(frame), side, str(path), number)


def list_standard_splits() -> dict[str, list[str]]:
    """The split lists shipped with the package, e.g. ``{"eigen": ["test"], "odom": [...]}``."""
    return {name: sorted(parts) for name, parts in sorted(_standard_split_files().items())}


def standard_split_path(name: str, which: str) -> Path:
    """Path of a shipped split list, e.g. ``("eigen", "test")`` -> ``.../eigen/test_files.txt``.

    ``which`` is the file name without ``_files`` and ``.txt``: ``train``, ``val``, ``test``,
    ``test_09``...

    Raises:
        DataError: unknown name or part (the message lists the available ones).
    """
    splits = _standard_split_files()
    if name not in splits:
        raise DataError(f"unknown standard split {name!r}; available: {', '.join(sorted(splits))}")
    if which not in splits[name]:
        available = ", ".join(sorted(splits[name]))
        raise DataError(f"standard split {name!r} has no {which!r} list; available: {available}")
    return splits[name][which]


def _standard_split_files() -> dict[str, dict[str, Path]]:
    # The package is installed as plain files (never zipped), so the resource is a real folder.
    root = Path(resources.files("hybriddepth.data").joinpath("splits"))
    return {
        folder.name: {
            file.name.removesuffix(".txt").replace("_files", ""): file
            for file in folder.glob("*.txt")
        }
        for folder in root.iterdir()
        if folder.is_dir()
    }


def read_poses_file(path: PathLike) -> np.ndarray:
    """Reads a KITTI odometry poses file (``poses/%02d.txt``, 12 numbers per line).

    Returns:
        (N, 4, 4) float64 camera-to-world transforms (camera of frame i into the frame of frame 0;
        translation in metres), from each line's 3x4 row-major matrix.

    Raises:
        DataError: the file is missing, or a line does not hold 12 numbers (named as file:line).
    """
    path = Path(path)
    rows = []
    for number, line in enumerate(read_text(path, "poses file").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values = [float(token) for token in line.split()]
        except ValueError:
            values = []
        if len(values) != 12:
            raise DataError(
                f"{path}:{number}: expected 12 numbers (a 3x4 row-major pose), got {line.strip()!r}"
            )
        rows.append(values)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = np.array(rows, dtype=np.float64).reshape(-1, 3, 4)
    return poses


# --- raw layout ---------------------------------------------------------------------------------


def raw_date(entry: SplitEntry) -> str:
    """The date folder of a raw split line (where its calibration lives)."""
    date, slash, _ = entry.folder.partition("/")
    if not slash:
        raise DataError(
            f"{entry.location}: '{entry}': folder {entry.folder!r} is not "
            "'<date>/<date>_drive_<n>_sync'; odometry sequences load with KittiOdomDataset "
            "and have no LiDAR ground truth"
        )
    return date


def raw_drive_dir(root: Path, entry: SplitEntry) -> Path:
    raw_date(entry)  # rejects odometry lines with a clear message
    return root / entry.folder


def raw_velodyne_path(root: Path, entry: SplitEntry) -> Path:
    """The velodyne scan of a raw split line."""
    return raw_drive_dir(root, entry) / "velodyne_points" / "data" / f"{entry.frame:010d}.bin"


def raw_annotated_path(root: Path, entry: SplitEntry) -> Path:
    """The proj_depth/groundtruth PNG (depth * 256) of a raw split line's camera."""
    camera = f"image_0{CAMERA[entry.side]}"
    drive = raw_drive_dir(root, entry)
    return drive / "proj_depth" / "groundtruth" / camera / f"{entry.frame:010d}.png"
