"""KITTI raw and odometry training and evaluation datasets: frames, intrinsics at every scale,
augmentation, stereo and LiDAR ground truth."""

from __future__ import annotations

import abc
import os
import random
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
import torchvision.transforms.functional as TF
from PIL import Image
from torch.utils.data import Dataset

from hybriddepth.data.io import read_rgb
from hybriddepth.data.kitti.calib import calib_matrix, generate_depth_map, read_calib_file
from hybriddepth.data.kitti.splits import (
    CAMERA,
    SplitEntry,
    raw_date,
    raw_drive_dir,
    raw_velodyne_path,
    read_split_file,
)
from hybriddepth.data.transforms import ColorAugmentation
from hybriddepth.errors import ConfigError, DataError, raise_problems

PathLike = str | os.PathLike[str]
PathLike = str | os.PathLike[str]

DEFAULT_INTRINSICS = np.array([[0.58, 0.0, 0.5], [0.0, 1.92, 0.5], [0.0, 0.0, 1.0]])
"""KITTI's normalised camera matrix (row 0 divided by the image width, row 1 by the height)."""
DEFAULT_INTRINSICS.setflags(write=False)  # shared by every sample that falls back to it
STEREO_BASELINE = 0.1
"""Monodepth2's stereo translation, in network units (KITTI's real baseline is 0.54 m)."""
_OTHER_SIDE = {"l": "r", "r": "l"}
_IMAGE_EXTENSIONS = (".png", ".jpg")  # png first: if a frame exists in both, the lossless one wins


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


def _normalise(pixel_k: np.ndarray, width: float, height: float) -> np.ndarray:
    """A (3, 3) camera matrix in pixels divided by the image size (row 0 by w, row 1 by h)."""
    return pixel_k / np.array([[width], [height], [1.0]])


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
            raise_problems(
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
            jitter = ColorAugmentation.sample()
            color_aug = {scale: jitter(batch) for scale, batch in color.items()}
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
        return raw_drive_dir(self.data_path, entry) / f"image_0{CAMERA[side]}" / "data"

    def _frame_stem(self, frame: int) -> str:
        return f"{frame:010d}"

    def _calib_group(self, entry: SplitEntry) -> str:
        return raw_date(entry)

    def _read_intrinsics(self, entry: SplitEntry, side: str) -> np.ndarray | None:
        path = self.data_path / raw_date(entry) / "calib_cam_to_cam.txt"
        calib = read_calib_file(path)
        projection_key, size_key = f"P_rect_0{CAMERA[side]}", f"S_rect_0{CAMERA[side]}"
        if projection_key not in calib or size_key not in calib:
            return None
        projection = calib_matrix(calib, projection_key, path, (3, 4))
        width, height = calib_matrix(calib, size_key, path, (2,))
        return _normalise(projection[:, :3], width, height)

    def _lidar_source(self, entry: SplitEntry) -> _LidarSource:
        return _LidarSource(
            self.data_path / raw_date(entry),
            raw_velodyne_path(self.data_path, entry),
            CAMERA[entry.side],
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
        return self._sequence_dir(entry) / f"image_{CAMERA[side]}"

    def _frame_stem(self, frame: int) -> str:
        return f"{frame:06d}"

    def _calib_group(self, entry: SplitEntry) -> str:
        return self._sequence_dir(entry).name

    def _read_intrinsics(self, entry: SplitEntry, side: str) -> np.ndarray | None:
        path = self._sequence_dir(entry) / "calib.txt"
        key = f"P{CAMERA[side]}"
        calib = read_calib_file(path) if path.is_file() else {}
        if key not in calib:
            return None
        projection = calib_matrix(calib, key, path, (3, 4))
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
