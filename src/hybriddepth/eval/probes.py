"""Probes of what a tower learned (``hybrid-depth probe-towers``), on held-out stills of the
procedural world (``ProbeConfig``: a stream of scenes neither a pretraining nor the demo sees).

- **Segmentation**: a linear probe of the tower's patch features on the label maps. The feature
  maps a depth net reads (all of them) are resampled to the grid of stride 16 and stacked; each
  cell's label is the class covering most of its 16x16 pixels. A ridge regression onto the
  one-hot labels (closed form, features standardised on the fitting stills, ``RIDGE``) is fitted
  on the first half of the scenes' stills and scored on the second half: the mean IoU over the
  classes either side holds.
- **Retrieval** (CLIP): each held-out still's caption among those of the first 100 held-out
  stills, ranked by cosine similarity of the image and text embeddings: top-1 and top-5 hit
  rates, a hit being a caption of the same text (two stills may share one).
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from hybriddepth.config import ProbeConfig
from hybriddepth.data.synthetic.stills import Stills, render_stills
from hybriddepth.models.towers.clip import ClipVisualTower, _tokenizer, create_clip
from hybriddepth.models.towers.world import WORLD
from hybriddepth.models.towers.world.build import (
    WORLD_CLASSES,
    clip_image_embedding,
    feature_tower,
)

STRIDE = 16  # the probe's grid
RIDGE = 1e-2  # ridge penalty on standardised features, per sample
RETRIEVAL_POOL = 100  # captions each still's is ranked among
_BATCH = 25


@functools.lru_cache(maxsize=2)
def probe_stills(seed: int, scenes: int, frames: int, width: int = 320, height: int = 96):
    """The probe's stills: (fitting half, scoring half), split by scene."""
    stills = render_stills(seed, scenes, frames, width, height, workers=2)
    fit = stills.scenes < scenes // 2
    return stills.subset(fit), stills.subset(~fit)


def images_of(stills: Stills) -> torch.Tensor:
    return torch.from_numpy(stills.images).permute(0, 3, 1, 2).float() / 255


