"""KITTI raw and odometry: calibration, LiDAR ground truth, split lists and training datasets.

Layouts, as the KITTI archives unpack::

    raw       <root>/<date>/calib_cam_to_cam.txt, <root>/<date>/calib_velo_to_cam.txt
              <root>/<date>/<date>_drive_<n>_sync/image_02|03/data/%010d.png|jpg
              <root>/<date>/<date>_drive_<n>_sync/velodyne_points/data/%010d.bin
              <root>/<date>/<date>_drive_<n>_sync/proj_depth/groundtruth/image_02|03/%010d.png
    odometry  <root>/sequences/%02d/image_2|3/%06d.png|jpg, <root>/sequences/%02d/calib.txt
              <root>/poses/%02d.txt

A split file names one frame per line as ``folder frame side``: ``folder`` is
``<date>/<date>_drive_<n>_sync`` (raw) or the sequence number (odometry); side ``l`` is the left
colour camera (image_02 / image_2), ``r`` the right one (image_03 / image_3).
"""

from __future__ import annotations

import abc
import itertools
import os
import random
import tempfile
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, NamedTuple, NoReturn

import numpy as np
import torch
import torchvision.transforms.functional as TF
from PIL import Image
from torch.utils.data import Dataset
from tqdm import tqdm

from hybriddepth.data.io import read_rgb, read_uint16_png
from hybriddepth.data.transforms import ColourJitter
from hybriddepth.errors import ConfigError, DataError

__all__ = [
    "DEFAULT_INTRINSICS",
    "STEREO_BASELINE",
    "KittiOdomDataset",
    "KittiRawDataset",
    "SplitEntry",
    "export_ground_truth",
    "generate_depth_map",
    "list_standard_splits",
    "load_ground_truth",
    "load_ground_truth_lines",
    "load_velodyne_points",
    "raw_annotated_path",
    "raw_date",
    "raw_velodyne_path",
    "read_calib_file",
    "read_poses_file",
    "read_split_file",
    "standard_split_path",
]

PathLike = str | os.PathLike[str]

DEFAULT_INTRINSICS = np.array([[0.58, 0.0, 0.5], [0.0, 1.92, 0.5], [0.0, 0.0, 1.0]])
"""KITTI's normalised camera matrix (row 0 divided by the image width, row 1 by the height)."""
DEFAULT_INTRINSICS.setflags(write=False)  # shared by every sample that falls back to it

STEREO_BASELINE = 0.1
"""Monodepth2's stereo translation, in network units (KITTI's real baseline is 0.54 m)."""

_CAMERA = {"l": 2, "r": 3}
_OTHER_SIDE = {"l": "r", "r": "l"}
_IMAGE_EXTENSIONS = (".png", ".jpg")  # png first: if a frame exists in both, the lossless one wins
_DUPLICATE_MODES = ("reference", "exact")
_GROUND_TRUTH_SOURCES = ("lidar", "annotated")
_MAX_REPORTED = 20
_EXPORT_HINT = (
    "create it with `hybrid-depth export-gt --data-path ROOT --split-file FILE --out gt.npz`"
)


# --- calibration and LiDAR ----------------------------------------------------------------------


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
    for number, line in enumerate(_read_text(path, "calibration file").splitlines(), start=1):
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


