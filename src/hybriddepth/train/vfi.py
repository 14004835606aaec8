"""The frame interpolator's own training (``hybrid-depth train-vfi``), on Lightning.

Mono-ViFI interpolates virtual frames with an IFRNet trained apart on the depth data's videos and
frozen in depth training; no pretrained interpolator can be fetched here, so this trains one:
middle frames of triplets from the drives' frames -1 and +1 at t = 0.5, by ``losses.vfi_loss``
(Charbonnier + census + 0.01 x feature geometry), AdamW with a cosine schedule per step,
gradients clipped to norm 5 (Mono-ViFI's ``train_vfi.py`` and ``configs/vfi``).

Held out, the run scores PSNR (dB, per image, averaged) of the interpolated middle frame, and of
two baselines: repeating frame -1 (``copy``) and the mean of frames -1 and +1 (``blend``). The run
directory receives what every run's does (config, logs, checkpoints), ``vfi_net.safetensors`` at
every epoch end, and ``metrics.json``: the held-out PSNRs before and after training.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch.utils.data import DataLoader

from hybriddepth.checkpoint import (
    VFI_FILE,
    NetworkCard,
    load_network_into,
    resolve_network_file,
    save_network,
)
from hybriddepth.config import VFIConfig, VFIDataConfig, config_from_dict, config_to_dict
from hybriddepth.data.vfi import TripletAugmentation, TripletDataset
from hybriddepth.errors import check_number
from hybriddepth.losses import psnr, vfi_loss
from hybriddepth.models import create_vfi_net
from hybriddepth.train.data import make_loader
from hybriddepth.train.run import (
    EpochExport,
    fit_measured,
    make_trainer,
    measured_cell,
    record_run,
    start_run,
)
from hybriddepth.train.task import build_optimizers, check_optim, log_losses, schedule_steps

LOSS_KEYS = ("loss", "charbonnier", "census", "geometry")
SCORES = ("psnr", "psnr_copy", "psnr_blend")  # the interpolator's, frame -1's, the mean's


class TripletDataModule(L.LightningDataModule):
    def __init__(self, data: VFIDataConfig):
        super().__init__()
        self.data = data

    def setup(self, stage: str | None = None) -> None:
        d = self.data
        augmentation = TripletAugmentation(
            crop=tuple(d.crop) if d.crop else None,
            channel_flip_prob=d.channel_flip_prob,
            vertical_flip_prob=d.vertical_flip_prob,
            horizontal_flip_prob=d.horizontal_flip_prob,
            time_reversal_prob=d.time_reversal_prob,
        )
        common = dict(height=d.height, width=d.width, img_ext=d.img_ext)
        self.train_set = TripletDataset(
            d.data_path, d.train_split, augmentation=augmentation, **common
        )
        self.val_set = TripletDataset(d.data_path, d.val_split, **common) if d.val_split else None

    def train_dataloader(self) -> DataLoader:
        return make_loader(self.train_set, self.data, train=True)

    def val_dataloader(self) -> DataLoader | list:
        return [] if self.val_set is None else make_loader(self.val_set, self.data, train=False)


class VFITask(L.LightningModule):
    """Trains a registered interpolator to reconstruct the middle frame of triplets."""

    def __init__(self, config: dict[str, Any]):
        super().__init__()
        self.save_hyperparameters({"config": config})  # plain data: weights_only checkpoints
        self.config: VFIConfig = config_from_dict(config, VFIConfig)
        loss = self.config.loss
        for key in ("census_weight", "geometry_weight"):
            check_number(f"loss.{key}", getattr(loss, key), lambda v: v >= 0, "0 or more")
        check_optim(self.config.optim)
        model = self.config.model
        self.vfi_net = create_vfi_net(model.vfi_net, **model.vfi_args)
        if model.init_from:
            path = resolve_network_file(model.init_from, kind="vfi")
            load_network_into(self.vfi_net, path, "vfi", model.vfi_net)
        self._scores = torch.zeros(len(SCORES) + 1, dtype=torch.float64)
        self.val_metrics: dict[str, float] = {}  # of the last validation

    def compute_losses(self, frames: torch.Tensor) -> tuple[dict[str, torch.Tensor], Any]:
        before, middle, after = frames.unbind(1)
        out = self.vfi_net(before, after, 0.5)
        loss = self.config.loss
        losses = vfi_loss(
            out.merged,
            middle,
            out.features,
            self.vfi_net.target_features(middle, out.mean),
            census_weight=loss.census_weight,
            geometry_weight=loss.geometry_weight,
        )
        return losses, out

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        losses, _ = self.compute_losses(batch["frames"])
        log_losses(self, "train", losses, LOSS_KEYS, len(batch["index"]))
        return losses["loss"]

    def on_validation_epoch_start(self) -> None:
        self._scores = torch.zeros_like(self._scores)

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        frames = batch["frames"]
        losses, out = self.compute_losses(frames)
        log_losses(self, "val", losses, LOSS_KEYS, len(batch["index"]))
        before, middle, after = frames.unbind(1)
        scores = [psnr(out.image, middle), psnr(before, middle), psnr((before + after) / 2, middle)]
        sums = torch.stack([s.double().sum() for s in scores] + [torch.tensor(len(middle))])
        self._scores += sums.cpu()

    def on_validation_epoch_end(self) -> None:
        sums = self.trainer.strategy.reduce(self._scores.to(self.device), reduce_op="sum")
        count = max(float(sums[-1]), 1.0)
        self.val_metrics = {k: float(v) / count for k, v in zip(SCORES, sums[:-1], strict=True)}
        for key, value in self.val_metrics.items():
            self.log(f"val/{key}", value)  # already summed over devices

    def configure_optimizers(self):
        return build_optimizers(
            self.vfi_net.parameters(), self.config.optim, total_steps=schedule_steps(self)
        )


def save_vfi_net(path: Path, config: VFIConfig, net: torch.nn.Module, **where: Any) -> Path:
    """The interpolator as a network file, its card naming the net and the frames' size."""
    model, data = config.model, config.data
    card = NetworkCard(
        "vfi", model.vfi_net, model.vfi_args, height=data.height, width=data.width, **where
    )
    return save_network(path, net, card)


