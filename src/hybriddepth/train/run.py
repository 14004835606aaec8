"""One training run: its directory, loggers, checkpoints and network exports, on Lightning."""

from __future__ import annotations

import datetime
import json
import logging
import math
import os
import re
import shutil
import subprocess
import sys
import time
import warnings
import zipfile
from pathlib import Path
from typing import Any

import lightning as L
from lightning.pytorch.callbacks import (
    Callback,
    LearningRateMonitor,
    ModelCheckpoint,
    TQDMProgressBar,
)
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from lightning.pytorch.trainer.states import TrainerFn
from lightning.pytorch.utilities import rank_zero_only
from lightning.pytorch.utilities.exceptions import MisconfigurationException, SIGTERMException

from hybriddepth.checkpoint import (
    DEPTH_FILE,
    POSE_FILE,
    TEACHER_FILE,
    VFI_FILE,
    NetworkCard,
    resolve_network_file,
    save_network,
)
from hybriddepth.config import CoarseConfig, RunConfig, code_revision, config_to_dict, save_config
from hybriddepth.errors import ConfigError, DataError, TrainingError
from hybriddepth.files import atomic_write, out_folder
from hybriddepth.models import is_multi_frame, uses_neighbour_frames
from hybriddepth.models.weights import read_torch_file, shapes, state_mismatch
from hybriddepth.train.data import KittiDataModule
from hybriddepth.train.faults import (
    AtomicCheckpointIO,
    CheckpointOnInterrupt,
    NonFiniteGuard,
    RandomState,
)
from hybriddepth.train.multiframe import MultiFrameDepthTask
from hybriddepth.train.task import SelfSupervisedDepthTask

# Lightning's banners that say nothing to act on: its cloud product, the accelerators a CPU run
# does not have, limits left at 100%, and the stop reason (the run's summary says it).
_QUIET = re.compile(
    r"litlogger|^(GPU|TPU|HPU) available: False|was configured so 100%|^`Trainer\.fit` stopped"
)


def _hide_banners(record: logging.LogRecord) -> bool:
    return not _QUIET.search(record.getMessage())


for _name in ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.rank_zero"):
    logging.getLogger(_name).addFilter(_hide_banners)


class EpochProgressBar(TQDMProgressBar):
    """Lightning's bar, counting epochs from 1 of their total ("Epoch 1/1", not "Epoch 0"),
    without the logger's version number beside the loss."""

    def on_train_epoch_start(self, trainer: L.Trainer, *args) -> None:
        super().on_train_epoch_start(trainer, *args)
        total = trainer.max_epochs if trainer.max_epochs and trainer.max_epochs > 0 else "?"
        self.train_progress_bar.set_description(f"Epoch {trainer.current_epoch + 1}/{total}")

    def get_metrics(self, trainer: L.Trainer, module: L.LightningModule) -> dict[str, Any]:
        metrics = super().get_metrics(trainer, module)
        metrics.pop("v_num", None)
        return metrics


def export_networks(
    directory: Path,
    config: RunConfig,
    depth_net,
    pose_net=None,
    epoch: int = -1,
    step: int = 0,
    teacher=None,
) -> None:
    """Writes ``depth_net.safetensors`` (and ``pose_net.safetensors``, and a multi-frame net's
    ``teacher_net.safetensors``) into ``directory``, each with its registry name and options, the
    training resolution, depth range and seed."""
    model, data = config.model, config.data
    common = dict(
        height=data.height,
        width=data.width,
        # stereo in training fixes the baseline: depth x5.4 is metric (Monodepth2's S and M+S)
        scale="metric" if data.stereo else "relative",
        min_depth=model.min_depth,
        max_depth=model.max_depth,
        seed=config.seed,
        epoch=epoch,
        step=step,
    )
    matching = config.multi.num_matching_frames if is_multi_frame(model.depth_net) else None
    nets = [
        (DEPTH_FILE, depth_net, "depth", model.depth_net, model.depth_args, matching),
        (POSE_FILE, pose_net, "pose", model.pose_net, model.pose_args, None),
        (TEACHER_FILE, teacher, "depth", model.teacher_net, model.teacher_args, None),
    ]
    for file, net, kind, name, options, frames in nets:
        if net is not None:
            card = NetworkCard(kind, name, options, matching_frames=frames, **common)
            save_network(directory / file, net, card)


