"""Lightning data module over the KITTI-format datasets."""

from __future__ import annotations

import lightning as L
import torch
from torch.utils.data import DataLoader

from hybriddepth.config import DataConfig
from hybriddepth.data.kitti import KittiRawDataset, read_split_file
from hybriddepth.errors import ConfigError


def dataset_frame_ids(data: DataConfig) -> tuple[int | str, ...]:
    """The frames each sample loads: the configured offsets, then 's' for the stereo partner."""
    if not data.frame_ids or data.frame_ids[0] != 0:
        raise ConfigError(
            f"data.frame_ids must start with 0 (the target frame), got {data.frame_ids}"
        )
    return (*data.frame_ids, "s") if data.stereo else tuple(data.frame_ids)


class KittiDataModule(L.LightningDataModule):
    """Training and validation sets of KITTI raw drives (or the procedural world, which is one)."""

    def __init__(
        self,
        data: DataConfig,
        frame_ids: tuple[int | str, ...] | None = None,
        optional_frames: tuple[int, ...] = (),
    ):
        super().__init__()
        self.data = data
        self.frame_ids = frame_ids or dataset_frame_ids(data)
        self.optional_frames = optional_frames

    def setup(self, stage: str | None = None) -> None:
        d = self.data
        common = dict(
            height=d.height,
            width=d.width,
            frame_ids=self.frame_ids,
            img_ext=d.img_ext,
            optional_frames=self.optional_frames,
        )
        self.train_set = KittiRawDataset(
            d.data_path, read_split_file(d.train_split), is_train=True, **common
        )
        self.val_set = None
        if d.val_split:
            self.val_set = KittiRawDataset(
                d.data_path,
                read_split_file(d.val_split),
                load_depth=d.val_depth,
                depth_shape=tuple(d.depth_shape),
                **common,
            )

    def train_dataloader(self) -> DataLoader:
        return make_loader(self.train_set, self.data, train=True)

    def val_dataloader(self) -> DataLoader | list:
        if self.val_set is None:
            return []
        return make_loader(self.val_set, self.data, train=False)


def make_loader(dataset, data, train: bool, collate_fn=None) -> DataLoader:
    """A loader as a data config (``batch_size``, ``num_workers``) says: shuffled, dropping a last
    partial batch when training; in order, complete, when validating."""
    if data.batch_size < 1 or data.num_workers < 0:
        raise ConfigError(
            f"data.batch_size={data.batch_size}, data.num_workers={data.num_workers}: give a "
            "batch size of 1 or more and 0 or more workers"
        )
    return DataLoader(
        dataset,
        batch_size=data.batch_size,
        shuffle=train,
        drop_last=train and len(dataset) >= data.batch_size,
        num_workers=data.num_workers,
        persistent_workers=data.num_workers > 0,
        pin_memory=torch.cuda.is_available(),
        collate_fn=collate_fn,
        # the base seed each iterator draws: from the global generator, training's stream, only
        # when training (see train.faults.RandomState)
        generator=None if train else torch.Generator().manual_seed(0),
    )