class ExportVFINet(EpochExport):
    """``vfi_net.safetensors``."""

    def export(self, trainer: L.Trainer, task: VFITask) -> None:
        save_vfi_net(
            self.directory / VFI_FILE,
            task.config,
            task.vfi_net,
            seed=task.config.seed,
            epoch=trainer.current_epoch,
            step=trainer.global_step,
        )


def train_vfi(config: VFIConfig, resume: bool = False) -> Path:
    """Trains the interpolator as ``config`` says; returns the run directory (see the module)."""
    last = start_run(config, resume)
    run_dir = config.directory
    task = VFITask(config_to_dict(config))
    datamodule = TripletDataModule(config.data)
    trainer = make_trainer(config, [ExportVFINet(run_dir)])
    record_run(config, task, last)
    before, after = fit_measured(trainer, task, datamodule, last, bool(config.data.val_split))
    if trainer.is_global_zero and (before or after):
        print(format_scores(before, after))
    return run_dir


def format_scores(before: dict, after: dict) -> str:
    """The held-out PSNRs before and after training, and the baselines'."""
    lines = [f"held-out PSNR (dB){'untrained':>12}{'trained':>10}"]
    names = {"psnr": "interpolated", "psnr_copy": "frame -1 copied", "psnr_blend": "-1, +1 mean"}
    for key, name in names.items():
        was, now = (measured_cell(scores.get(key), ".2f") for scores in (before, after))
        lines.append(f"{name:18}{was:>12}{now:>10}")
    return "\n".join(lines)