class EpochExport(Callback):
    """Writes a task's network files into ``directory`` at every epoch end, on rank 0, for
    evaluation and inference (the Lightning checkpoints are for resuming): ``export`` says
    which."""

    def __init__(self, directory: Path):
        self.directory = directory

    def on_train_epoch_end(self, trainer: L.Trainer, task: L.LightningModule) -> None:
        if trainer.is_global_zero:
            self.export(trainer, task)

    def export(self, trainer: L.Trainer, task: L.LightningModule) -> None:
        raise NotImplementedError


class ExportNetworks(EpochExport):
    """The depth net, its pose net and a multi-frame net's teacher (``export_networks``)."""

    def export(self, trainer: L.Trainer, task: SelfSupervisedDepthTask) -> None:
        export_networks(
            self.directory,
            task.config,
            task.depth_net,
            task.pose_net,
            trainer.current_epoch,
            trainer.global_step,
            getattr(task, "teacher", None),
        )


# What each command's data root holds, for the message when it is missing.
_DATA_ROOTS = {
    "fine": "KITTI raw root, holding the <date> folders",
    "vfi": "KITTI raw root, holding the <date> folders",
    "coarse": "TuSimple-format root, holding clips/ and the label files",
    "bev": "nuScenes-format root, holding <version>/",
}


def check_inputs(config) -> None:
    """The inputs a run reads, checked before anything is written: the data root itself (not a
    file under it), the KITTI split files, TuSimple label files or nuScenes tables' folder it
    names, and a Mono-ViFI run's interpolators. (A tower pretraining renders its stills.)"""
    if not hasattr(config.data, "data_path"):
        return
    root = Path(config.data.data_path)
    if not root.is_dir():
        state = "a file, not a folder" if root.exists() else "does not exist"
        raise DataError(
            f"data.data_path={root}: the data root itself {state}; give the "
            f"{_DATA_ROOTS[config.stage]} (data.data_path=...)"
        )
    if config.stage in ("fine", "vfi"):
        from hybriddepth.data.kitti import resolve_split

        for key in ("train_split", "val_split"):
            if getattr(config.data, key):
                resolve_split(getattr(config.data, key))
        if config.stage == "fine" and uses_neighbour_frames(config.model.depth_net):
            from hybriddepth.train.monovifi import check_interpolator_path

            for key in ("vfi_from", "test_vfi_from"):
                if getattr(config.vifi, key):
                    check_interpolator_path(getattr(config.vifi, key), f"vifi.{key}")
    elif config.stage == "coarse":
        for key in ("train_labels", "val_labels"):
            for name in getattr(config.data, key):
                if not (root / name).is_file():
                    raise DataError(
                        f"data.{key}: {root / name} not found; name label files (JSON lines) "
                        "relative to data.data_path or absolute"
                    )
    elif config.stage == "bev" and not (root / config.data.version).is_dir():
        raise DataError(
            f"data.version={config.data.version}: no {root / config.data.version} under the data "
            "root; give the tables' folder (v1.0-trainval, v1.0-mini, v1.0-synthetic)"
        )


