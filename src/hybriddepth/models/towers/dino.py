"""DINOv2 (``DinoTower``): a timm ViT computing as DINOv2 computes, its taps as NCHW maps."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import timm
import torch
import torch.nn.functional as F
from torch import nn

from hybriddepth.errors import ConfigError, check_choice
from hybriddepth.models.towers import world
from hybriddepth.models.towers.normalisation import InputNormalisation
from hybriddepth.models.weights import (
    WeightsPath,
    is_weights_path,
    load_weights_file,
)

DINO_TRAINABLE = ("all", "last_block", "none")
# The tiny ViT of ``hybrid_tiny`` (and of the world-pretrained tower): DinoTower's options.
TINY_VIT = {"embed_dim": 32, "depth": 4, "num_heads": 2, "indices": (0, 1, 2, 3)}
# DINOv2 resamples its position embedding by a scale factor with this offset added to the grid
# size (bicubic, no antialiasing): the grid it was trained and is used with at any input size.
_POS_EMBED_OFFSET = 0.1


class DinoTower(InputNormalisation, nn.Module):
    """A DINOv2 ViT from timm (ViT-B/14 by default) -> 4 intermediate block outputs as NCHW maps.

    Any input size works: the input is resized (bilinear) to the nearest multiple of the patch
    size on each side, halves rounding up and at least one patch, so 640x192 runs at 644x196 and
    gives 46x14 tokens. The forward is DINOv2's own: its 37x37 position embedding is resampled to
    the token grid as DINOv2 does it (bicubic by a scale factor of (grid + 0.1) / 37, no
    antialiasing; timm's resampling to an exact size gives other embeddings), and each tapped
    block goes through the final LayerNorm when ``norm`` (``get_intermediate_layers(...,
    norm=True)``, as DPT heads on DINOv2 and the authors read it). The blocks after the last
    index and the head are pruned (and the final norm without ``norm``), so every parameter of
    the tower takes part in ``forward``.

    Args:
        model_name: timm model name of a DINOv2-style ViT (a class token, no registers).
        indices: block indices (0-based, increasing) whose outputs are returned.
        weights: None/False (random), True (timm's default published weights), a timm tag such as
            ``"lvd142m"``, ``"world"`` (the world-pretrained tiny ViT shipped with the package),
            or a local file holding the timm model's state dict.
        norm: apply the final LayerNorm to each returned block output.
        normalisation: the input's ``NORMALISATIONS`` entry ("imagenet": DINOv2's own).
        **timm_kwargs: passed to ``timm.create_model`` (e.g. ``embed_dim=32, depth=4,
            num_heads=2`` for a tiny tower); ``dynamic_img_size`` is always on.

    Attributes:
        channels: channels of the 4 maps (768 for ViT-B).
        patch_size: the patch side (14); the maps have stride ``patch_size`` w.r.t. the resized
            input.
        indices: the block indices returned.
    """

    def __init__(
        self,
        model_name: str = "vit_base_patch14_dinov2",
        indices: Sequence[int] = (2, 5, 8, 11),
        weights: WeightsPath | bool | None = None,
        norm: bool = True,
        normalisation: str = "imagenet",
        **timm_kwargs,
    ):
        super().__init__()
        if not timm.is_model(model_name):
            raise ConfigError(f"unknown timm model {model_name!r}; try 'vit_base_patch14_dinov2'")
        kwargs = {**timm_kwargs, "dynamic_img_size": True}
        model = _create_timm(model_name, weights, kwargs)
        _check_dinov2_layout(model, model_name)
        self.indices = _check_indices(indices, len(model.blocks))
        model.prune_intermediate_layers(list(self.indices), prune_norm=not norm, prune_head=True)
        self.model, self.norm = model, norm
        patch_h, patch_w = model.patch_embed.patch_size
        if patch_h != patch_w:
            raise ConfigError(f"{model_name} has non-square patches {patch_h}x{patch_w}")
        self.patch_size: int = patch_h
        self.channels: list[int] = [model.embed_dim] * len(self.indices)
        self._register_normalisation(normalisation, "dino_normalisation")
        self.trainable = "all"

    def set_trainable(self, mode: str) -> None:
        """ "all" parameters train, only the "last_block" returned (the authors' stage 2 trains
        ``blocks.11`` alone), or "none" (frozen, and kept in eval mode)."""
        check_choice("dino_trainable", mode, DINO_TRAINABLE)
        self.trainable = mode
        self.requires_grad_(mode == "all")
        if mode == "last_block":
            self.model.blocks[self.indices[-1]].requires_grad_(True)
        self.train(self.training)

    def train(self, mode: bool = True) -> DinoTower:
        return super().train(mode and self.trainable != "none")

    def input_size(self, height: int, width: int) -> tuple[int, int]:
        """The (height, width) an input of this size is resized to: nearest patch multiples."""
        p = self.patch_size
        return max(1, (height + p // 2) // p) * p, max(1, (width + p // 2) // p) * p

    def position_embedding(self, height: int, width: int) -> torch.Tensor:
        """(1, 1 + height * width, C): the class token's entry and the patch grid's, resampled to
        a ``height`` x ``width`` token grid as DINOv2 resamples it."""
        pos_embed = self.model.pos_embed
        side = math.isqrt(pos_embed.shape[1] - 1)
        if (height, width) == (side, side):
            return pos_embed
        channels = pos_embed.shape[-1]
        grid = pos_embed[:, 1:].float().reshape(1, side, side, channels).permute(0, 3, 1, 2)
        scale = ((height + _POS_EMBED_OFFSET) / side, (width + _POS_EMBED_OFFSET) / side)
        grid = F.interpolate(grid, scale_factor=scale, mode="bicubic", antialias=False)
        grid = grid.permute(0, 2, 3, 1).reshape(1, height * width, channels)
        return torch.cat([pos_embed[:, :1], grid.to(pos_embed.dtype)], dim=1)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        """[0, 1] RGB (B, 3, H, W) -> [(B, C, h, w)] * 4 with (h, w) = input_size(H, W) / patch."""
        tokens, (height, width) = self.tokens(images)
        return [t[:, 1:].reshape(t.shape[0], height, width, -1).permute(0, 3, 1, 2) for t in tokens]

    def tokens(
        self,
        images: torch.Tensor,
        masked: torch.Tensor | None = None,
        mask_token: torch.Tensor | None = None,
    ) -> tuple[list[torch.Tensor], tuple[int, int]]:
        """[0, 1] RGB (B, 3, H, W) -> each tapped block's tokens (B, 1 + h * w, C), the class
        token first (through the final LayerNorm when ``norm``), and the token grid (h, w).
        ``masked`` (B, h, w) bool: those patches' embeddings replaced by ``mask_token`` (C,)
        (iBOT's and DINOv2's masked-patch pretraining)."""
        size = self.input_size(*images.shape[-2:])
        if size != tuple(images.shape[-2:]):
            images = F.interpolate(images, size=size, mode="bilinear", align_corners=False)
        model = self.model
        patches = model.patch_embed((images - self.mean) / self.std)  # (B, h, w, C)
        if masked is not None:
            patches = torch.where(masked[..., None], mask_token.to(patches), patches)
        batch, height, width, _ = patches.shape
        x = torch.cat([model.cls_token.expand(batch, -1, -1), patches.flatten(1, 2)], dim=1)
        x = x + self.position_embedding(height, width)
        taps = []
        for i, block in enumerate(model.blocks):
            x = block(x)
            if i in self.indices:
                taps.append(model.norm(x) if self.norm else x)
        return taps, (height, width)


def _check_dinov2_layout(model: nn.Module, name: str) -> None:
    """DinoTower runs the token path itself: one class token, an absolute position embedding
    with an entry for it over a square grid, no registers, no dropout or pre-norm around it."""

    def inert(module: nn.Module | None) -> bool:
        return (
            module is None
            or isinstance(module, nn.Identity)
            or (isinstance(module, nn.Dropout) and module.p == 0)
        )

    pos_embed = getattr(model, "pos_embed", None)
    grid = pos_embed.shape[1] - 1 if pos_embed is not None else 0
    if (
        getattr(model, "cls_token", None) is None
        or getattr(model, "num_reg_tokens", 0)
        or getattr(model, "no_embed_class", True)
        or grid < 1
        or math.isqrt(grid) ** 2 != grid
        or not all(inert(getattr(model, n, None)) for n in ("pos_drop", "patch_drop", "norm_pre"))
    ):
        raise ConfigError(
            f"{name} is not a DINOv2-style ViT (one class token with a position embedding over a "
            "square grid, no registers, no dropout); use vit_base_patch14_dinov2"
        )


def _create_timm(model_name: str, weights: WeightsPath | bool | None, kwargs: dict) -> nn.Module:
    if weights is None or weights is False:
        return timm.create_model(model_name, pretrained=False, **kwargs)
    tagged = weights == world.WORLD
    weights = world.resolve(weights, "dino")
    if weights is not True and is_weights_path(weights):
        model = timm.create_model(model_name, pretrained=False, **kwargs)
        hint = (
            world.refusal_hint("dino")
            if tagged
            else f"save the state dict of timm.create_model({model_name!r}) or "
            f"{_timm_hint(model_name)}"
        )
        load_weights_file(model, Path(weights), hint, _from_meta_layout)
        return model
    name = model_name if weights is True else f"{model_name}.{weights}"
    try:
        timm.models.get_pretrained_cfg(name, allow_unregistered=False)
    except RuntimeError as err:  # timm's answer to an unknown tag
        raise ConfigError(
            f"timm has no weights {name!r} ({err}); published: "
            f"{timm.list_pretrained(model_name + '*')}; or pass the path of a local file"
        ) from err
    try:
        return timm.create_model(name, pretrained=True, **kwargs)
    except OSError as err:  # the Hugging Face hub's errors (offline, not cached) are OSErrors
        raise ConfigError(
            f"could not fetch timm weights {name!r} ({err}); without internet {_timm_hint(name)}"
        ) from err


def _from_meta_layout(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Meta's released DINOv2 (``dinov2_vitb14_pretrain.pth``) has timm's key layout plus the mask
    token of its pretraining, which timm's own conversion drops too; a timm file passes unchanged."""
    return {k: v for k, v in state.items() if k != "mask_token"}


def _timm_hint(name: str) -> str:
    """Where the file of timm's published weights for ``name`` comes from."""
    cfg = timm.models.get_pretrained_cfg(name)
    if cfg is None:
        return "pass the path of a local weights file"
    source = f"https://huggingface.co/{cfg.hf_hub_id}" if cfg.hf_hub_id else cfg.url
    return (
        f"download timm's {cfg.architecture}.{cfg.tag} weights (model.safetensors) from {source} "
        f"and pass its path as the weights"
    )


def _check_indices(indices: Sequence[int], depth: int) -> tuple[int, ...]:
    indices = tuple(int(i) for i in indices)
    increasing = list(indices) == sorted(set(indices))
    if not indices or not increasing or indices[0] < 0 or indices[-1] >= depth:
        raise ConfigError(
            f"DINO indices {indices} must be increasing block indices in 0..{depth - 1}"
        )
    return indices
