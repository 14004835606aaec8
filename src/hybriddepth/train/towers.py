"""``hybrid-depth pretrain-towers``: the towers of the demo's nets pretrained on stills of the
procedural world, with no depth, pose or distance signal.

- **clip**: the tiny CLIP of ``hybrid_tiny``, image and text towers, trained with open_clip's
  contrastive loss on stills and their captions (``hybriddepth.data.synthetic.stills``),
  tokenised by open_clip's tokenizer.
- **dino**: ``hybrid_tiny``'s ViT by DINOv2-style self-distillation: a student and its EMA
  teacher, each with projection heads onto prototypes; the teacher's outputs centred
  (Sinkhorn-Knopp, as DINOv2's; or DINO's running mean) and sharpened (a lower temperature);
  two global crops for the teacher, those and local crops for the student; DINO's image-level
  term and iBOT's masked-patch term.
- **resnet**: Monodepth2's ResNet-18 trained as ImageNet trains it, on image-level labels: the
  classes present in each random crop (multi-label, from the world's label maps).

The run directory holds the merged config, logs and checkpoints (resumable), and at the end the
tower's ``tower.safetensors`` (float16, the shipped form; ``tower_fp32.safetensors`` beside it)
and its ``card.json``: the command,
seeds, stills, steps, time, code revision and the probes (``hybriddepth.eval.probes``) of the
float16 tower, the float32 one and the same tower at random initialisation.
"""

from __future__ import annotations

import copy
import datetime
import hashlib
import json
import math
import platform
import sys
import time
from pathlib import Path
from typing import Any

import lightning as L
import safetensors.torch
import torch
import torch.nn.functional as F
from open_clip.loss import ClipLoss
from torch import nn
from torch.utils.data import DataLoader, Dataset
from torchvision.ops import roi_align

from hybriddepth.config import (
    ProbeConfig,
    TowersConfig,
    code_revision,
    config_from_dict,
    config_to_dict,
)
from hybriddepth.data.synthetic.stills import Stills, render_stills
from hybriddepth.errors import ConfigError, check_choice, check_number
from hybriddepth.files import atomic_write
from hybriddepth.models.towers.clip import _tokenizer
from hybriddepth.models.towers.world import TOWERS
from hybriddepth.models.towers.world.build import (
    WORLD_CLASSES,
    clip_image_embedding,
    pretraining_model,
    resnet_input,
)
from hybriddepth.train.run import fit, make_trainer, record_run, start_run
from hybriddepth.train.task import build_optimizers, check_optim, schedule_steps

TOWER_FILE, CARD_FILE = "tower.safetensors", "card.json"
PRESENT_SHARE = 0.01  # a class covering this share of a crop is one of its labels
RESNET_CROP = (96, 192)  # (H, W) of the ResNet's training crops
RESNET_SCALE, RESNET_RATIO = (0.25, 1.0), (1.5, 4.5)  # crop area share, width / height


def check_probe_config(probe: ProbeConfig) -> None:
    """Stops on held-out stills the probes cannot run on, naming the key."""
    for key in ("scenes", "frames"):
        check_number(
            f"probe.{key}", getattr(probe, key), lambda v: v >= 1 and v == int(v), "1 or more"
        )
    if probe.scenes < 2:
        raise ConfigError("probe.scenes must be 2 or more: half fit the probe, half score it")


