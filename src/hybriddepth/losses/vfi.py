"""The frame interpolator's training losses (IFRNet's, as Mono-ViFI trains it on KITTI).

``vfi_loss``: the Charbonnier distance of the interpolated frame to the true one, plus the
census (ternary) distance of their 7x7 neighbourhoods, plus 0.01 x the "feature geometry"
distance (3x3 neighbourhoods, per channel) of the decoders' feature estimates to the encoder's
features of the true frame at levels 1..3.

A neighbourhood transform maps each pixel to its differences with the ``patch x patch`` pixels
around it (zero beyond the border), soft-normalised ``d / sqrt(0.81 + d^2)``; two transforms
are compared by the robust ``mean(e^2 / (0.1 + e^2))`` of their difference ``e`` over the
neighbourhood; the pixels nearer the border than ``patch // 2`` count as zero in the mean.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

CHARBONNIER_EPS = 1e-6  # inside the square root: sqrt(d^2 + eps)


def charbonnier(diff: Tensor) -> Tensor:
    """The mean of ``sqrt(diff^2 + 1e-6)``: a smooth L1."""
    return torch.sqrt(diff**2 + CHARBONNIER_EPS).mean()


def neighbourhood_transform(x: Tensor, patch: int) -> Tensor:
    """(B, C, H, W) -> (B, C * patch^2, H, W): each channel's soft-normalised differences
    between every pixel's ``patch x patch`` neighbours (zero-padded) and the pixel itself."""
    batch, channels, height, width = x.shape
    neighbours = F.unfold(x.reshape(batch * channels, 1, height, width), patch, padding=patch // 2)
    diff = neighbours.reshape(batch * channels, patch * patch, height, width) - x.reshape(
        batch * channels, 1, height, width
    )
    diff = diff / torch.sqrt(0.81 + diff**2)
    return diff.reshape(batch, channels * patch * patch, height, width)


def _interior(x: Tensor, patch: int) -> Tensor:
    """(B, 1, H, W) ones, zero within ``patch // 2`` pixels of the border."""
    pad = patch // 2
    mask = torch.zeros(len(x), 1, *x.shape[-2:], dtype=x.dtype, device=x.device)
    mask[:, :, pad : x.shape[-2] - pad, pad : x.shape[-1] - pad] = 1
    return mask


def _transform_distance(tx: Tensor, ty: Tensor, like: Tensor, patch: int) -> Tensor:
    e = tx - ty
    distance = (e**2 / (0.1 + e**2)).mean(dim=1, keepdim=True)
    return (distance * _interior(like, patch)).mean()


def census_loss(pred: Tensor, target: Tensor, patch: int = 7) -> Tensor:
    """The ternary census distance of the images' grey levels (their channel mean); no gradient
    flows into ``target``."""
    tp = neighbourhood_transform(pred.mean(dim=1, keepdim=True), patch)
    tt = neighbourhood_transform(target.mean(dim=1, keepdim=True), patch).detach()
    return _transform_distance(tp, tt, pred, patch)


def geometry_loss(pred: Tensor, target: Tensor, patch: int = 3) -> Tensor:
    """The same distance over every channel of two feature maps (gradients reach both)."""
    return _transform_distance(
        neighbourhood_transform(pred, patch), neighbourhood_transform(target, patch), pred, patch
    )


def vfi_loss(
    merged: Tensor,
    target: Tensor,
    features: Sequence[Tensor],
    target_features: Sequence[Tensor],
    census_weight: float = 1.0,
    geometry_weight: float = 0.01,
    census_patch: int = 7,
    geometry_patch: int = 3,
) -> dict[str, Tensor]:
    """``{"loss", "charbonnier", "census", "geometry"}`` of an interpolation's unclamped frame
    ``merged`` against the true middle frame, and of its feature estimates against the true
    frame's (``IFRNet.target_features``)."""
    out = {
        "charbonnier": charbonnier(merged - target),
        "census": census_loss(merged, target, census_patch),
        "geometry": sum(
            geometry_loss(f, g, geometry_patch)
            for f, g in zip(features, target_features, strict=True)
        ),
    }
    out["loss"] = (
        out["charbonnier"] + census_weight * out["census"] + geometry_weight * out["geometry"]
    )
    return out


def psnr(pred: Tensor, target: Tensor) -> Tensor:
    """(B,) peak signal-to-noise ratio in dB of [0, 1] images, per image."""
    mse = ((pred - target) ** 2).flatten(1).mean(dim=1)
    return -10.0 * torch.log10(mse.clamp(min=1e-10))
