"""ManyDepth's training of a multi-frame depth net: teacher, cost volume, consistency, freezing.

Each step, as the reference (Watson et al., CVPR 2021) does it:

1. the pose net gives the target -> source poses of the loss, and the poses of the lookup
   frames (-1, ..., -n) for matching (chained, without gradients);
2. when training, each sample's lookups are, with probability 0.25 each, replaced by the current
   (un-augmented) frame ("static camera") or given zero poses (no cost volume); the pixels of
   such samples are taken from the reprojection loss (the "augmentation mask");
3. the single-frame teacher predicts depth and is trained by ManyDepth's loss (reprojection
   averaged over the auto-masked pixels);
4. the multi-frame net matches the lookups; its reprojection loss counts where every depth bin
   was measured and the lowest-cost depth agrees with the teacher's within 100% (the motion
   mask), and elsewhere the consistency loss pulls its depth to the teacher's;
5. while the teacher trains, the cost volume's depth range follows the teacher's depths, floored
   at ``model.min_depth`` (on training batches only; the reference's also on validation ones).

From ``multi.freeze_epoch`` on, the teacher and the pose net are frozen (no gradients; their
BatchNorm keeps training statistics, as in the reference), and with
``multi.restart_optimizer_at_freeze`` the optimiser's moments are cleared and the step schedule
starts again from the full learning rate, as the reference's new Adam and StepLR do (with its
20 epochs, step 15 and freezing at 15, the rate therefore never decays).
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import lightning as L
import torch
import torch.nn.functional as F
from lightning.pytorch.strategies import DDPStrategy

from hybriddepth.checkpoint import POSE_FILE, load_network_into, load_stage1, resolve_network_file
from hybriddepth.errors import ConfigError
from hybriddepth.geometry import PinholeCamera
from hybriddepth.losses import manydepth_loss
from hybriddepth.models import create_depth_net, is_multi_frame
from hybriddepth.models.matching import (
    MATCHING_SCALE,
    lookup_frame_ids,
    lookup_poses,
    matching_mask,
)
from hybriddepth.train.task import (
    PER_STEP_SCHEDULERS,
    SelfSupervisedDepthTask,
    build_optimizers,
    schedule_steps,
)

LOSS_KEYS = (
    "loss",
    "photometric",
    "consistency",
    "smoothness",
    "reprojection_fraction",
    "teacher_loss",
    "teacher_photometric",
    "min_depth_bin",
    "max_depth_bin",
)


class MultiFrameDepthTask(SelfSupervisedDepthTask):
    """A multi-frame depth net (``manydepth_*``), its single-frame teacher and the pose net."""

    loss_keys = LOSS_KEYS

    def __init__(self, config: dict[str, Any]):
        super().__init__(config)
        model, multi, data = self.config.model, self.config.multi, self.config.data
        if not is_multi_frame(model.depth_net):
            raise ConfigError(
                f"model.depth_net={model.depth_net!r} is a single-frame net; multi-frame "
                "training needs a manydepth_* net"
            )
        if self.pose_net is None or -1 not in data.frame_ids:
            raise ConfigError(
                f"data.frame_ids={data.frame_ids}: multi-frame training needs the previous frame "
                "-1 among the sources (the reference uses [0, -1, 1])"
            )
        if is_multi_frame(model.teacher_net):
            raise ConfigError(
                f"model.teacher_net={model.teacher_net!r}: the teacher must be a single-frame net"
            )
        for name in ("static_camera_prob", "zero_pose_prob"):
            if not 0.0 <= getattr(multi, name) <= 1.0:
                raise ConfigError(f"multi.{name}={getattr(multi, name)}: give a probability")
        if multi.static_camera_prob + multi.zero_pose_prob > 1.0:
            raise ConfigError("multi.static_camera_prob + multi.zero_pose_prob must be at most 1")
        scheduler = self.config.optim.scheduler
        if multi.restart_optimizer_at_freeze and scheduler in PER_STEP_SCHEDULERS:
            raise ConfigError(
                f"optim.scheduler={scheduler} runs over the whole run's steps: it takes no "
                "optimiser restart at the freeze; set multi.restart_optimizer_at_freeze=false"
            )
        warmup = self.config.optim.warmup_steps
        if multi.restart_optimizer_at_freeze and warmup:
            raise ConfigError(
                f"optim.warmup_steps={warmup} with the optimiser's restart at the freeze: give 0 "
                "or set multi.restart_optimizer_at_freeze=false"
            )
        if multi.freeze_epoch < 0:
            raise ConfigError(f"multi.freeze_epoch={multi.freeze_epoch}: give an epoch >= 0")
        if multi.freeze_epoch == 0 and not model.teacher_from:
            raise ConfigError(
                "multi.freeze_epoch=0 never trains the teacher and pose net: start them from a "
                "trained single-frame run with model.teacher_from=<run directory>"
            )
        self.lookup_ids = lookup_frame_ids(multi.num_matching_frames)
        # Lookups the loss does not use may be missing (at a drive's start): black, zero pose.
        self.optional_frames = tuple(i for i in self.lookup_ids if i not in self.frame_ids)
        self.loaded_ids = (*self.frame_ids, *self.optional_frames)
        self.teacher = create_depth_net(model.teacher_net, **model.teacher_args)
        if model.teacher_init_from:  # the authors' hybrid teacher starts from stage 1 too
            load_stage1(self.teacher, model.teacher_init_from, "model.teacher_init_from")
        self.teacher_trains = True
        self.optimizer_restarted = False  # the reference's new optimiser at the freeze epoch

    def _start_teacher_from(self, source: str) -> None:
        """The teacher (and the pose net, when the run has one) from a single-frame run."""
        model = self.config.model
        if not Path(source).exists():
            raise ConfigError(
                f"model.teacher_from={source}: not found; give a single-frame run directory "
                "(or its depth_net.safetensors), or null to train the teacher from scratch"
            )
        depth_file = resolve_network_file(source, "depth")
        load_network_into(self.teacher, depth_file, "depth", model.teacher_net)
        pose_file = depth_file.parent / POSE_FILE
        if pose_file.is_file():
            load_network_into(self.pose_net, pose_file, "pose", model.pose_net)
            self.print(f"teacher and pose net start from {depth_file.parent}")
        else:
            self.print(
                f"teacher starts from {depth_file}; the pose net from scratch (no {POSE_FILE})"
            )

    def _set_teacher_training(self, trains: bool) -> None:
        self.teacher_trains = trains
        self.teacher.requires_grad_(trains)
        self.pose_net.requires_grad_(trains)

    def refuse_plain_ddp(self, trainer: L.Trainer) -> None:
        """Stops a run that plain DDP would break at its freeze epoch; ``train`` asks before
        DDP starts its processes, ``on_fit_start`` again for a trainer made elsewhere."""
        freeze = self.config.multi.freeze_epoch
        strategy = trainer.strategy
        if (
            isinstance(strategy, DDPStrategy)
            and not strategy._ddp_kwargs.get("find_unused_parameters", False)  # no public getter
            and freeze < trainer.max_epochs
        ):
            raise ConfigError(
                f"DDP with multi.freeze_epoch={freeze}: once frozen, the teacher and pose net get "
                "no gradients, which plain DDP refuses; train with "
                "trainer.strategy=ddp_find_unused_parameters_true"
            )

    def on_fit_start(self) -> None:
        self.refuse_plain_ddp(self.trainer)
        if self.config.model.teacher_from and self.trainer.ckpt_path is None:
            self._start_teacher_from(self.config.model.teacher_from)  # (a resume restores it)

    def on_train_epoch_start(self) -> None:
        multi = self.config.multi
        at_freeze = self.current_epoch == multi.freeze_epoch
        if at_freeze:
            self.print(f"epoch {self.current_epoch}: freezing the teacher and the pose net")
        self._set_teacher_training(self.current_epoch < multi.freeze_epoch)
        restart = multi.restart_optimizer_at_freeze and multi.freeze_epoch > 0
        if restart and at_freeze and not self.optimizer_restarted:  # once, not again on a resume
            self.optimizers(use_pl_optimizer=False).state.clear()  # fresh moments, as a new Adam
            self.optimizer_restarted = True

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["optimizer_restarted"] = self.optimizer_restarted

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self.optimizer_restarted = bool(checkpoint.get("optimizer_restarted", False))

    def configure_optimizers(self):
        multi = self.config.multi
        restart = multi.freeze_epoch if multi.restart_optimizer_at_freeze else None
        return build_optimizers(self.parameters(), self.config.optim, restart, schedule_steps(self))

    def _lookups(
        self, batch: dict[str, Any], first_pose: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Lookup frames (B, L, 3, H, W) (augmented colours) and their poses (B, L, 4, 4)."""
        frames = batch["color_aug"][0]
        index = [self.loaded_ids.index(i) for i in self.lookup_ids]
        lookups = frames[:, index]
        present = batch["frame_present"][:, index] if "frame_present" in batch else None
        with torch.no_grad():
            poses = lookup_poses(self.pose_net, frames[:, 0], lookups, present, first_pose)
        return lookups, poses

    def _augment(
        self, batch: dict[str, Any], lookups: torch.Tensor, poses: torch.Tensor
    ) -> torch.Tensor:
        """Static-camera and zero-pose augmentation in place; (B, 1, 1, 1) 1 where applied."""
        multi = self.config.multi
        mask = lookups.new_zeros(len(lookups), 1, 1, 1)
        if not (self.training and multi.matching_augmentation):
            return mask
        for b in range(len(lookups)):
            draw = random.random()
            if draw < multi.static_camera_prob:
                lookups[b] = batch["color"][0][b, 0]
                mask[b] = 1
            elif draw < multi.static_camera_prob + multi.zero_pose_prob:
                poses[b] = 0
                mask[b] = 1
        return mask

    def compute_losses(
        self, batch: dict[str, Any]
    ) -> tuple[dict[str, Any], dict[int, torch.Tensor]]:
        model, loss, multi = self.config.model, self.config.loss, self.config.multi
        color, color_aug = batch["color"], batch["color_aug"]
        target = color[0][:, 0]
        trains = self.teacher_trains and torch.is_grad_enabled()
        with torch.set_grad_enabled(trains):
            sources, poses = self._sources_and_poses(batch)
            teacher_disps = self.teacher(color_aug[0][:, 0])
        common = dict(
            target=target,
            sources=sources,
            camera=PinholeCamera.from_batch(batch, 0),
            target_pyramid={s: color[s][:, 0] for s in teacher_disps},
            min_depth=model.min_depth,
            max_depth=model.max_depth,
            smoothness_weight=loss.smoothness_weight,
        )
        teacher = manydepth_loss(teacher_disps, poses=poses, automask=loss.automask, **common)

        first = poses[self.frame_ids.index(-1) - 1].detach()
        lookups, lookup_poses_ = self._lookups(batch, first)
        augmented = self._augment(batch, lookups, lookup_poses_)
        disps, matching = self.depth_net.forward_matching(
            color_aug[0][:, 0],
            lookups,
            lookup_poses_,
            PinholeCamera.from_batch(batch, MATCHING_SCALE),
        )
        size = target.shape[-2:]
        mask = torch.ones_like(target[:, :1])
        if multi.motion_masking:
            confidence = F.interpolate(matching.confidence[:, None], size=size, mode="nearest")
            lowest = F.interpolate(matching.lowest_cost_depth[:, None], size=size, mode="nearest")
            mask = mask * confidence * matching_mask(teacher["depth"][0].detach(), lowest)
        if multi.matching_augmentation:
            mask = mask * (1 - augmented)
        losses: dict[str, Any] = dict(
            manydepth_loss(
                disps,
                poses=[pose.detach() for pose in poses],
                mask=mask,
                teacher_depths=teacher["depth"],
                **common,
            )
        )
        losses["teacher_loss"] = teacher["loss"].detach()
        losses["teacher_photometric"] = teacher["photometric"].detach()
        if self.teacher_trains:
            losses["loss"] = losses["loss"] + teacher["loss"]
            if self.training:  # (the reference also updates it on its validation batches)
                self.depth_net.tracker.update(teacher["depth"][0], model.min_depth)
        losses["min_depth_bin"] = self.depth_net.tracker.min_depth
        losses["max_depth_bin"] = self.depth_net.tracker.max_depth
        return losses, disps
