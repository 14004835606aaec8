"""Frame triplets of KITTI-layout drives, for training and scoring a frame interpolator.

A split line ``folder frame side`` names the middle frame; the triplet is frames ``frame - 1``,
``frame`` and ``frame + 1`` of that camera, resized to (height, width) as the depth datasets
resize them. Training augments each triplet as Mono-ViFI's ``KITTI_VFI_Dataset`` does: one random
crop for all three frames, then RGB -> BGR, vertical and horizontal flips and the outer frames
swapped (time reversal), each with its own probability.
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch.utils.data import Dataset

from hybriddepth.data.kitti import KittiRawDataset, read_split_file
from hybriddepth.errors import ConfigError

TRIPLET = (0, -1, 1)  # the loaded frames; returned in time order (-1, 0, +1)


@dataclass(frozen=True)
class TripletAugmentation:
    """Mono-ViFI's augmentation of interpolation triplets (its probabilities by default)."""

    crop: tuple[int, int] | None = (160, 576)  # (H, W) of the random crop; None: no crop
    channel_flip_prob: float = 0.5
    vertical_flip_prob: float = 0.3
    horizontal_flip_prob: float = 0.5
    time_reversal_prob: float = 0.5

    def __post_init__(self) -> None:
        for name in (
            "channel_flip_prob",
            "vertical_flip_prob",
            "horizontal_flip_prob",
            "time_reversal_prob",
        ):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"data.{name}={value}: give a probability in [0, 1]")

    def __call__(self, frames: torch.Tensor) -> torch.Tensor:
        """(3, C, H, W) frames in time order -> the augmented triplet (3, C, h, w)."""
        if self.crop is not None:
            height, width = self.crop
            top = random.randint(0, frames.shape[-2] - height)
            left = random.randint(0, frames.shape[-1] - width)
            frames = frames[..., top : top + height, left : left + width]
        if random.random() < self.channel_flip_prob:
            frames = frames.flip(1)
        if random.random() < self.vertical_flip_prob:
            frames = frames.flip(2)
        if random.random() < self.horizontal_flip_prob:
            frames = frames.flip(3)
        if random.random() < self.time_reversal_prob:
            frames = frames.flip(0)
        return frames.contiguous()


class TripletDataset(Dataset):
    """Interpolation triplets: ``{"frames": (3, 3, H, W) float32 in [0, 1], frames -1, 0, +1;
    "index": int}``, augmented by ``augmentation`` when given (training).

    Raises:
        DataError: at construction, naming every split line whose frame or neighbours are
            missing (lines at a drive's ends have no triplet: leave them out of the split).
        ConfigError: a crop larger than the frames.
    """

    def __init__(
        self,
        data_path,
        entries: Sequence | str,
        height: int,
        width: int,
        augmentation: TripletAugmentation | None = None,
        img_ext: str | None = None,
    ):
        if augmentation is not None and augmentation.crop is not None:
            crop_h, crop_w = augmentation.crop
            if not (0 < crop_h <= height and 0 < crop_w <= width):
                raise ConfigError(
                    f"data.crop={list(augmentation.crop)}: a crop within the {height}x{width} "
                    "frames (data.height x data.width)"
                )
        if isinstance(entries, str):
            entries = read_split_file(entries)
        self.frames = KittiRawDataset(
            data_path, entries, height, width, frame_ids=TRIPLET, num_scales=1, img_ext=img_ext
        )
        self.augmentation = augmentation

    def __len__(self) -> int:
        return len(self.frames)

    def describe(self, index: int) -> str:
        return self.frames.describe(index)

    def __getitem__(self, index: int) -> dict[str, Any]:
        loaded = self.frames[index]["color"][0]  # (3, 3, H, W) in TRIPLET's order
        frames = loaded[[1, 0, 2]]
        if self.augmentation is not None:
            frames = self.augmentation(frames)
        return {"frames": frames, "index": index}