def start_run(config: RunConfig | CoarseConfig, resume: bool) -> Path | None:
    """Checks the run directory and the inputs, and seeds; returns the checkpoint to resume from
    (None for a fresh run). Nothing in the directory changes until ``record_run``."""
    run_dir = out_folder(config.directory, "run_dir")
    last = run_dir / "checkpoints" / "last.ckpt"
    if resume and not last.is_file():
        raise ConfigError(f"--resume: {last} not found; start the run without --resume")
    if resume and not zipfile.is_zipfile(last):
        raise DataError(
            f"--resume: {last} is not a readable checkpoint (cut off while copied?); copy the "
            "newest checkpoints/epochNN.ckpt over it and resume again"
        )
    if not resume and last.is_file():
        raise ConfigError(
            f"{run_dir} already holds a run; pass --resume to continue it, or set name=... for a new run"
        )
    check_inputs(config)
    L.seed_everything(config.seed, workers=True, verbose=False)
    return last if resume else None


def record_run(config: RunConfig | CoarseConfig, task: L.LightningModule, last: Path | None):
    """Once the task is built: a resumed checkpoint must hold this task's weights (else the run
    directory stays as it was); then the merged ``config.yaml`` and, appended to ``run.json``,
    how this start was made (command line, versions, device, absolute run path)."""
    run_dir = config.directory
    if last is not None:
        _check_resume_fits(last, task, run_dir)
    if rank_zero_only.rank != 0:  # a DDP rank launched as a process of its own: rank 0 writes
        return
    save_config(config, run_dir / "config.yaml")
    record = run_dir / "run.json"
    starts = _earlier_starts(record)
    starts.append(
        {
            "started": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
            "resumed_from": str(last) if last else None,
            "command": sys.argv,
            "cwd": os.getcwd(),
            **environment(),
        }
    )
    text = json.dumps({"run_dir": str(run_dir.resolve()), "starts": starts}, indent=2) + "\n"
    atomic_write(record, lambda tmp: Path(tmp).write_text(text))
    print(f"run directory: {run_dir}  (watch it: tensorboard --logdir {run_dir})", flush=True)


def _earlier_starts(record: Path) -> list:
    """The starts ``run.json`` lists; an unreadable one is kept aside as ``run.json.unreadable``
    (the record begins again) rather than stopping the run."""
    if not record.is_file():
        return []
    try:
        starts = json.loads(record.read_text(encoding="utf-8"))["starts"]
        if isinstance(starts, list):
            return starts
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError):
        pass
    os.replace(record, record.with_name(record.name + ".unreadable"))
    return []


def environment() -> dict[str, Any]:
    """The versions and the device a run depends on, for its record."""
    import platform
    from importlib.metadata import PackageNotFoundError, version

    import torch

    versions = {"python": platform.python_version(), "code_revision": code_revision()}
    for package in ("hybriddepth", "torch", "lightning", "timm", "open_clip_torch", "numpy"):
        try:
            versions[package] = version(package)
        except PackageNotFoundError:
            versions[package] = None
    return {
        "versions": versions,
        "device": {"cuda": torch.version.cuda, "gpus": _gpu_names(), "cpus": os.cpu_count()},
        "host": platform.node(),
    }


