"""Lane patches for the coarse stage: N points along each lane, farthest first, in two views.

Depth grows along a lane marking towards the horizon, so patches picked along a lane from the
top of the image down come in a known depth order: patch 0 is the farthest. Patches sit on the
lane's labelled rows: the n visible rows are cut into N runs of consecutive rows, as equal as
possible, and one row is taken from each run, its middle one for evaluation, a random one when
training. Rows are thereby spread regularly over the lane's visible extent and stay strictly
ordered. The authors' code (``patch_rows="authors"``) takes rows 0, k, 2k, ... from the top
with k = (n - 1) // (N - 1), in training too. Lanes with fewer than N visible rows are skipped.
"""

from __future__ import annotations

import random
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from hybriddepth.data.transforms import ColorAugmentation
from hybriddepth.data.tusimple_dataset import TuSimpleDataset
from hybriddepth.errors import ConfigError, DataError, check_choice

PATCH_ROWS = ("runs", "authors")


def patch_rows(
    num_rows: int, num_patches: int, rng: random.Random | None = None, rule: str = "runs"
) -> np.ndarray:
    """Indices (num_patches,) into a lane's ``num_rows`` visible rows, increasing.

    ``"runs"``: the rows are cut into ``num_patches`` runs of consecutive rows (sizes differ by
    at most one); each patch takes the middle row of its run, or with ``rng`` a uniformly random
    row of it. ``"authors"``: rows ``j * ((num_rows - 1) // (num_patches - 1))``, whatever
    ``rng``.

    Raises:
        ValueError: fewer rows than patches.
    """
    if num_rows < num_patches:
        raise ValueError(f"{num_rows} rows cannot hold {num_patches} patches")
    if rule == "authors":
        return np.arange(num_patches) * ((num_rows - 1) // (num_patches - 1))
    runs = np.array_split(np.arange(num_rows), num_patches)
    if rng is None:
        return np.array([run[(len(run) - 1) // 2] for run in runs])
    return np.array([run[rng.randrange(len(run))] for run in runs])


class LanePatchDataset(Dataset):
    """Images of a TuSimple-format dataset, each with its lanes' patches and two views.

    Args:
        root: dataset root (``raw_file`` paths are relative to it).
        label_files: one label file or a list, relative to ``root`` or absolute.
        height, width: the network input size images are resized to.
        num_patches: patches per lane (N = 7 in the paper).
        is_train: random patch rows, random horizontal flips and two random colour jitters;
            otherwise middle rows, no flip, the image itself and one jitter fixed by the index.
        flip_prob: the probability of a horizontal flip when training.
        rows: the ``patch_rows`` rule ("runs", or "authors": fixed rows).
        point_scaling: how lane points follow the resize (``TuSimpleDataset``).

    Images without any lane of ``num_patches`` visible rows are left out.

    Raises:
        DataError: no image has a usable lane, or as ``TuSimpleDataset``.
    """

    def __init__(
        self,
        root: str | Path,
        label_files: str | Path | Sequence[str | Path],
        height: int,
        width: int,
        num_patches: int = 7,
        is_train: bool = False,
        flip_prob: float = 0.5,
        rows: str = "runs",
        point_scaling: str = "centres",
    ):
        if num_patches < 2:
            raise ConfigError(f"num_patches={num_patches}: at least 2 patches per lane are needed")
        check_choice("data.patch_rows", rows, PATCH_ROWS)
        self.images = TuSimpleDataset(
            root, label_files, height, width, min_points=num_patches, point_scaling=point_scaling
        )
        self.num_patches, self.is_train, self.flip_prob = num_patches, is_train, flip_prob
        self.rows = rows
        self.samples = [i for i, lanes in enumerate(self.images.lane_indices) if lanes]
        self.num_lanes = sum(len(self.images.lane_indices[i]) for i in self.samples)
        if not self.samples:
            raise DataError(
                f"{root}: none of the {len(self.images)} labelled images in {label_files} has a "
                f"lane with {num_patches} visible rows; check the label files"
            )
        self.has_depth = all(self.images.labels[i].depths is not None for i in self.samples)

    def __len__(self) -> int:
        return len(self.samples)

    def describe(self, index: int) -> str:
        """Sample ``index`` as its image's ``raw_file``, for messages."""
        return self.images.labels[self.samples[index]].raw_file

    def __getitem__(self, index: int) -> dict[str, Any]:
        """Returns ``"views"`` float32 (2, 3, H, W) in [0, 1], ``"points"`` float32 (L, N, 2) of
        (x, y) in input pixels, ``"depths"`` float32 (L, N) in metres (NaN where unknown) and
        ``"index"``."""
        sample = self.images[self.samples[index]]
        image, width = sample["image"], self.images.width
        rng = random.Random(random.getrandbits(64)) if self.is_train else None
        rows = [patch_rows(len(lane), self.num_patches, rng, self.rows) for lane in sample["lanes"]]
        points = torch.stack([lane[r] for lane, r in zip(sample["lanes"], rows, strict=True)])
        depths = torch.stack([d[r] for d, r in zip(sample["depths"], rows, strict=True)])
        if self.is_train:
            if random.random() < self.flip_prob:
                image = image.flip(-1)
                # mirrored pixel centres; the authors' corner-based coordinates mirror about W
                points[..., 0] = width - (self.images.point_scaling == "centres") - points[..., 0]
            views = [ColorAugmentation.sample()(image), ColorAugmentation.sample()(image)]
        else:
            views = [image, ColorAugmentation.sample(seed=index)(image)]
        return {"views": torch.stack(views), "points": points, "depths": depths, "index": index}


def collate_lane_patches(batch: Sequence[Mapping[str, Any]]) -> dict[str, torch.Tensor]:
    """Stacks images and concatenates lanes: ``"views"`` (B, 2, 3, H, W), ``"points"`` (L, N, 2),
    ``"depths"`` (L, N), ``"lane_image"`` (L,) the batch index of each lane's image, ``"index"``."""
    return {
        "views": torch.stack([s["views"] for s in batch]),
        "points": torch.cat([s["points"] for s in batch]),
        "depths": torch.cat([s["depths"] for s in batch]),
        "lane_image": torch.cat(
            [torch.full((len(s["points"]),), b, dtype=torch.int64) for b, s in enumerate(batch)]
        ),
        "index": torch.tensor([s["index"] for s in batch], dtype=torch.int64),
    }