def check_towers_config(config: TowersConfig) -> None:
    """Stops on a value no pretraining can run with, naming the key."""
    check_choice("tower", config.tower, TOWERS)
    check_optim(config.optim)
    for key, value in (
        ("batch_size", config.batch_size),
        ("data.scenes", config.data.scenes),
        ("data.frames", config.data.frames),
        ("data.workers", config.data.workers),
    ):
        check_number(key, value, lambda v: v >= 1 and v == int(v), "a whole number, 1 or more")
    check_probe_config(config.probe)
    d = config.dino
    for key in ("global_crops", "local_size"):
        size = getattr(d, key)
        if len(size) != 2 or not all(v >= 1 for v in size):
            raise ConfigError(f"dino.{key}={size}: give [height, width] in pixels")
    for key in ("global_scale", "local_scale", "mask_ratio"):
        low_high = getattr(d, key)
        if len(low_high) != 2 or not 0 <= low_high[0] <= low_high[1] <= 1:
            raise ConfigError(f"dino.{key}={low_high}: give [low, high] with 0 <= low <= high <= 1")
    for key in ("teacher_temperature", "student_temperature"):
        check_number(f"dino.{key}", getattr(d, key), lambda v: v > 0, "a positive temperature")
    if config.tower == "dino" and config.batch_size < 2:
        raise ConfigError("batch_size=1: the DINO heads' batch norm needs 2 stills or more")
    if config.data.seed == config.probe.seed:
        raise ConfigError(
            f"data.seed and probe.seed are both {config.data.seed}: the probes must score "
            "stills the tower never saw; give them different seeds"
        )
    if config.data.width % 32 or config.data.height % 32:
        raise ConfigError(
            f"data.width={config.data.width}, data.height={config.data.height}: give multiples "
            "of 32 (the towers' coarsest stride)"
        )
    if config.data.scenes * config.data.frames < config.batch_size:
        raise ConfigError(
            f"{config.data.scenes} scenes x {config.data.frames} stills are fewer than "
            f"batch_size={config.batch_size}; draw more scenes or take smaller batches"
        )


class StillsDataset(Dataset):
    """Stills as [0, 1] images (3, H, W), label maps (H, W) and caption tokens (77,)."""

    def __init__(self, stills: Stills, tokens: torch.Tensor | None):
        self.stills, self.tokens = stills, tokens

    def __len__(self) -> int:
        return len(self.stills)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        item = {
            "image": torch.from_numpy(self.stills.images[index]).permute(2, 0, 1).float() / 255,
            "labels": torch.from_numpy(self.stills.labels[index]).long(),
        }
        if self.tokens is not None:
            item["tokens"] = self.tokens[index]
        return item


class StillsDataModule(L.LightningDataModule):
    """The pretraining's stills, rendered in memory when the run starts (the same every start)."""

    def __init__(self, config: TowersConfig):
        super().__init__()
        self.config = config

    def setup(self, stage: str | None = None) -> None:
        if hasattr(self, "train_set"):
            return
        d = self.config.data
        stills = render_stills(
            d.seed,
            d.scenes,
            d.frames,
            d.width,
            d.height,
            d.workers,
            self.config.trainer.progress_bar,
        )
        tokens = _tokenizer(77)(stills.captions) if self.config.tower == "clip" else None
        self.train_set = StillsDataset(stills, tokens)

    def train_dataloader(self) -> DataLoader:
        return DataLoader(
            self.train_set, batch_size=self.config.batch_size, shuffle=True, drop_last=True
        )


def random_boxes(
    batch: int, height: int, width: int, scale: tuple[float, float], ratio: tuple[float, float]
) -> torch.Tensor:
    """``batch`` crop boxes (x0, y0, x1, y1) in pixels, each of a share ``scale`` of the image's
    area and a width / height in ``ratio`` (log-uniform), clipped to the image, placed
    uniformly (torchvision's RandomResizedCrop draws, vectorised)."""
    area = height * width * torch.empty(batch).uniform_(*scale)
    log_ratio = torch.empty(batch).uniform_(math.log(ratio[0]), math.log(ratio[1]))
    aspect = log_ratio.exp()
    w = (area * aspect).sqrt().clamp(8, width)
    h = (area / aspect).sqrt().clamp(8, height)
    x0 = torch.rand(batch) * (width - w)
    y0 = torch.rand(batch) * (height - h)
    return torch.stack([x0, y0, x0 + w, y0 + h], dim=1)