def _gpu_names() -> list[str]:
    """The machine's GPUs as nvidia-smi names them; asking torch would start CUDA in this process,
    which Lightning's fork-based DDP then refuses."""
    if shutil.which("nvidia-smi") is None:
        return []
    try:
        listed = subprocess.run(
            ["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
            capture_output=True,
            text=True,
            timeout=20,
            check=True,
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return []
    return [line.strip() for line in listed.splitlines() if line.strip()]


def _check_resume_fits(last: Path, task: L.LightningModule, run_dir: Path) -> None:
    checkpoint = read_torch_file(last)
    state = checkpoint.get("state_dict")
    if not isinstance(state, dict):
        raise DataError(
            f"--resume: {last} holds no state_dict: not a Lightning checkpoint of a hybrid-depth "
            "run; copy the newest checkpoints/epochNN.ckpt over it"
        )
    problem = state_mismatch(shapes(task.state_dict()), shapes(state))
    if problem:
        raise ConfigError(
            f"--resume: {last} holds another architecture than this config builds ({problem}); "
            f"resume with the run's own config (--config {run_dir / 'config.yaml'}), or start a "
            "new run with name=..."
        )
    schedules, warmup = checkpoint.get("lr_schedulers"), task.config.optim.warmup_steps
    if isinstance(schedules, list) and len(schedules) != 1 + bool(warmup):
        had = "with" if len(schedules) > 1 else "without"
        raise ConfigError(
            f"--resume: {last} was trained {had} a warm-up, optim.warmup_steps={warmup} "
            "asks otherwise (Lightning would restore one schedule and restart the other); "
            "resume with the run's own optim.warmup_steps"
        )


def make_trainer(config: RunConfig | CoarseConfig, callbacks: list[Callback]) -> L.Trainer:
    """A Lightning trainer as ``config.trainer`` says, logging and checkpointing into the run
    directory: TensorBoard, CSV, one checkpoint per epoch and ``last.ckpt``, the learning rate;
    with the random state in every checkpoint, non-finite steps skipped and a checkpoint on
    SIGTERM (``hybriddepth.train.faults``)."""
    run_dir, t = config.directory, config.trainer
    for key in ("max_nonfinite_steps", "check_val_every_n_epoch"):
        if getattr(t, key) < 1:
            raise ConfigError(f"trainer.{key}={getattr(t, key)}: give 1 or more")
    every, epochs = t.check_val_every_n_epoch, config.optim.epochs
    if epochs % every and t.max_steps < 0:  # (where max_steps ends the run, nothing is known)
        last = epochs - epochs % every
        what = f"is of epoch{last - 1:02d}.ckpt, not the final weights" if last else "never runs"
        warnings.warn(
            f"trainer.check_val_every_n_epoch={every} does not divide optim.epochs={epochs}: "
            f"the last validation in training (metrics.json's trained) {what}",
            stacklevel=2,
        )
    if not t.gradient_clip_val >= 0 or t.gradient_clip_algorithm not in ("norm", "value"):
        raise ConfigError(
            f"trainer.gradient_clip_val={t.gradient_clip_val}, trainer.gradient_clip_algorithm="
            f"{t.gradient_clip_algorithm!r}: give a value >= 0 (0: no clipping) and norm or value"
        )
    checkpoints = run_dir / "checkpoints"
    try:
        return _trainer(config, callbacks, checkpoints)
    except (ValueError, TypeError, MisconfigurationException) as err:  # Lightning's own checks
        raise ConfigError(f"trainer.* settings {vars(t)}: {err}") from err


def _trainer(config: RunConfig | CoarseConfig, callbacks: list[Callback], checkpoints: Path):
    run_dir, t = config.directory, config.trainer
    return L.Trainer(
        default_root_dir=run_dir,
        max_epochs=config.optim.epochs,
        max_steps=t.max_steps,
        accelerator=t.accelerator,
        devices=t.devices,
        num_nodes=t.num_nodes,
        strategy=t.strategy,
        precision=t.precision,
        limit_train_batches=t.limit_train_batches,
        limit_val_batches=t.limit_val_batches,
        check_val_every_n_epoch=t.check_val_every_n_epoch,
        log_every_n_steps=t.log_every_n_steps,
        gradient_clip_val=t.gradient_clip_val or None,
        gradient_clip_algorithm=t.gradient_clip_algorithm,
        enable_progress_bar=t.progress_bar,
        enable_model_summary=t.progress_bar,
        num_sanity_val_steps=0,
        plugins=[AtomicCheckpointIO()],
        logger=[
            TensorBoardLogger(run_dir, name="tensorboard", version=""),
            CSVLogger(run_dir, name="csv"),  # a version_N folder per (re)start keeps every row
        ],
        callbacks=[
            ModelCheckpoint(
                dirpath=checkpoints,
                filename="epoch{epoch:02d}",
                auto_insert_metric_name=False,
                save_last=True,
                save_top_k=-1,
                every_n_epochs=1,
                save_on_train_epoch_end=True,  # every epoch, validated or not
            ),
            LearningRateMonitor(),  # each schedule at its own interval (OneCycle: every step)
            RandomState(),
            NonFiniteGuard(checkpoints, t.max_nonfinite_steps),
            CheckpointOnInterrupt(checkpoints),
            *([EpochProgressBar()] if t.progress_bar else []),
            *callbacks,
        ],
    )


def train(config: RunConfig, resume: bool = False) -> Path:
    """Trains as ``config`` says and returns the run directory.

    The directory receives ``config.yaml`` (merged, with the code revision), ``tensorboard/`` and
    ``csv/`` logs, ``checkpoints/`` (Lightning, one per epoch plus ``last.ckpt``) and the exported
    ``depth_net.safetensors`` / ``pose_net.safetensors``. ``resume`` continues from ``last.ckpt``.
    """
    last = start_run(config, resume)
    task = task_class(config.model.depth_net)(config_to_dict(config))
    trainer = make_trainer(config, [ExportNetworks(config.directory)])
    datamodule = KittiDataModule(config.data, task.loaded_ids, task.optional_frames)
    if isinstance(task, MultiFrameDepthTask):
        task.refuse_plain_ddp(trainer)  # before DDP starts its processes
    record_run(config, task, last)
    if uses_neighbour_frames(config.model.depth_net) and trainer.is_global_zero:
        copy_test_interpolator(config, config.directory)
    fit(trainer, task, datamodule, last)
    return config.directory


def task_class(depth_net: str) -> type[L.LightningModule]:
    """The task that trains ``depth_net``: ManyDepth's, Mono-ViFI's or the single-frame one."""
    if is_multi_frame(depth_net):
        return MultiFrameDepthTask
    if uses_neighbour_frames(depth_net):
        from hybriddepth.train.monovifi import MonoViFiTask

        return MonoViFiTask
    return SelfSupervisedDepthTask


def copy_test_interpolator(config: RunConfig, directory: Path) -> None:
    """A Mono-ViFI run's ``vfi_net.safetensors`` in ``directory``: the interpolator its
    evaluation and inference run (``vifi.test_vfi_from``, else the frozen one of training),
    frozen, so copied once."""
    from hybriddepth.train.monovifi import load_interpolator

    vifi = config.vifi
    key = "vifi.test_vfi_from" if vifi.test_vfi_from else "vifi.vfi_from"
    load_interpolator(vifi.test_vfi_from or vifi.vfi_from, key)  # checked before it lands
    source = resolve_network_file(vifi.test_vfi_from or vifi.vfi_from, kind="vfi")
    target = directory / VFI_FILE
    atomic_write(target, lambda tmp: shutil.copyfile(source, tmp))


def fit(trainer: L.Trainer, task: L.LightningModule, datamodule, last: Path | None) -> None:
    """``trainer.fit`` from ``last`` (None: from scratch), checkpoints loaded with weights only; a
    stop by SIGTERM (its checkpoint written) becomes a ``TrainingError`` saying how to go on."""
    start = time.perf_counter()
    try:
        trainer.fit(
            task, datamodule=datamodule, ckpt_path=str(last) if last else None, weights_only=True
        )
        if trainer.is_global_zero:
            print(summarise(trainer, Path(trainer.default_root_dir), time.perf_counter() - start))
    except SIGTERMException as stop:  # a SystemExit too: caught first
        raise TrainingError(
            f"stopped by SIGTERM at step {trainer.global_step}; "
            f"{trainer.default_root_dir}/checkpoints/last.ckpt holds it: continue with --resume"
        ) from stop
    except SystemExit:
        if trainer.interrupted:  # Lightning ends a Ctrl-C with exit(1) after its checkpoint
            raise KeyboardInterrupt from None
        raise


def fit_measured(
    trainer: L.Trainer, task: L.LightningModule, datamodule, last: Path | None, validates: bool
) -> tuple[dict, dict]:
    """``fit``, with the task's held-out metrics (its ``val_metrics``) before and after training
    in the run's ``metrics.json`` as ``{"untrained": ..., "trained": ...}`` (None where not
    finite: unmeasured; see ``MetricsRecord``); a resumed run keeps those measured at its start.
    ``validates``: whether the run has held-out data. Returns ``(before, after)`` as recorded."""
    record = Path(trainer.default_root_dir) / METRICS_FILE
    if trainer.is_global_zero and (last is None or not record.is_file()):
        write_metrics_record(record, {"untrained": {}, "trained": {}})
    trainer.callbacks.append(MetricsRecord(record))
    if validates and last is None:
        trainer.validate(task, datamodule=datamodule, verbose=False)
    fit(trainer, task, datamodule, last)
    measured = read_metrics_record(record)
    return measured["untrained"], measured["trained"]


METRICS_FILE = "metrics.json"


class MetricsRecord(Callback):
    """Writes the task's ``val_metrics`` into ``path`` at the end of each validation, on rank 0
    and in the process that ran it (under ``ddp_spawn`` a spawned one, whose task the caller's
    never sees): a validation before training as ``"untrained"``, one in training as
    ``"trained"`` (the latest wins)."""

    def __init__(self, path: Path):
        self.path = path

    def on_validation_end(self, trainer: L.Trainer, task: L.LightningModule) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero:
            return
        measured = read_metrics_record(self.path)
        key = "trained" if trainer.state.fn == TrainerFn.FITTING else "untrained"
        measured[key] = finite_metrics(task.val_metrics)
        write_metrics_record(self.path, measured)


def read_metrics_record(path: Path) -> dict[str, dict]:
    """``metrics.json`` as ``MetricsRecord`` writes it (both keys empty where it is missing)."""
    if not path.is_file():
        return {"untrained": {}, "trained": {}}
    return json.loads(path.read_text())


def write_metrics_record(path: Path, measured: dict[str, dict]) -> None:
    text = json.dumps(measured, indent=2) + "\n"
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def measured_cell(value: float | None, spec: str = ".3f") -> str:
    """A table cell for a metric: ``value`` formatted, or "-" where it was not measured."""
    return "-" if value is None else format(value, spec)


def finite_metrics(metrics: dict[str, float | None]) -> dict[str, float | None]:
    """JSON-safe metrics: None for NaN and infinities."""
    return {k: (v if v is not None and math.isfinite(v) else None) for k, v in metrics.items()}


def summarise(trainer: L.Trainer, run_dir: Path, seconds: float) -> str:
    """What a finished run did, written to ``summary.json`` and returned as lines to print:
    where it is, how long it took, its last training loss and validation metrics."""
    logged = {k: float(v) for k, v in trainer.callback_metrics.items() if v.numel() == 1}
    train_loss = logged.get("train/loss_step", logged.get("train/loss"))
    validation = {k.removeprefix("val/"): v for k, v in logged.items() if k.startswith("val/")}
    summary = {
        "run_dir": str(run_dir.resolve()),
        "epochs": trainer.current_epoch,
        "steps": trainer.global_step,
        "seconds": round(seconds, 1),
        "train_loss": train_loss,
        "validation": validation,
    }
    text = json.dumps(summary, indent=2) + "\n"
    atomic_write(run_dir / "summary.json", lambda tmp: Path(tmp).write_text(text))
    took = str(datetime.timedelta(seconds=round(seconds)))
    epochs = f"{trainer.current_epoch} epoch{'s' * (trainer.current_epoch != 1)}"
    lines = [f"trained {epochs}, {trainer.global_step} steps in {took}: {run_dir.resolve()}"]
    if train_loss is not None:
        lines.append(f"  last training loss  {train_loss:.4f}")
    if validation:
        shown = ", ".join(f"{k} {v:.4f}" for k, v in sorted(validation.items()))
        lines.append(f"  validation          {shown}")
    return "\n".join(lines)
