"""Faults in training: numerical ones, interruptions, and the random state a resume needs.

**Non-finite steps.** A step whose gradients are not finite is skipped, not taken.

A NaN or infinite loss gives non-finite gradients, and so does an overflow inside the nets; one
such step applied would write NaN into every weight. ``NonFiniteGuard`` checks the gradients
before each optimiser step (after DDP has averaged them, so every rank decides alike). If they are
not finite it drops them, so the optimiser skips every parameter and its state is untouched, and
warns naming the batch's samples. After ``max_in_row`` such steps in a row it saves
``checkpoints/last.ckpt`` (the state before them) and stops the run with a ``TrainingError``.

Under ``16-mixed`` precision the gradient scaler already skips overflowing steps (and lowers its
scale), so the guard stays out of its way. A NaN that reaches a BatchNorm layer in the forward has
already entered its running statistics; skipping the step cannot undo that.

**Interruptions.** On SIGTERM (a scheduler's pre-emption, ``kill``) or Ctrl-C, Lightning stops at
the end of the batch; ``CheckpointOnInterrupt`` then writes ``checkpoints/last.ckpt`` with the
current step, so ``--resume`` continues from there. ``AtomicCheckpointIO`` writes every
checkpoint to a temporary file beside it and renames it into place, so a process killed while
saving leaves the previous file whole. (Lightning's own writer goes through the system's
temporary folder, which is a copy, not a rename, when the run is on another file system.)

**Random state.** ``RandomState`` keeps the Python and torch (CPU and CUDA) generators in every
checkpoint and restores them on resume: augmentation, shuffling and the auto-mask tie-breaker go
on as if the run had never stopped. (The package draws nothing from NumPy's global generator.)
It also puts them back after each validation, whose auto-mask noise would otherwise come out of
training's stream, and validation loaders draw their workers' base seed from a generator of their
own (``make_loader``): how often a run validates, and on how much, never changes its training.
"""

from __future__ import annotations

import logging
import random
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.fabric.plugins import TorchCheckpointIO
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities.exceptions import SIGTERMException

from hybriddepth.errors import TrainingError
from hybriddepth.files import atomic_write

log = logging.getLogger(__name__)


class NonFiniteGuard(Callback):
    """Skips optimiser steps with non-finite gradients; stops after ``max_in_row`` in a row."""

    def __init__(self, checkpoint_dir: Path, max_in_row: int = 5):
        self.checkpoint_dir = Path(checkpoint_dir)
        self.max_in_row = max_in_row
        self.in_row = 0
        self._batch: Any = None

    def on_train_batch_start(self, trainer: L.Trainer, module, batch: Any, batch_idx: int) -> None:
        self._batch = batch

    def on_before_optimizer_step(self, trainer: L.Trainer, module, optimizer) -> None:
        if trainer.precision == "16-mixed":
            return
        grads = [p.grad for group in optimizer.param_groups for p in group["params"]]
        grads = [g for g in grads if g is not None]
        if not grads or torch.isfinite(torch.stack([g.float().sum() for g in grads]).sum()):
            self.in_row = 0
            return
        for group in optimizer.param_groups:
            for p in group["params"]:
                p.grad = None  # the optimiser skips parameters without a gradient
        self.in_row += 1
        frames = self._frames(trainer)
        message = (
            f"step {trainer.global_step}: non-finite gradients, step skipped "
            f"({self.in_row} in a row); the batch held {frames}"
        )
        if self.in_row < self.max_in_row:
            if trainer.is_global_zero:
                log.warning(message)
            return
        path = self.checkpoint_dir / "last.ckpt"
        trainer.save_checkpoint(path)
        raise TrainingError(
            f"{message}. {self.max_in_row} steps in a row had non-finite gradients: training "
            f"stopped, and {path} holds the state before them; check these samples, or lower "
            "optim.lr, and continue with --resume"
        )

    def _frames(self, trainer: L.Trainer) -> str:
        """The batch's samples by their split line or image, as far as the dataset can say."""
        indices = self._batch.get("index") if isinstance(self._batch, dict) else None
        dataset = getattr(trainer.train_dataloader, "dataset", None)
        if indices is None or not hasattr(dataset, "describe"):
            return "(samples unknown)"
        return ", ".join(repr(dataset.describe(int(i))) for i in indices)


class CheckpointOnInterrupt(Callback):
    """Writes ``last.ckpt`` when a fit is stopped by SIGTERM or Ctrl-C."""

    def __init__(self, checkpoint_dir: Path):
        self.path = Path(checkpoint_dir) / "last.ckpt"

    def on_exception(self, trainer: L.Trainer, module, exception: BaseException) -> None:
        if isinstance(exception, (SIGTERMException, KeyboardInterrupt)):
            trainer.save_checkpoint(self.path)
            if trainer.is_global_zero:
                log.warning(
                    f"interrupted at step {trainer.global_step}: {self.path} holds it; "
                    "continue with --resume"
                )


class RandomState(Callback):
    """The random generators' states, kept in checkpoints and restored on resume; and put back
    after each validation, so what validation draws never moves training's stream."""

    def __init__(self):
        self._before_validation: dict[str, Any] | None = None  # the states it started from

    def on_validation_start(self, trainer: L.Trainer, module) -> None:
        self._before_validation = self._current()

    def on_validation_end(self, trainer: L.Trainer, module) -> None:
        if self._before_validation is not None:
            self.load_state_dict(self._before_validation)
            self._before_validation = None

    def state_dict(self) -> dict[str, Any]:
        # a checkpoint written during a validation (an interrupt) holds training's state, the
        # one the validation started from, not what the validation has drawn since
        if self._before_validation is not None:
            return self._before_validation
        return self._current()

    @staticmethod
    def _current() -> dict[str, Any]:
        version, key, gauss = random.getstate()
        state = {"python": (version, list(key), gauss), "torch": torch.get_rng_state()}
        if torch.cuda.is_available() and torch.cuda.is_initialized():
            state["cuda"] = torch.cuda.get_rng_state_all()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        version, key, gauss = state["python"]
        random.setstate((version, tuple(key), gauss))
        torch.set_rng_state(state["torch"])
        if "cuda" in state and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state["cuda"])


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning checkpoints written to a temporary file in their folder, then renamed."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options=None) -> None:
        if storage_options is not None:
            raise TypeError(f"{type(self).__name__} takes no storage_options")
        atomic_write(Path(path), lambda temporary: torch.save(checkpoint, temporary))
