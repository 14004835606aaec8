"""The three towers as the demo's nets build them: what ``pretrain-towers`` trains and what
``probe-towers`` reads."""

from __future__ import annotations

import math
from pathlib import Path

import open_clip
import timm
import torch
import torch.nn.functional as F
from torch import nn

from hybriddepth.data.synthetic.scene import CLASS_NAMES
from hybriddepth.models.resnet import MONODEPTH2_MEAN, MONODEPTH2_STD, ResnetEncoder
from hybriddepth.models.towers.clip import ClipVisualTower, create_clip
from hybriddepth.models.towers.dino import TINY_VIT, DinoTower

# The classes of the KITTI-format world (it places no pedestrians): the ResNet's labels.
WORLD_CLASSES = CLASS_NAMES[:7]


def pretraining_model(tower: str) -> nn.Module:
    """The module ``pretrain-towers`` trains, randomly initialised: the whole tiny CLIP of
    ``hybrid_tiny`` (image and text towers), its ``DinoTower``, or timm's resnet18 with a
    classifier over ``WORLD_CLASSES`` (its trunk's keys are ``ResnetEncoder``'s)."""
    if tower == "clip":
        return create_clip("RN50", tiny=True)
    if tower == "dino":
        return DinoTower(**TINY_VIT)
    if tower == "resnet":
        return timm.create_model("resnet18", num_classes=len(WORLD_CLASSES), zero_init_last=False)
    raise ValueError(f"unknown tower {tower!r}")


def feature_tower(tower: str, weights: str | Path | None = None) -> nn.Module:
    """The tower as a depth net reads it, through the loading path of its nets: the tiny CLIP's
    ``ClipVisualTower``, ``hybrid_tiny``'s ``DinoTower`` or Monodepth2's ``ResnetEncoder``, each
    mapping [0, 1] images to its feature maps, with ``weights`` (None: random; a file or
    ``"world"``)."""
    if tower == "clip":
        return ClipVisualTower.from_clip(create_clip("RN50", weights, tiny=True))
    if tower == "dino":
        return DinoTower(weights=weights, **TINY_VIT)
    if tower == "resnet":
        return ResnetEncoder("resnet18", weights or False)
    raise ValueError(f"unknown tower {tower!r}")


def resnet_input(images: torch.Tensor) -> torch.Tensor:
    """[0, 1] images as Monodepth2's encoder feeds them to its ResNet."""
    return (images - MONODEPTH2_MEAN) / MONODEPTH2_STD


def clip_image_embedding(clip: open_clip.CLIP, images: torch.Tensor) -> torch.Tensor:
    """[0, 1] images (B, 3, H, W) of any size -> CLIP image embeddings (B, embed_dim): the
    ModifiedResNet's attention pool over its stride-32 map, its position embedding resampled
    (bicubic) from its square grid to the map's."""
    tower = ClipVisualTower.from_clip(clip)
    last = tower(images)[-1]
    pool = clip.visual.attnpool
    position = pool.positional_embedding  # (1 + side^2, C)
    side = math.isqrt(position.shape[0] - 1)
    if last.shape[-2:] != (side, side):
        grid = position[1:].T.reshape(1, -1, side, side)
        grid = F.interpolate(grid, size=last.shape[-2:], mode="bicubic", align_corners=False)
        position = torch.cat([position[:1], grid.flatten(2)[0].T])
    return torch.func.functional_call(pool, {"positional_embedding": position}, (last,))