@torch.no_grad()
def feature_grid(tower: torch.nn.Module, images: torch.Tensor) -> torch.Tensor:
    """[0, 1] images (B, 3, H, W) -> the tower's maps resampled to the stride-16 grid and
    stacked: (B, D, H / 16, W / 16)."""
    size = (images.shape[-2] // STRIDE, images.shape[-1] // STRIDE)
    out = []
    for start in range(0, len(images), _BATCH):
        maps = tower(images[start : start + _BATCH])
        out.append(
            torch.cat(
                [F.interpolate(m, size=size, mode="bilinear", antialias=True) for m in maps], 1
            )
        )
    return torch.cat(out)


def cell_labels(labels: np.ndarray, classes: int) -> np.ndarray:
    """Label maps (B, H, W) -> (B, H / 16, W / 16): the class covering most of each cell
    (the lowest id on a tie)."""
    b, h, w = labels.shape
    cells = labels.reshape(b, h // STRIDE, STRIDE, w // STRIDE, STRIDE).transpose(0, 1, 3, 2, 4)
    counts = (cells.reshape(*cells.shape[:3], -1)[..., None] == np.arange(classes)).sum(-2)
    return counts.argmax(-1)


def ridge_fit(x: torch.Tensor, y: torch.Tensor, classes: int, ridge: float = RIDGE):
    """A linear classifier of samples ``x`` (N, D) with labels ``y`` (N,): features
    standardised, then the ridge regression onto one-hot labels, in closed form. Returns
    (mean, std, weight (D, classes), bias (classes,))."""
    x = x.double()
    mean, std = x.mean(0), x.std(0).clamp_min(1e-6)
    z = (x - mean) / std
    target = F.one_hot(y, classes).double()
    offset = target.mean(0)
    n, d = z.shape
    gram = z.T @ z / n + ridge * torch.eye(d, dtype=z.dtype)
    weight = torch.linalg.solve(gram, z.T @ (target - offset) / n)
    return mean, std, weight, offset


def ridge_predict(model, x: torch.Tensor) -> torch.Tensor:
    mean, std, weight, bias = model
    return (((x.double() - mean) / std) @ weight + bias).argmax(-1)


def mean_iou(predicted: np.ndarray, true: np.ndarray, classes: int) -> float:
    """The mean over the classes either array holds of |predicted & true| / |predicted | true|."""
    ious = []
    for c in range(classes):
        p, t = predicted == c, true == c
        union = (p | t).sum()
        if union:
            ious.append((p & t).sum() / union)
    return float(np.mean(ious))


def segmentation_probe(tower: torch.nn.Module, fit: Stills, score: Stills) -> float:
    """The linear probe's mean IoU (see the module)."""
    classes = len(WORLD_CLASSES)

    def samples(stills: Stills) -> tuple[torch.Tensor, torch.Tensor]:
        grid = feature_grid(tower, images_of(stills))
        labels = cell_labels(np.minimum(stills.labels, classes - 1), classes)
        return grid.permute(0, 2, 3, 1).flatten(0, 2), torch.from_numpy(labels).flatten()

    x_fit, y_fit = samples(fit)
    x_score, y_score = samples(score)
    predicted = ridge_predict(ridge_fit(x_fit, y_fit, classes), x_score)
    return mean_iou(predicted.numpy(), y_score.numpy(), classes)


@torch.no_grad()
def caption_retrieval(clip, stills: Stills) -> tuple[float, float]:
    """Top-1 and top-5 hit rates of each still's caption among the first ``RETRIEVAL_POOL``."""
    stills = stills.subset(np.arange(min(RETRIEVAL_POOL, len(stills))))
    clip.eval()
    images = torch.cat([clip_image_embedding(clip, b) for b in images_of(stills).split(_BATCH)])
    texts = clip.encode_text(_tokenizer(77)(stills.captions))
    similarity = F.normalize(images, dim=-1) @ F.normalize(texts, dim=-1).T
    return retrieval_hits(similarity, stills.captions, 1), retrieval_hits(
        similarity, stills.captions, 5
    )


def retrieval_hits(similarity: torch.Tensor, captions: list[str], k: int) -> float:
    """The share of rows of ``similarity`` (image i against caption j) whose ``k`` most similar
    captions hold one of the same text as caption i."""
    ranked = similarity.argsort(dim=1, descending=True)[:, :k].numpy()
    texts = np.asarray(captions, dtype=object)
    return float((texts[ranked] == texts[:, None]).any(1).mean())


def probe_tower(tower: str, weights: str | Path | None, config: ProbeConfig) -> dict[str, float]:
    """The probes of ``tower`` ("clip", "dino", "resnet") with ``weights`` (None: at random
    initialisation, drawn from ``config.seed``; a file or ``"world"``)."""
    fit, score = probe_stills(config.seed, config.scenes, config.frames)
    torch.manual_seed(config.seed)
    if tower == "clip":
        clip = create_clip("RN50", weights, tiny=True).eval()
        module = ClipVisualTower.from_clip(clip)
    else:
        module = feature_tower(tower, weights).eval()
    result = {"segmentation_miou": segmentation_probe(module, fit, score)}
    if tower == "clip":
        result["retrieval_top1"], result["retrieval_top5"] = caption_retrieval(clip, score)
    return result


def probe_towers(
    towers: list[str], weights: dict[str, str], config: ProbeConfig
) -> dict[str, dict]:
    """Each tower's probes with its ``weights`` (default: the shipped ``world`` file) beside the
    same tower at random initialisation."""
    rows = {}
    for tower in towers:
        chosen = weights.get(tower, WORLD)
        rows[tower] = {
            "weights": str(chosen),
            "pretrained": probe_tower(tower, chosen, config),
            "random": probe_tower(tower, None, config),
        }
    return rows


def format_probes(rows: dict[str, dict]) -> str:
    """``probe_towers``'s rows as a Markdown table."""
    lines = [
        "| tower | weights | probe | pretrained | random |",
        "| --- | --- | --- | ---: | ---: |",
    ]
    for tower, row in rows.items():
        for key, value in row["pretrained"].items():
            lines.append(
                f"| {tower} | {row['weights']} | {key} | {value:.3f} | {row['random'][key]:.3f} |"
            )
    return "\n".join(lines)
