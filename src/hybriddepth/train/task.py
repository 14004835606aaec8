"""The self-supervised depth task: a depth net and a pose net trained by Monodepth2's losses."""

from __future__ import annotations

import dataclasses
from typing import Any

import lightning as L
import numpy as np
import torch

from hybriddepth.checkpoint import load_stage1
from hybriddepth.config import ModelConfig, OptimConfig, RunConfig, config_from_dict
from hybriddepth.constants import MAX_DEPTH, MIN_DEPTH
from hybriddepth.errors import ConfigError, check_choice, check_number
from hybriddepth.eval import evaluate_depth_maps, get_protocol
from hybriddepth.geometry import PinholeCamera, transformation_from_parameters
from hybriddepth.losses import monodepth2_loss
from hybriddepth.models import create_depth_net, create_pose_net
from hybriddepth.train.data import dataset_frame_ids
from hybriddepth.viz import colorize_disparity

OPTIMIZERS = {"adam": torch.optim.Adam, "adamw": torch.optim.AdamW}
SCHEDULERS = ("step", "onecycle", "cosine")
PER_STEP_SCHEDULERS = ("onecycle", "cosine")  # they span the run's optimiser steps
LOSS_KEYS = ("loss", "photometric", "smoothness", "automask_fraction")


class SelfSupervisedDepthTask(L.LightningModule):
    """Monocular, stereo or mixed (M+S) self-supervised training of any registered depth net.

    Batches follow ``hybriddepth.data.kitti``'s sample contract. The networks see the
    colour-augmented frames; the losses compare the original ones.
    """

    loss_keys = LOSS_KEYS  # what ``compute_losses`` returns that is logged

    def __init__(self, config: dict[str, Any]):
        super().__init__()
        self.save_hyperparameters(
            {"config": config}
        )  # plain data: checkpoints load with weights_only
        self.config: RunConfig = config_from_dict(config)
        model, data = self.config.model, self.config.data
        self.frame_ids = dataset_frame_ids(data)
        self.loaded_ids = self.frame_ids  # the frames a sample loads: the loss's, and lookups
        self.optional_frames: tuple[int, ...] = ()  # of those, the ones that may be missing
        self.depth_net = build_depth_net(model)
        temporal = [f for f in self.frame_ids[1:] if f != "s"]
        self.pose_net = create_pose_net(model.pose_net, **model.pose_args) if temporal else None
        if len(self.frame_ids) < 2:
            raise ConfigError(
                "nothing to learn from: give source frames (data.frame_ids) or data.stereo=true"
            )
        multiple = self.depth_net.input_multiple
        if data.height % multiple or data.width % multiple:
            raise ConfigError(
                f"data.height x data.width = {data.height}x{data.width}: {model.depth_net} needs multiples of {multiple}"
            )
        check_optim(self.config.optim)
        check_number(
            "loss.smoothness_weight",
            self.config.loss.smoothness_weight,
            lambda v: v >= 0,
            "0 or more",
        )
        if not 0 < model.min_depth < model.max_depth:
            raise ConfigError(
                f"model.min_depth={model.min_depth}, model.max_depth={model.max_depth}: give "
                f"0 < min_depth < max_depth (Monodepth2's {MIN_DEPTH} and {MAX_DEPTH})"
            )
        self.protocol = dataclasses.replace(
            get_protocol("eigen"), model_min_depth=model.min_depth, model_max_depth=model.max_depth
        )

    def forward(self, images: torch.Tensor) -> dict[int, torch.Tensor]:
        return self.depth_net(images)

    def _relative_pose(self, frames: torch.Tensor, offset: int) -> torch.Tensor:
        """Target -> source transform (B, 4, 4) from the pose net, fed in temporal order."""
        pair = (frames[:, self.frame_ids.index(offset)], frames[:, 0])
        if offset > 0:
            pair = pair[::-1]
        axisangle, translation = self.pose_net(torch.cat(pair, dim=1))
        return transformation_from_parameters(axisangle, translation, invert=offset < 0)

    def _sources_and_poses(
        self, batch: dict[str, Any]
    ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """The un-augmented source frames of the loss and their target -> source poses (the
        stereo transform, or the pose net's on the augmented frames)."""
        color, color_aug = batch["color"], batch["color_aug"]
        sources, poses = [], []
        for i, frame_id in enumerate(self.frame_ids[1:], start=1):
            poses.append(
                batch["stereo_T"]
                if frame_id == "s"
                else self._relative_pose(color_aug[0], frame_id)
            )
            sources.append(color[0][:, i])
        return sources, poses

    def compute_losses(
        self, batch: dict[str, Any]
    ) -> tuple[dict[str, Any], dict[int, torch.Tensor]]:
        color, color_aug = batch["color"], batch["color_aug"]
        disps = self.depth_net(color_aug[0][:, 0])
        sources, poses = self._sources_and_poses(batch)
        model = self.config.model
        losses = monodepth2_loss(
            disps,
            color[0][:, 0],
            sources,
            poses,
            PinholeCamera.from_batch(batch, 0),
            {s: color[s][:, 0] for s in disps},
            min_depth=model.min_depth,
            max_depth=model.max_depth,
            automask=self.config.loss.automask,
            smoothness_weight=self.config.loss.smoothness_weight,
        )
        return losses, disps

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        losses, disps = self.compute_losses(batch)
        log_losses(self, "train", losses, self.loss_keys, len(batch["index"]))
        every = self.config.trainer.image_log_every_n_steps
        if every > 0 and self.global_step % every == 0:
            self._log_images(batch, disps, losses)
        return losses["loss"]

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        losses, disps = self.compute_losses(batch)
        size = len(batch["index"])
        log_losses(self, "val", losses, self.loss_keys, size)
        if "depth_gt" not in batch:
            return
        gt = batch["depth_gt"][:, 0].cpu().numpy()
        pred = disps[0][:, 0].detach().float().cpu().numpy()
        usable = [
            i
            for i in range(size)
            if np.any((gt[i] > self.protocol.min_depth) & (gt[i] < self.protocol.max_depth))
        ]
        if usable:
            result = evaluate_depth_maps(
                [pred[i] for i in usable], [gt[i] for i in usable], self.protocol
            )
            for key in ("abs_rel", "sq_rel", "rmse", "a1"):
                self.log(f"val/{key}", result.metrics[key], batch_size=len(usable), sync_dist=True)

    def _log_images(
        self, batch: dict[str, Any], disps: dict[int, torch.Tensor], losses: dict[str, Any]
    ) -> None:
        from lightning.pytorch.loggers import TensorBoardLogger

        for logger in self.loggers:
            if isinstance(logger, TensorBoardLogger):
                step = self.global_step
                writer = logger.experiment
                writer.add_image("train/input", batch["color"][0][0, 0], step)
                disp = colorize_disparity(disps[0][0, 0].detach().float().cpu().numpy())
                writer.add_image("train/disparity", disp, step, dataformats="HWC")
                for i, warped in losses["warped"].items():
                    writer.add_image(f"train/warped_{self.frame_ids[i + 1]}", warped[0], step)

    def configure_optimizers(self):
        return build_optimizers(
            self.parameters(), self.config.optim, total_steps=schedule_steps(self)
        )


def log_losses(
    module: L.LightningModule, stage: str, values: dict[str, Any], keys, batch_size: int
) -> None:
    """Logs ``values[key]`` as ``<stage>/<key>`` for the keys present: per step when training,
    per epoch (averaged over devices) when validating; the loss on the progress bar."""
    on_step = stage == "train"
    for key in (k for k in keys if k in values):
        module.log(
            f"{stage}/{key}",
            values[key],
            prog_bar=key == "loss",
            on_step=on_step,
            on_epoch=not on_step,
            batch_size=batch_size,
            sync_dist=not on_step,
        )


def build_depth_net(model: ModelConfig) -> torch.nn.Module:
    """The configured depth net, started from the stage-1 checkpoint ``model.init_from`` if set."""
    net = create_depth_net(model.depth_net, **model.depth_args)
    if model.init_from:
        load_stage1(net, model.init_from)
    return net


def check_optim(optim: OptimConfig) -> None:
    check_choice("optim.optimizer", optim.optimizer, sorted(OPTIMIZERS))
    check_choice("optim.scheduler", optim.scheduler, SCHEDULERS)
    for key, ok, want in (
        ("lr", lambda v: v > 0, "a positive rate"),
        ("weight_decay", lambda v: v >= 0, "0 or more"),
        ("epochs", lambda v: v >= 1, "1 or more"),
        ("lr_step_epochs", lambda v: v >= 1, "1 or more"),
        ("lr_gamma", lambda v: 0 < v <= 1, "a factor in (0, 1]"),
        ("onecycle_div_factor", lambda v: v >= 1, "a factor of 1 or more"),
        ("onecycle_final_div_factor", lambda v: v >= 1, "a factor of 1 or more"),
        ("cosine_min_lr", lambda v: 0 <= v <= optim.lr, "0 .. optim.lr"),
        ("warmup_steps", lambda v: v >= 0 and v == int(v), "a whole number of steps, 0 or more"),
        ("warmup_ratio", lambda v: 0 < v <= 1, "a factor in (0, 1]"),
    ):
        check_number(f"optim.{key}", getattr(optim, key), ok, want)
    if optim.warmup_steps and optim.scheduler != "step":
        raise ConfigError(
            f"optim.warmup_steps={optim.warmup_steps} with optim.scheduler={optim.scheduler}: the "
            "warm-up is the step schedule's (onecycle warms up by itself); give 0 or scheduler=step"
        )


def schedule_steps(task: L.LightningModule) -> int | None:
    """The optimiser steps of the whole run, which a OneCycle or cosine schedule spans (None
    for the step schedule)."""
    if task.config.optim.scheduler not in PER_STEP_SCHEDULERS:
        return None
    return int(task.trainer.estimated_stepping_batches)


def build_optimizers(
    parameters,
    optim: OptimConfig,
    restart_epoch: int | None = None,
    total_steps: int | None = None,
) -> dict[str, Any] | tuple[list, list[dict[str, Any]]]:
    """The configured optimiser (checked by ``check_optim`` when the task was built) over the
    trainable ``parameters``, with its schedule: StepLR per epoch, or with ``restart_epoch`` the
    step schedule started again from the full rate at that epoch; or per step over
    ``total_steps`` OneCycleLR (cosine, momentum cycled 0.85-0.95, PyTorch's defaults) or a
    cosine annealing from ``lr`` to ``cosine_min_lr``. The step schedule may start with a linear
    warm-up (``warmup_steps`` from ``lr * warmup_ratio``, mmcv's): then the optimiser and the two
    schedules as Lightning's lists."""
    trainable = [p for p in parameters if p.requires_grad]
    optimizer = OPTIMIZERS[optim.optimizer](trainable, lr=optim.lr, weight_decay=optim.weight_decay)
    if optim.scheduler in PER_STEP_SCHEDULERS:
        if restart_epoch is not None or not total_steps:
            raise ValueError(f"a {optim.scheduler} schedule needs total_steps, no restart_epoch")
        if optim.scheduler == "onecycle":
            scheduler = torch.optim.lr_scheduler.OneCycleLR(
                optimizer,
                max_lr=optim.lr,
                total_steps=total_steps,
                div_factor=optim.onecycle_div_factor,
                final_div_factor=optim.onecycle_final_div_factor,
            )
        else:
            scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(
                optimizer, T_max=total_steps, eta_min=optim.cosine_min_lr
            )
        return {
            "optimizer": optimizer,
            "lr_scheduler": {"scheduler": scheduler, "interval": "step"},
        }
    if optim.warmup_steps and restart_epoch is not None:
        raise ValueError("a warm-up takes no restart_epoch")
    if restart_epoch is None:
        scheduler = torch.optim.lr_scheduler.StepLR(
            optimizer, step_size=optim.lr_step_epochs, gamma=optim.lr_gamma
        )
        if optim.warmup_steps:  # both multiply the rate: lr * warm-up(step) * gamma^(epoch // n)
            warmup = torch.optim.lr_scheduler.LinearLR(
                optimizer, optim.warmup_ratio, 1.0, total_iters=optim.warmup_steps
            )
            return [optimizer], [
                {"scheduler": scheduler, "interval": "epoch"},
                {"scheduler": warmup, "interval": "step", "name": "lr-warmup"},
            ]
    else:

        def factor(epoch: int) -> float:
            since = epoch - restart_epoch if epoch >= restart_epoch else epoch
            return optim.lr_gamma ** (since // optim.lr_step_epochs)

        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
    return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"}}