def _calib_matrix(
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
        DataError: the file is missing or its size is not a whole number of points.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: velodyne scan not found")
    size = path.stat().st_size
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
    if duplicates not in _DUPLICATE_MODES:
        raise ConfigError(f"duplicates must be one of {_DUPLICATE_MODES}, got {duplicates!r}")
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
    velo_to_cam[:3, :3] = _calib_matrix(velo_calib, "R", velo_path, (3, 3))
    velo_to_cam[:3, 3] = _calib_matrix(velo_calib, "T", velo_path, (3,))
    rectify = np.eye(4)
    rectify[:3, :3] = _calib_matrix(cam_calib, "R_rect_00", cam_path, (3, 3))
    rectified_to_image = _calib_matrix(cam_calib, f"P_rect_0{cam}", cam_path, (3, 4))
    # S_rect_02 for every camera, as the reference does: KITTI's rectified images share one size.
    width, height = _calib_matrix(cam_calib, "S_rect_02", cam_path, (2,)).astype(np.int32)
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


def read_split_file(path: PathLike) -> list[SplitEntry]:
    """Reads a split file of ``folder frame side`` lines (whitespace separated; blanks skipped).

    Raises:
        DataError: the file is missing, or a line is malformed (named as file:line, with its text).
    """
    path = Path(path)
    entries = []
    for number, line in enumerate(_read_text(path, "split file").splitlines(), start=1):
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
    if side not in _CAMERA:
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
    for number, line in enumerate(_read_text(path, "poses file").splitlines(), start=1):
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


def _read_text(path: Path, what: str) -> str:
    if not path.is_file():
        raise DataError(f"{path}: {what} not found")
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise DataError(f"{path}: cannot read {what} ({err})") from err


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


def _raw_drive_dir(root: Path, entry: SplitEntry) -> Path:
    raw_date(entry)  # rejects odometry lines with a clear message
    return root / entry.folder


def raw_velodyne_path(root: Path, entry: SplitEntry) -> Path:
    """The velodyne scan of a raw split line."""
    return _raw_drive_dir(root, entry) / "velodyne_points" / "data" / f"{entry.frame:010d}.bin"


def raw_annotated_path(root: Path, entry: SplitEntry) -> Path:
    """The proj_depth/groundtruth PNG (depth * 256) of a raw split line's camera."""
    camera = f"image_0{_CAMERA[entry.side]}"
    drive = _raw_drive_dir(root, entry)
    return drive / "proj_depth" / "groundtruth" / camera / f"{entry.frame:010d}.png"


def _normalise(pixel_k: np.ndarray, width: float, height: float) -> np.ndarray:
    """A (3, 3) camera matrix in pixels divided by the image size (row 0 by w, row 1 by h)."""
    return pixel_k / np.array([[width], [height], [1.0]])


# --- datasets -----------------------------------------------------------------------------------


class _LidarSource(NamedTuple):
    calib_dir: Path
    scan: Path
    cam: int


class _Sample(NamedTuple):
    entry: SplitEntry
    images: tuple[str | None, ...]  # one per frame id, in order; None: an absent optional frame
    intrinsics: np.ndarray  # normalised (3, 3), one array shared per calibration group and side
    lidar: _LidarSource | None  # None unless depth is loaded


class _DirectoryIndex:
    """File names per folder, each folder listed once (one scandir per drive, not a stat a frame)."""

    def __init__(self) -> None:
        self._names: dict[Path, frozenset[str]] = {}

    def find(self, folder: Path, stem: str, extensions: Sequence[str]) -> Path | None:
        """The first ``folder/stem+extension`` that exists, or None."""
        if folder not in self._names:
            try:
                with os.scandir(folder) as listing:
                    self._names[folder] = frozenset(item.name for item in listing)
            except (FileNotFoundError, NotADirectoryError):
                self._names[folder] = frozenset()
        names = self._names[folder]
        return next((folder / (stem + ext) for ext in extensions if stem + ext in names), None)


def _stereo_transform(side: str, flipped: bool) -> torch.Tensor:
    """(4, 4) float32 pose of the stereo partner camera relative to the sample's camera.

    The translation is Monodepth2's fixed 0.1 rather than KITTI's 0.54 m baseline, so a
    stereo-trained network predicts depth in units of 0.54 / 0.1 = 5.4 m: that is the x5.4 factor
    the literature applies to stereo models at evaluation. Flipping swaps left and right.
    """
    transform = torch.eye(4)
    side_sign = -1.0 if side == "l" else 1.0
    baseline_sign = -1.0 if flipped else 1.0
    transform[0, 3] = side_sign * baseline_sign * STEREO_BASELINE
    return transform


def _frame_and_side(entry: SplitEntry, frame_id: int | str) -> tuple[int, str]:
    """Frame index and side that ``frame_id`` (a temporal offset, or "s" for stereo) names."""
    if frame_id == "s":
        return entry.frame, _OTHER_SIDE[entry.side]
    return entry.frame + frame_id, entry.side


def _resize_nearest(array: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resize of an (h, w) array, sampling at pixel centres."""
    rows = ((np.arange(shape[0]) + 0.5) * array.shape[0] / shape[0]).astype(np.intp)
    cols = ((np.arange(shape[1]) + 0.5) * array.shape[1] / shape[1]).astype(np.intp)
    return array[rows[:, None], cols]


def pixel_intrinsics(normalised: np.ndarray, width: int, height: int) -> np.ndarray:
    """(4, 4) K in pixels of a ``width`` x ``height`` grid from a normalised (3, 3) K (rows 0
    and 1 scaled by the width and the height)."""
    k = np.eye(4)
    k[:3, :3] = normalised
    return k * np.array([[width], [height], [1.0], [1.0]])


def _check_frame_ids(frame_ids: Iterable[int | str]) -> tuple[int | str, ...]:
    frame_ids = tuple(frame_ids)
    valid = all(f == "s" or (isinstance(f, int) and not isinstance(f, bool)) for f in frame_ids)
    if not frame_ids or not valid or len(set(frame_ids)) != len(frame_ids):
        raise ConfigError(
            f"frame_ids must be distinct integer offsets or 's' (stereo), got {frame_ids!r}"
        )
    return frame_ids


def _check_sizes(height: int, width: int, num_scales: int) -> None:
    if num_scales < 1 or min(height, width) >> (num_scales - 1) < 1:
        raise ConfigError(
            f"height {height} and width {width} must keep at least a pixel over {num_scales} scales"
        )


def _check_probability(name: str, value: float) -> float:
    if not 0.0 <= value <= 1.0:
        raise ConfigError(f"{name} must lie in [0, 1], got {value}")
    return value


def _image_extensions(img_ext: str | None) -> tuple[str, ...]:
    """The extensions to look for: the one asked for, or all (png first) when None."""
    if img_ext is None:
        return _IMAGE_EXTENSIONS
    extension = "." + img_ext.lower().lstrip(".")
    if extension not in _IMAGE_EXTENSIONS:
        raise ConfigError(f"img_ext must be 'png', 'jpg' or None (detect), got {img_ext!r}")
    return (extension,)


def _as_entries(entries: Sequence[SplitEntry] | PathLike) -> list[SplitEntry]:
    if not isinstance(entries, (str, os.PathLike)):
        if not entries:
            raise ConfigError("entries is empty: give at least one SplitEntry or a split file")
        return list(entries)
    result = read_split_file(entries)
    if not result:
        raise DataError(f"{entries}: the split file has no lines")
    return result


def _raise_problems(problems: list[str], what: str, hint: str) -> NoReturn:
    """One DataError listing ``problems`` (the first ``_MAX_REPORTED``) under ``what``."""
    problems = list(dict.fromkeys(problems))  # e.g. a calibration file both cameras need
    shown = problems[:_MAX_REPORTED]
    count = f"{len(problems)}, first {len(shown)} shown" if problems[len(shown) :] else len(shown)
    raise DataError("\n  ".join([f"{what} ({count}):", *shown]) + "\n" + hint)


class _KittiDataset(Dataset, abc.ABC):
    """The sample contract shared by the KITTI raw and odometry datasets.

    Subclasses supply the file layout (image folders, frame names) and the calibration.
    Each sample is a dict:

    - ``"color"``: {scale s: (F, 3, H/2^s, W/2^s) float32 in [0, 1]}, F following ``frame_ids``.
    - ``"color_aug"``: the same, colour-jittered when training (one draw per sample, applied to
      every frame and scale); the same tensors as ``"color"`` otherwise.
    - ``"K"``, ``"inv_K"``: (num_scales, 4, 4) float32 intrinsics in pixels of each scale.
    - ``"stereo_T"``: (4, 4) float32, when ``"s"`` is in ``frame_ids`` (see ``STEREO_BASELINE``).
    - ``"depth_gt"``: (1, *depth_shape) float32 LiDAR depth in metres (0 = none), if requested.
    - ``"index"``: int; ``"flipped"``: bool.
    - ``"frame_present"``: (F,) bool, with ``optional_frames``: False where an optional frame is
      not on disk (its images are black, as the reference ManyDepth fills them).

    Args:
        data_path: dataset root.
        entries: split entries, or the path of a split file.
        height: network input height H in pixels (scale 0).
        width: network input width W in pixels.
        frame_ids: temporal offsets from the split frame, and "s" for the stereo partner.
        num_scales: number of image pyramid levels.
        is_train: enables the random flip and colour jitter.
        load_depth: add the projected LiDAR depth of the frame (raw only).
        flip_prob: probability of a horizontal flip when training.
        jitter_prob: probability of a colour jitter when training.
        img_ext: "png" or "jpg"; None detects per frame what is on disk (png first).
        depth_shape: (H, W) the LiDAR depth is resized to (nearest).
        optional_frames: frame ids that may be missing (a multi-frame net's previous frames at the
            start of a drive); they are not reported as problems.

    Raises:
        DataError: at construction, naming every split line whose files (frame, neighbours, stereo
            partner, LiDAR scan) are missing, and every missing calibration file.
        ConfigError: an invalid option.
    """

    def __init__(
        self,
        data_path: PathLike,
        entries: Sequence[SplitEntry] | PathLike,
        height: int,
        width: int,
        frame_ids: Sequence[int | str] = (0, -1, 1),
        num_scales: int = 4,
        is_train: bool = False,
        load_depth: bool = False,
        flip_prob: float = 0.5,
        jitter_prob: float = 0.5,
        img_ext: str | None = None,
        depth_shape: tuple[int, int] = (375, 1242),
        optional_frames: Sequence[int] = (),
    ) -> None:
        _check_sizes(height, width, num_scales)
        self.data_path = Path(data_path)
        self.height = height
        self.width = width
        self.frame_ids = _check_frame_ids(frame_ids)
        self.optional_frames = tuple(optional_frames)
        if self.optional_frames and (
            0 in self.optional_frames
            or 0 not in self.frame_ids
            or not set(self.optional_frames) <= set(self.frame_ids)
        ):
            raise ConfigError(
                f"optional_frames {self.optional_frames} must be among frame_ids "
                f"{self.frame_ids}, which must hold the target frame 0 (never optional)"
            )
        self.num_scales = num_scales
        self.is_train = is_train
        self.load_depth = load_depth
        self.flip_prob = _check_probability("flip_prob", flip_prob)
        self.jitter_prob = _check_probability("jitter_prob", jitter_prob)
        self.depth_shape = tuple(depth_shape)
        self._extensions = _image_extensions(img_ext)
        self._samples = self._resolve(_as_entries(entries))

    # Layout hooks.

    @abc.abstractmethod
    def _image_dir(self, entry: SplitEntry, side: str) -> Path:
        """Folder holding the images of ``entry``'s drive or sequence seen from ``side``."""

    @abc.abstractmethod
    def _frame_stem(self, frame: int) -> str:
        """File name of a frame without extension."""

    @abc.abstractmethod
    def _calib_group(self, entry: SplitEntry) -> str:
        """Key of the calibration ``entry`` shares with others (date folder, sequence)."""

    @abc.abstractmethod
    def _read_intrinsics(self, entry: SplitEntry, side: str) -> np.ndarray | None:
        """(3, 3) normalised camera matrix of ``side``, or None when the calibration lacks it."""

    @abc.abstractmethod
    def _lidar_source(self, entry: SplitEntry) -> _LidarSource:
        """Where the LiDAR scan of ``entry`` and its calibration are."""

    # Construction.

    def _resolve(self, entries: Sequence[SplitEntry]) -> list[_Sample]:
        """Finds every file the samples need, reporting all that are missing in one DataError."""
        index = _DirectoryIndex()
        intrinsics: dict[tuple[str, str], np.ndarray] = {}
        problems: list[str] = []
        samples = []
        for entry in entries:
            key = (self._calib_group(entry), entry.side)
            if key not in intrinsics:
                intrinsics[key], problem = self._intrinsics_or_problem(entry)
                if problem:
                    problems.append(problem)
            images, missing = self._find_images(entry, index)
            lidar = self._lidar_source(entry) if self.load_depth else None
            if lidar is not None:
                missing += self._missing_lidar(lidar, index)
            if missing:
                problems.append(f"{entry.location}: '{entry}' needs {', '.join(missing)}")
            samples.append(_Sample(entry, images, intrinsics[key], lidar))
        if problems:
            _raise_problems(
                problems,
                "Problems in the split",
                "Remove these lines from the split or use frame_ids that they satisfy (e.g. (0,) "
                "to evaluate); restore missing files from the KITTI archives.",
            )
        return samples

    def _intrinsics_or_problem(self, entry: SplitEntry) -> tuple[np.ndarray, str | None]:
        """The normalised K of ``entry``'s camera (the default if uncalibrated), or the problem."""
        try:
            intrinsics = self._read_intrinsics(entry, entry.side)
        except DataError as err:
            return DEFAULT_INTRINSICS, str(err)  # a placeholder: construction fails anyway
        return (DEFAULT_INTRINSICS if intrinsics is None else intrinsics), None

    def _find_images(
        self, entry: SplitEntry, index: _DirectoryIndex
    ) -> tuple[tuple[str, ...], list[str]]:
        images, missing = [], []
        for frame_id in self.frame_ids:
            frame, side = _frame_and_side(entry, frame_id)
            folder, stem = self._image_dir(entry, side), self._frame_stem(frame)
            path = index.find(folder, stem, self._extensions)
            if path is None and frame_id not in self.optional_frames:
                pattern = "|".join(self._extensions)
                missing.append(f"{folder / stem}{pattern} (frame {frame_id!r})")
            images.append(None if path is None else str(path))
        return tuple(images), missing

    @staticmethod
    def _missing_lidar(lidar: _LidarSource, index: _DirectoryIndex) -> list[str]:
        needed = [
            (lidar.scan, "LiDAR scan"),
            (lidar.calib_dir / "calib_velo_to_cam.txt", "calibration"),
        ]
        return [
            f"{path} ({what})"
            for path, what in needed
            if index.find(path.parent, path.stem, (path.suffix,)) is None
        ]

    # Samples.

    def __len__(self) -> int:
        return len(self._samples)

    def describe(self, index: int) -> str:
        """Sample ``index`` as its split line, for messages."""
        return str(self._samples[index].entry)

    def frames_present(self) -> np.ndarray:
        """(N, F) bool: which of each sample's frames are on disk (only optional ones may not be)."""
        return np.array([[path is not None for path in s.images] for s in self._samples], bool)

    def __getitem__(self, index: int) -> dict[str, Any]:
        sample = self._samples[index]
        flipped = self.is_train and random.random() < self.flip_prob
        jitter = self.is_train and random.random() < self.jitter_prob
        present = [path is not None for path in sample.images]
        loaded = [read_rgb(path) if path is not None else None for path in sample.images]
        size = loaded[self.frame_ids.index(0)].size  # the target is never optional
        images = [image if image is not None else Image.new("RGB", size) for image in loaded]
        if flipped:
            images = [image.transpose(Image.Transpose.FLIP_LEFT_RIGHT) for image in images]
        color = self._pyramid(images)
        if jitter:
            colour_jitter = ColourJitter.sample()
            color_aug = {scale: colour_jitter(batch) for scale, batch in color.items()}
        else:
            color_aug = dict(color)
        k, inv_k = self._scaled_intrinsics(sample.intrinsics, flipped)
        item: dict[str, Any] = {
            "color": color,
            "color_aug": color_aug,
            "K": k,
            "inv_K": inv_k,
            "index": index,
            "flipped": flipped,
        }
        if self.optional_frames:
            item["frame_present"] = torch.tensor(present)
        if "s" in self.frame_ids:
            item["stereo_T"] = _stereo_transform(sample.entry.side, flipped)
        if sample.lidar is not None:
            item["depth_gt"] = self._depth(sample.lidar, flipped)
        return item

    def _pyramid(self, images: list[Image.Image]) -> dict[int, torch.Tensor]:
        """{scale: (F, 3, H/2^s, W/2^s)}, each scale resized (antialiased) from the previous one."""
        pyramid = {}
        for scale in range(self.num_scales):
            size = (self.width // 2**scale, self.height // 2**scale)
            images = [image.resize(size, Image.Resampling.LANCZOS) for image in images]
            pyramid[scale] = torch.stack([TF.to_tensor(image) for image in images])
        return pyramid

    def _scaled_intrinsics(
        self, intrinsics: np.ndarray, flipped: bool
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(num_scales, 4, 4) K and its inverse, in pixels of each scale, from a normalised K."""
        normalised = np.array(intrinsics, dtype=np.float64)
        if flipped:
            normalised[0, 2] = 1.0 - normalised[0, 2]  # mirroring moves the principal point
        # Integer division, as Monodepth2 sizes its levels.
        sizes = [(self.width // 2**s, self.height // 2**s) for s in range(self.num_scales)]
        k = np.stack([pixel_intrinsics(normalised, w, h) for w, h in sizes])
        inv_k = np.linalg.inv(k)
        return torch.from_numpy(k.astype(np.float32)), torch.from_numpy(inv_k.astype(np.float32))

    def _depth(self, lidar: _LidarSource, flipped: bool) -> torch.Tensor:
        """(1, *depth_shape) float32 LiDAR depth in metres, flipped with the images."""
        depth = generate_depth_map(lidar.calib_dir, lidar.scan, lidar.cam)
        depth = _resize_nearest(depth, self.depth_shape)
        if flipped:
            depth = depth[:, ::-1]
        return torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32))[None]


class KittiRawDataset(_KittiDataset):
    """KITTI raw drives; split folders are ``<date>/<date>_drive_<n>_sync``.

    Intrinsics come from each date folder's calib_cam_to_cam.txt (P_rect_02 / P_rect_03 normalised
    by S_rect_02 / S_rect_03), or ``DEFAULT_INTRINSICS`` when those keys are absent. Arguments and
    sample contract: see ``_KittiDataset``.
    """

    def _image_dir(self, entry: SplitEntry, side: str) -> Path:
        return _raw_drive_dir(self.data_path, entry) / f"image_0{_CAMERA[side]}" / "data"

    def _frame_stem(self, frame: int) -> str:
        return f"{frame:010d}"

    def _calib_group(self, entry: SplitEntry) -> str:
        return raw_date(entry)

    def _read_intrinsics(self, entry: SplitEntry, side: str) -> np.ndarray | None:
        path = self.data_path / raw_date(entry) / "calib_cam_to_cam.txt"
        calib = read_calib_file(path)
        projection_key, size_key = f"P_rect_0{_CAMERA[side]}", f"S_rect_0{_CAMERA[side]}"
        if projection_key not in calib or size_key not in calib:
            return None
        projection = _calib_matrix(calib, projection_key, path, (3, 4))
        width, height = _calib_matrix(calib, size_key, path, (2,))
        return _normalise(projection[:, :3], width, height)

    def _lidar_source(self, entry: SplitEntry) -> _LidarSource:
        return _LidarSource(
            self.data_path / raw_date(entry),
            raw_velodyne_path(self.data_path, entry),
            _CAMERA[entry.side],
        )


class KittiOdomDataset(_KittiDataset):
    """KITTI odometry sequences; split folders are sequence numbers (``9 0 l``).

    Intrinsics come from ``sequences/%02d/calib.txt`` (P2 / P3, normalised by the size of the
    sequence's first image), or ``DEFAULT_INTRINSICS`` when the file or key is absent (the
    odometry colour archive ships without calib.txt). There is no LiDAR ground truth, so
    ``load_depth`` must stay False. Arguments and sample contract: see ``_KittiDataset``.
    """

    def _sequence_dir(self, entry: SplitEntry) -> Path:
        if not (entry.folder.isascii() and entry.folder.isdigit()):
            raise DataError(
                f"{entry.location}: '{entry}': folder {entry.folder!r} is not a sequence number; "
                "raw drives load with KittiRawDataset"
            )
        return self.data_path / "sequences" / f"{int(entry.folder):02d}"

    def _image_dir(self, entry: SplitEntry, side: str) -> Path:
        return self._sequence_dir(entry) / f"image_{_CAMERA[side]}"

    def _frame_stem(self, frame: int) -> str:
        return f"{frame:06d}"

    def _calib_group(self, entry: SplitEntry) -> str:
        return self._sequence_dir(entry).name

    def _read_intrinsics(self, entry: SplitEntry, side: str) -> np.ndarray | None:
        path = self._sequence_dir(entry) / "calib.txt"
        key = f"P{_CAMERA[side]}"
        calib = read_calib_file(path) if path.is_file() else {}
        if key not in calib:
            return None
        projection = _calib_matrix(calib, key, path, (3, 4))
        width, height = read_rgb(self._first_image(entry, side)).size
        return _normalise(projection[:, :3], width, height)

    def _first_image(self, entry: SplitEntry, side: str) -> Path:
        folder = self._image_dir(entry, side)
        names = sorted(os.listdir(folder)) if folder.is_dir() else []
        name = next((n for n in names if n.lower().endswith(_IMAGE_EXTENSIONS)), None)
        if name is None:
            raise DataError(f"{folder}: no images to read the sequence's image size from")
        return folder / name

    def _lidar_source(self, entry: SplitEntry) -> _LidarSource:
        raise DataError(
            f"{entry.location}: KITTI odometry has no LiDAR ground truth; use load_depth=False"
        )


# --- ground truth export ------------------------------------------------------------------------


def export_ground_truth(
    data_path: PathLike,
    split_file: PathLike,
    out_path: PathLike,
    source: str = "lidar",
    duplicates: str = "reference",
    progress: bool = True,
) -> Path:
    """Writes the evaluation ground truth of a KITTI raw split into one .npz file.

    ``"lidar"`` projects each frame's velodyne scan with ``vel_depth=True`` (the Eigen protocol);
    ``"annotated"`` reads KITTI's improved ground truth, proj_depth/groundtruth PNGs / 256 (the
    eigen_benchmark protocol). The file holds ``depth_00000``, ``depth_00001``, ... (one float32
    (H, W) map in metres per split line, 0 = no measurement), ``lines`` (the split lines as
    ``folder frame side``), ``source`` and ``duplicates`` ("n/a" for annotated); nothing is
    pickled. Maps are written one at a time (np.savez_compressed's format, streamed, so memory
    stays at one map) to a temporary file that replaces ``out_path`` only when complete.

    Args:
        data_path: KITTI raw root.
        split_file: split file of raw lines.
        out_path: the .npz to write; its folder is created.
        source: "lidar" or "annotated".
        duplicates: ``generate_depth_map``'s merge mode, for "lidar".
        progress: show a tqdm progress bar.

    Returns:
        ``out_path``.

    Raises:
        DataError: an odometry line, or missing inputs (all reported at once, before any work).
        ConfigError: unknown ``source`` or ``duplicates``.
    """
    if source not in _GROUND_TRUTH_SOURCES:
        raise ConfigError(f"source must be one of {_GROUND_TRUTH_SOURCES}, got {source!r}")
    if duplicates not in _DUPLICATE_MODES:
        raise ConfigError(f"duplicates must be one of {_DUPLICATE_MODES}, got {duplicates!r}")
    root, out_path = Path(data_path), Path(out_path)
    entries = read_split_file(split_file)
    _check_ground_truth_inputs(root, entries, source)
    bar = tqdm(entries, desc="export-gt", unit="image", disable=not progress)
    maps = (
        (f"depth_{number:05d}", _read_ground_truth_map(root, entry, source, duplicates))
        for number, entry in enumerate(bar)
    )
    metadata = {
        "lines": np.array([str(entry) for entry in entries], dtype=np.str_),
        "source": np.array(source),
        "duplicates": np.array(duplicates if source == "lidar" else "n/a"),
    }
    _write_npz_atomically(out_path, itertools.chain(metadata.items(), maps))
    return out_path


def _ground_truth_inputs(root: Path, entry: SplitEntry, source: str) -> list[Path]:
    if source == "annotated":
        return [raw_annotated_path(root, entry)]
    calib_dir = root / raw_date(entry)
    return [
        raw_velodyne_path(root, entry),
        calib_dir / "calib_cam_to_cam.txt",
        calib_dir / "calib_velo_to_cam.txt",
    ]


def _check_ground_truth_inputs(root: Path, entries: list[SplitEntry], source: str) -> None:
    problems = []
    for entry in entries:
        missing = [str(path) for path in _ground_truth_inputs(root, entry, source)]
        missing = [path for path in missing if not os.path.isfile(path)]
        if missing:
            problems.append(f"{entry.location}: '{entry}' needs {', '.join(missing)}")
    if problems:
        _raise_problems(
            problems,
            f"Split lines lacking {source} ground-truth inputs",
            "Check --data-path, or restore these files from the KITTI archives.",
        )


def _read_ground_truth_map(
    root: Path, entry: SplitEntry, source: str, duplicates: str
) -> np.ndarray:
    if source == "annotated":
        return read_uint16_png(raw_annotated_path(root, entry)).astype(np.float32) / 256
    depth = generate_depth_map(
        root / raw_date(entry),
        raw_velodyne_path(root, entry),
        _CAMERA[entry.side],
        vel_depth=True,
        duplicates=duplicates,
    )
    return depth.astype(np.float32)


def _write_npz_atomically(path: Path, arrays: Iterable[tuple[str, np.ndarray]]) -> None:
    """Writes an .npz (deflated, as np.savez_compressed does) via a temporary file and rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.chmod(temporary, 0o644)  # mkstemp creates 0600; the export is an ordinary shared file
    try:
        with (
            os.fdopen(handle, "wb") as file,
            zipfile.ZipFile(file, "w", zipfile.ZIP_DEFLATED) as npz,
        ):
            for key, array in arrays:
                with npz.open(f"{key}.npy", "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, array, allow_pickle=False)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def load_ground_truth(path: PathLike) -> list[np.ndarray]:
    """Reads an ``export_ground_truth`` file.

    Returns:
        One float32 (H, W) depth map in metres per split line, in split order (0 = none).

    Raises:
        DataError: the file is missing or not such an export (naming the missing key).
    """
    path = Path(path)
    with _open_ground_truth(path) as npz:
        count = len(_ground_truth_member(npz, path, "lines"))
        return [_ground_truth_member(npz, path, f"depth_{number:05d}") for number in range(count)]


def load_ground_truth_lines(path: PathLike) -> list[str]:
    """The split lines (``folder frame side``) an ``export_ground_truth`` file was made from."""
    path = Path(path)
    with _open_ground_truth(path) as npz:
        return _ground_truth_member(npz, path, "lines").tolist()


def _open_ground_truth(path: Path) -> np.lib.npyio.NpzFile:
    if not path.is_file():
        raise DataError(f"{path}: ground-truth file not found; {_EXPORT_HINT}")
    try:
        npz = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as err:
        raise DataError(f"{path}: not a ground-truth export ({err}); {_EXPORT_HINT}") from err
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise DataError(f"{path}: a single array, not a ground-truth export; {_EXPORT_HINT}")
    return npz


def _ground_truth_member(npz: np.lib.npyio.NpzFile, path: Path, key: str) -> np.ndarray:
    if key not in npz.files:
        raise DataError(
            f"{path}: not a ground-truth export: key '{key}' is missing; {_EXPORT_HINT}"
        )
    try:
        return npz[key]
    except ValueError as err:  # an object array, which would need pickle
        raise DataError(
            f"{path}: key '{key}' cannot be read safely ({err}); {_EXPORT_HINT}"
        ) from err