def crop(images: torch.Tensor, boxes: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Each image's box resampled (bilinear, area-averaged) to ``size``."""
    indexed = torch.cat([torch.arange(len(boxes), dtype=boxes.dtype)[:, None], boxes], dim=1)
    return roi_align(images, indexed.to(images), size, spatial_scale=1.0, aligned=True)


def present_in_boxes(labels: torch.Tensor, boxes: torch.Tensor, classes: int) -> torch.Tensor:
    """(B, classes) multi-hot: the classes covering ``PRESENT_SHARE`` of each box of the label
    maps (B, H, W)."""
    present = torch.zeros(len(labels), classes, device=labels.device)
    for i, (x0, y0, x1, y1) in enumerate(boxes.tolist()):
        region = labels[
            i, int(y0) : max(int(y0) + 1, round(y1)), int(x0) : max(int(x0) + 1, round(x1))
        ]
        counts = torch.bincount(region.flatten(), minlength=classes)[:classes].float()
        present[i] = (counts >= PRESENT_SHARE * region.numel()).float()
    return present


def flip_half(images: torch.Tensor) -> torch.Tensor:
    """Half the images (at random) mirrored left to right."""
    flip = (torch.rand(len(images)) < 0.5).to(images.device)
    return torch.where(flip[:, None, None, None], images.flip(-1), images)


def colour_jitter(
    images: torch.Tensor, strength: float = 0.3, grey_share: float = 0.2
) -> torch.Tensor:
    """Random brightness, contrast and saturation per image (factors in 1 +- ``strength``, in
    that order), and a share ``grey_share`` of the images turned grey. The draws are made on
    the CPU, so that a run draws the same on every device."""
    n = len(images)

    def factor() -> torch.Tensor:
        return (1 + strength * (2 * torch.rand(n, 1, 1, 1) - 1)).to(images)

    images = images * factor()
    mean = images.mean((1, 2, 3), keepdim=True)
    images = (images - mean) * factor() + mean
    grey = images.mean(1, keepdim=True)
    images = grey + (images - grey) * factor()
    to_grey = (torch.rand(n, 1, 1, 1) < grey_share).to(images)
    images = images * (1 - to_grey) + images.mean(1, keepdim=True) * to_grey
    return images.clamp(0, 1)


class TowerTask(L.LightningModule):
    """A tower's pretraining; ``model`` is what it trains, ``tower_state`` what it ships."""

    def __init__(self, config: dict[str, Any]):
        super().__init__()
        self.save_hyperparameters({"config": config})
        self.config = config_from_dict(config, TowersConfig)
        check_towers_config(self.config)
        self.model = pretraining_model(self.config.tower)

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        raise NotImplementedError

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        loss = self.loss(batch)
        self.log("train/loss", loss, prog_bar=True, on_step=True, on_epoch=True)
        return loss

    def configure_optimizers(self):
        return build_optimizers(
            self.parameters(), self.config.optim, total_steps=schedule_steps(self)
        )

    def tower_state(self) -> dict[str, torch.Tensor]:
        """The weights the tower file holds: what ``clip_weights`` / ``dino_weights`` /
        ``pretrained`` load."""
        return {k: v.detach().clone() for k, v in self.model.state_dict().items()}


class ClipTask(TowerTask):
    """Contrastive image-caption training (open_clip's ``ClipLoss``, its learnable scale)."""

    def __init__(self, config: dict[str, Any]):
        super().__init__(config)
        self.criterion = ClipLoss()

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        images = colour_jitter(
            batch["image"], strength=0.1, grey_share=0.0
        )  # captions name colours
        image = F.normalize(clip_image_embedding(self.model, images), dim=-1)
        text = F.normalize(self.model.encode_text(batch["tokens"]), dim=-1)
        scale = self.model.logit_scale.exp().clamp(max=100)
        self.log("train/logit_scale", scale, on_step=True)
        return self.criterion(image, text, scale)


class DinoHead(nn.Module):
    """DINO's projection head: an MLP to a bottleneck (with batch norm, DINO's ``use_bn``: a
    tiny tower's outputs differ little from still to still at first, and the norm spreads
    them), L2-normalised, then cosine logits against ``prototypes`` unit vectors (DINO's
    weight-normalised last layer, its norm fixed to 1)."""

    def __init__(self, channels: int, hidden: int, bottleneck: int, prototypes: int):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(channels, hidden),
            nn.BatchNorm1d(hidden),
            nn.GELU(),
            nn.Linear(hidden, hidden),
            nn.BatchNorm1d(hidden),
            nn.GELU(),
            nn.Linear(hidden, bottleneck),
        )
        self.prototypes = nn.Parameter(torch.randn(prototypes, bottleneck) * 0.02)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(F.normalize(self.mlp(x), dim=-1), F.normalize(self.prototypes, dim=-1))


