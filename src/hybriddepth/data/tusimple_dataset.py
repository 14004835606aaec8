"""The TuSimple dataset: images resized to the training size, with their lanes (the labels of
``hybriddepth.data.tusimple``) in resized pixel coordinates, for stage-1 patch ranking."""

from __future__ import annotations

import numbers
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image
from torch.utils.data import Dataset

from hybriddepth.data.io import image_size, read_rgb
from hybriddepth.data.tusimple import TuSimpleLabel, read_tusimple_labels
from hybriddepth.errors import ConfigError, DataError, check_choice

POINT_SCALINGS = ("centres", "authors")
MAX_LISTED_MISSING = 20


class TuSimpleDataset(Dataset):
    """TuSimple images resized to (height, width), with their lanes in resized pixel coordinates.

    Images are resized with PIL ``BILINEAR``, which widens its kernel when downscaling and so
    antialiases. Every label line is one sample, in file order; a sample whose lanes were all
    dropped (fewer than ``min_points`` visible points each) is kept, with an empty lane list.

    Args:
        root: dataset root; ``raw_file`` paths and relative label paths are resolved under it.
        label_files: one label file or a list of them, relative to ``root`` or absolute.
        height: output image height in pixels.
        width: output image width in pixels.
        min_points: lanes with fewer visible points than this are dropped.
        point_scaling: how lane points follow the resize: "centres" (pixel centres stay on the
            same image content, per axis) or "authors" (the authors' stage 1: x and y both times
            the height ratio, which their code then reads on the feature grid).

    Raises:
        ConfigError: ``height``, ``width`` or ``min_points`` is not a positive integer, or an
            unknown ``point_scaling``.
        DataError: a label file is malformed, or image files named by the labels are missing (all
            of them are counted in one error).
    """

    def __init__(
        self,
        root: str | Path,
        label_files: str | Path | Sequence[str | Path],
        height: int,
        width: int,
        min_points: int = 2,
        point_scaling: str = "centres",
    ) -> None:
        for name, value in (("height", height), ("width", width), ("min_points", min_points)):
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise ConfigError(
                    f"TuSimpleDataset: {name} must be a positive integer, got {value!r}"
                )
        check_choice("point_scaling", point_scaling, POINT_SCALINGS)
        self.point_scaling = point_scaling
        self.root = Path(root)
        self.height = height
        self.width = width
        if isinstance(label_files, (str, Path)):
            label_files = [label_files]
        self.labels = [
            label for file in label_files for label in read_tusimple_labels(self.root / file)
        ]
        _check_images_exist(self.root, self.labels)
        _check_points_inside(self.root, self.labels)
        # per label, the indices of the lanes kept (those with min_points visible points)
        self.lane_indices = [_visible_lanes(label, min_points) for label in self.labels]

    def __len__(self) -> int:
        return len(self.labels)

    def __getitem__(self, index: int) -> dict[str, Any]:
        """Returns one sample.

        Returns:
            ``"image"``: float32 (3, height, width) in [0, 1]; ``"lanes"``: list of float32
            (n_i, 2) tensors of (x, y) in resized pixels, top to bottom; ``"depths"``: list of
            float32 (n_i,) depths in metres of those points (NaN where the label has none);
            ``"raw_file"``: str; ``"index"``: int.

        Raises:
            DataError: the image is corrupt or truncated; the message names the file.
        """
        label = self.labels[index]
        image = read_rgb(self.root / label.raw_file)
        scale_x = self.width / image.width
        scale_y = self.height / image.height
        if self.point_scaling == "authors":
            scale_x = scale_y
        if image.size != (self.width, self.height):
            image = image.resize((self.width, self.height), Image.Resampling.BILINEAR)
        pixels = torch.from_numpy(np.asarray(image, dtype=np.float32) / 255.0)
        lanes = self.lane_indices[index]
        return {
            "image": pixels.permute(2, 0, 1).contiguous(),
            "lanes": [
                torch.from_numpy(
                    _scale_points(label.lane_points(i), scale_x, scale_y, self.point_scaling)
                )
                for i in lanes
            ],
            "depths": [torch.from_numpy(_depths_or_nan(label, i)) for i in lanes],
            "raw_file": label.raw_file,
            "index": index,
        }


def collate_lanes(batch: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Collates ``TuSimpleDataset`` samples; lanes stay ragged.

    Returns:
        ``"image"``: float32 (B, 3, H, W); ``"lanes"`` and ``"depths"``: per sample, its list of
        (n_i, 2) and (n_i,) tensors; ``"raw_file"``: list of B str; ``"index"``: int64 (B,).
    """
    return {
        "image": torch.stack([sample["image"] for sample in batch]),
        "lanes": [list(sample["lanes"]) for sample in batch],
        "depths": [list(sample["depths"]) for sample in batch],
        "raw_file": [sample["raw_file"] for sample in batch],
        "index": torch.tensor([sample["index"] for sample in batch], dtype=torch.int64),
    }


def _visible_lanes(label: TuSimpleLabel, min_points: int) -> list[int]:
    """Indices of the lanes with at least ``min_points`` visible points."""
    return [i for i in range(len(label.lanes)) if len(label.lane_points(i)) >= min_points]


def _depths_or_nan(label: TuSimpleLabel, i: int) -> np.ndarray:
    depths = label.lane_depths(i)
    return np.full(len(label.lane_points(i)), np.nan, np.float32) if depths is None else depths


def _scale_points(
    points: np.ndarray, scale_x: float, scale_y: float, scaling: str = "centres"
) -> np.ndarray:
    """Maps (n, 2) pixel coordinates through a resize by (scale_x, scale_y): pixel centres
    aligned, or (``"authors"``) the coordinates multiplied by the scales."""
    scale = np.array([scale_x, scale_y], dtype=np.float64)
    if scaling == "authors":
        return (points * scale).astype(np.float32)
    return ((points + 0.5) * scale - 0.5).astype(np.float32)


def _check_images_exist(root: Path, labels: Sequence[TuSimpleLabel]) -> None:
    missing = [label for label in labels if not (root / label.raw_file).is_file()]
    if not missing:
        return
    listed = "\n".join(
        f"  {label.where}: {root / label.raw_file}" for label in missing[:MAX_LISTED_MISSING]
    )
    more = (
        f"\n  ... and {len(missing) - MAX_LISTED_MISSING} more"
        if len(missing) > MAX_LISTED_MISSING
        else ""
    )
    raise DataError(
        f"{len(missing)} of {len(labels)} image files named by the TuSimple labels are missing "
        f"under {root}; check the dataset root or re-extract the clips:\n{listed}{more}"
    )


def _check_points_inside(root: Path, labels: Sequence[TuSimpleLabel]) -> None:
    """Refuses labels whose visible points fall outside their image (labels of another
    resolution, or x and y swapped): they would train on the wrong patches. Reads headers only."""
    for label in labels:
        width, height = image_size(root / label.raw_file)
        for i in range(len(label.lanes)):
            points = label.lane_points(i)
            outside = (points[:, 0] >= width) | (points[:, 1] < 0) | (points[:, 1] >= height)
            if outside.any():
                x, y = points[outside][0]
                raise DataError(
                    f"{label.where}: lane {i} has {int(outside.sum())} of {len(points)} points "
                    f"outside its {width}x{height} image {root / label.raw_file} (the first at "
                    f"x={x:g}, y={y:g}); labels are in pixels of the image they name"
                )