@torch.no_grad()
def sinkhorn(logits: torch.Tensor, temperature: float, iterations: int = 3) -> torch.Tensor:
    """DINOv2's teacher targets: ``softmax(logits / temperature)`` (B, K) balanced by
    Sinkhorn-Knopp so that every prototype takes an equal share of the batch; rows sum to 1."""
    q = torch.exp((logits - logits.max()) / temperature).T  # (K, B)
    q = q / q.sum()
    k, b = q.shape
    for _ in range(iterations):
        q = q / q.sum(1, keepdim=True) / k
        q = q / q.sum(0, keepdim=True) / b
    return (q * b).T


class DinoTask(TowerTask):
    """Self-distillation with no labels: DINO's image-level term and iBOT's masked-patch term
    (``loss``)."""

    def __init__(self, config: dict[str, Any]):
        super().__init__(config)
        d = self.config.dino
        check_number("dino.teacher_momentum", d.teacher_momentum, lambda v: 0 <= v < 1, "in [0, 1)")
        check_choice("dino.centring", d.centring, ("sinkhorn", "ema"))
        channels = self.model.channels[-1]
        self.head = DinoHead(channels, d.head_hidden, d.head_bottleneck, d.prototypes)
        self.patch_head = DinoHead(channels, d.head_hidden, d.head_bottleneck, d.prototypes)
        self.mask_token = nn.Parameter(torch.zeros(channels))
        self.teacher = copy.deepcopy(self.student())
        self.teacher.requires_grad_(False)
        self.register_buffer("center", torch.zeros(1, d.prototypes))
        self.register_buffer("patch_center", torch.zeros(1, d.prototypes))

    def student(self) -> nn.ModuleDict:
        """What the teacher averages: the tower and both heads."""
        return nn.ModuleDict({"tower": self.model, "head": self.head, "patch": self.patch_head})

    def targets(self, logits: torch.Tensor, center: torch.Tensor) -> torch.Tensor:
        """The teacher's centred and sharpened distributions of ``logits`` (N, K)."""
        d = self.config.dino
        if d.centring == "sinkhorn":
            return sinkhorn(logits, d.teacher_temperature)
        targets = F.softmax((logits - center) / d.teacher_temperature, dim=-1)
        center.mul_(d.center_momentum).add_(
            logits.mean(0, keepdim=True), alpha=1 - d.center_momentum
        )
        return targets

    def _views(self, images: torch.Tensor) -> list[torch.Tensor]:
        """Two global crops, then the local ones, each flipped and coloured at random."""
        d = self.config.dino
        n, _, height, width = images.shape
        views = []
        for size, scale, count in (
            (d.global_crops, d.global_scale, 2),
            (d.local_size, d.local_scale, d.local_crops),
        ):
            ratio = size[1] / size[0]
            for _ in range(count):
                boxes = random_boxes(n, height, width, tuple(scale), (ratio / 1.5, ratio * 1.5))
                view = flip_half(crop(images, boxes, tuple(size)))
                views.append(colour_jitter(view, d.colour_jitter, grey_share=0.0))
        return views

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """DINO's image-level term on every (global view, other view) pair, plus iBOT's
        masked-patch term on the global views: the student, with a share ``dino.mask_ratio``
        of its patches masked, predicts the teacher's assignment of each masked patch.

        The image-level token is the mean of the last block's patch tokens: DINO heads the
        class token, but DINOv2's LayerScale starts every block at 1e-5, so at initialisation
        the class token does not depend on the image (std 1.5e-6 across stills, against 0.11
        for the patch tokens' mean) and the distillation has nothing to start from."""
        d = self.config.dino
        views = self._views(batch["image"])
        teacher, student = self.teacher, self.student()
        with torch.no_grad():
            teacher["tower"].eval()  # the heads' batch norm on the batch, as the student's
            taught = [teacher["tower"].tokens(v)[0][-1][:, 1:] for v in views[:2]]
            image_targets = [self.targets(teacher["head"](t.mean(1)), self.center) for t in taught]
            patch_targets = [
                self.targets(teacher["patch"](t.flatten(0, 1)), self.patch_center) for t in taught
            ]
        image_terms, patch_terms = [], []
        for j, view in enumerate(views):
            masked = None
            if j < 2:
                grid = [s // self.model.patch_size for s in self.model.input_size(*view.shape[-2:])]
                ratio = torch.empty(len(view), 1, 1).uniform_(*d.mask_ratio)
                masked = (torch.rand(len(view), *grid) < ratio).to(view.device)
            tokens = self.model.tokens(view, masked, self.mask_token)[0][-1][:, 1:]
            logits = student["head"](tokens.mean(1)) / d.student_temperature
            image_terms += [
                -(target * F.log_softmax(logits, -1)).sum(-1).mean()
                for i, target in enumerate(image_targets)
                if i != j
            ]
            if masked is not None and masked.any():
                flat = masked.flatten()
                patch_logits = student["patch"](tokens.flatten(0, 1)[flat]) / d.student_temperature
                patch_terms.append(
                    -(patch_targets[j][flat] * F.log_softmax(patch_logits, -1)).sum(-1).mean()
                )
        image_loss = torch.stack(image_terms).mean()
        patch_loss = torch.stack(patch_terms).mean() if patch_terms else image_loss.new_zeros(())
        self.log("train/image_loss", image_loss, on_step=True)
        self.log("train/patch_loss", patch_loss, on_step=True)
        return image_loss + d.patch_weight * patch_loss

    def on_before_optimizer_step(self, optimizer) -> None:
        """The prototypes stay as drawn for the first ``dino.freeze_prototypes_epochs`` (DINO's
        ``freeze_last_layer``): moving them early lets the student collapse onto one."""
        if self.current_epoch < self.config.dino.freeze_prototypes_epochs:
            self.head.prototypes.grad = self.patch_head.prototypes.grad = None

    def on_train_batch_end(self, outputs, batch, batch_idx: int) -> None:
        """The teacher follows the student: an EMA whose momentum rises to 1 on a cosine."""
        total = max(1, int(self.trainer.estimated_stepping_batches))
        start = self.config.dino.teacher_momentum
        momentum = (
            1 - (1 - start) * (math.cos(math.pi * min(1.0, self.global_step / total)) + 1) / 2
        )
        self.update_teacher(momentum)
        self.log("train/teacher_momentum", momentum, on_step=True)

    @torch.no_grad()
    def update_teacher(self, momentum: float) -> None:
        """teacher = momentum * teacher + (1 - momentum) * student, parameter by parameter."""
        for t, s in zip(self.teacher.parameters(), self.student().parameters(), strict=True):
            t.mul_(momentum).add_(s.detach(), alpha=1 - momentum)

    def tower_state(self) -> dict[str, torch.Tensor]:
        """The teacher's tower, as DINO and DINOv2 release it."""
        return {k: v.detach().clone() for k, v in self.teacher["tower"].model.state_dict().items()}


class ResnetTask(TowerTask):
    """Multi-label classification of random crops: the classes present in each."""

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        images, labels = batch["image"], batch["labels"]
        boxes = random_boxes(len(images), *images.shape[-2:], RESNET_SCALE, RESNET_RATIO)
        targets = present_in_boxes(labels, boxes, len(WORLD_CLASSES)).to(images)
        crops = flip_half(colour_jitter(crop(images, boxes, RESNET_CROP)))
        logits = self.model(resnet_input(crops))
        return F.binary_cross_entropy_with_logits(logits, targets)


TASKS = {"clip": ClipTask, "dino": DinoTask, "resnet": ResnetTask}


def save_tower(path: Path, state: dict[str, torch.Tensor], half: bool = True) -> None:
    """The tower's weights as safetensors: in float16 as the package ships them (``half``;
    integer buffers, such as BatchNorm's step count, as they are), else as trained."""
    kept = {
        k: (v.half() if half and v.is_floating_point() else v).contiguous()
        for k, v in state.items()
    }
    atomic_write(path, lambda tmp: safetensors.torch.save_file(kept, tmp))


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def pretrain_tower(config: TowersConfig, resume: bool = False) -> Path:
    """Pretrains ``config.tower`` as ``config`` says (see the module); returns the run
    directory, which holds ``tower.safetensors`` and ``card.json`` at the end."""
    from hybriddepth.eval.probes import probe_tower

    check_towers_config(config)
    last = start_run(config, resume)
    run_dir = config.directory
    task = TASKS[config.tower](config_to_dict(config))
    trainer = make_trainer(config, [])
    record_run(config, task, last)
    revision = code_revision()  # of the code that trains, not of a tree edited meanwhile
    start = time.perf_counter()
    fit(trainer, task, StillsDataModule(config), last)
    seconds = time.perf_counter() - start
    if not trainer.is_global_zero:
        return run_dir
    state = task.tower_state()
    full = run_dir / "tower_fp32.safetensors"
    save_tower(full, state, half=False)
    save_tower(run_dir / TOWER_FILE, state)
    probes = {
        "pretrained": probe_tower(config.tower, run_dir / TOWER_FILE, config.probe),
        "pretrained_fp32": probe_tower(config.tower, full, config.probe),
        "random": probe_tower(config.tower, None, config.probe),
    }
    card = tower_card(config, trainer, run_dir / TOWER_FILE, seconds, probes, revision, last)
    text = json.dumps(card, indent=2) + "\n"
    atomic_write(run_dir / CARD_FILE, lambda tmp: Path(tmp).write_text(text))
    print(format_card(card))
    return run_dir


def tower_card(
    config: TowersConfig,
    trainer: L.Trainer,
    path: Path,
    seconds: float,
    probes: dict[str, dict],
    revision: str,
    resumed_from: Path | None,
) -> dict[str, Any]:
    """What a shipped tower's card holds (``hybriddepth.models.towers.world``)."""
    state = safetensors.torch.load_file(str(path))
    d = config.data
    return {
        "tower": config.tower,
        "command": f"hybrid-depth pretrain-towers {config.tower} --out {config.directory}",
        "overrides": [a for a in sys.argv if "=" in a and not a.startswith("-")],
        "seed": config.seed,
        "stills": {
            "seed": d.seed,
            "scenes": d.scenes,
            "frames_per_scene": d.frames,
            "size": [d.height, d.width],
        },
        "probe_stills": {
            "seed": config.probe.seed,
            "scenes": config.probe.scenes,
            "frames_per_scene": config.probe.frames,
        },
        "steps": trainer.global_step,
        "epochs": trainer.current_epoch,
        "batch_size": config.batch_size,
        "seconds": round(seconds, 1),
        "resumed": resumed_from is not None,
        "machine": f"{platform.machine()}, {torch.get_num_threads()} threads, torch {torch.__version__}",
        "date": datetime.date.today().isoformat(),
        "revision": revision,
        "file": {
            "sha256": sha256(path),
            "dtype": "float16",
            "tensors": len(state),
            "parameters": sum(v.numel() for v in state.values()),
        },
        "probes": probes,
    }


def format_card(card: dict[str, Any]) -> str:
    """The end-of-run summary: steps, time and the probes beside the random tower's."""
    lines = [
        f"pretrained {card['tower']}: {card['steps']} steps in "
        f"{datetime.timedelta(seconds=round(card['seconds']))}",
        f"  {'probe':28}{'float16':>10}{'float32':>10}{'random':>10}",
    ]
    p = card["probes"]
    for key in p["pretrained"]:
        lines.append(
            f"  {key:28}{p['pretrained'][key]:>10.3f}{p['pretrained_fp32'][key]:>10.3f}"
            f"{p['random'][key]:>10.3f}"
        )
    return "\n".join(lines)
