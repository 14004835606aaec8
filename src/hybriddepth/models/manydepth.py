"""ManyDepth's multi-frame matching: depth bins, their adaptive range, the cost volume, its masks.

ManyDepth (Watson et al., CVPR 2021) builds a cost volume on stride-4 features: the features of
the lookup frames (the previous frame) are warped into the current frame at each of 96
hypothesised depths, and the mean absolute feature difference per depth is the matching cost.
This module holds that machinery, as the reference computes it, on the host's geometry:

- ``depth_bins``: depths linear in depth or in inverse depth;
- ``DepthBinTracker``: the adaptive bin range, a moving average of the single-frame teacher's
  depth range, kept as buffers so that checkpoints store it. (The reference initialises its
  tracker only when the teacher trains, so a run that freezes the teacher from the start fails;
  here it is always initialised.)
- ``cost_volume``: the matching costs with the reference's border masks, counts, missing lookup
  frames (a zero pose) and missing values set to the pixel's maximum cost;
- ``confidence_mask``, ``lowest_cost_depth`` and ``matching_mask`` (where the cost volume and the
  teacher disagree by more than 100%, the "motion mask" of the consistency loss).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from hybriddepth.errors import ConfigError
from hybriddepth.geometry import backproject, project

BINNINGS = ("linear", "inverse")
NUM_DEPTH_BINS = 96
BORDER = 2.0  # pixels of the matching grid masked at every border (ResNet's zero padding)
MISSING_COST = 100.0  # stands for "no cost" when the lowest cost is looked for


def depth_bins(
    min_depth: float, max_depth: float, num_bins: int = NUM_DEPTH_BINS, binning: str = "linear"
) -> Tensor:
    """``num_bins`` increasing depths from ``min_depth`` to ``max_depth``, evenly spaced in depth
    ("linear") or in inverse depth ("inverse")."""
    if binning not in BINNINGS:
        raise ConfigError(f"depth binning {binning!r}: choose one of {BINNINGS}")
    if not 0 < min_depth < max_depth:
        raise ConfigError(
            f"depth bins need 0 < min_depth < max_depth, got {min_depth}, {max_depth}"
        )
    if binning == "linear":
        return torch.linspace(min_depth, max_depth, num_bins, dtype=torch.float64).float()
    inverse = torch.linspace(1 / max_depth, 1 / min_depth, num_bins, dtype=torch.float64)
    return (1 / inverse).flip(0).float()


class DepthBinTracker(nn.Module):
    """The cost volume's depth range, adapted to the teacher's predictions during training.

    ``update(depth)`` takes the teacher's (B, 1, H, W) depth: the batch mean of each image's
    minimum and maximum, widened by 10% (the minimum no lower than ``floor``), enters a moving
    average with weight 0.01. The range starts at [0.1, 10] as in the reference.
    """

    def __init__(self, min_depth: float = 0.1, max_depth: float = 10.0, floor: float = 0.1):
        super().__init__()
        self.floor = floor
        self.register_buffer("min_depth", torch.tensor(float(min_depth), dtype=torch.float64))
        self.register_buffer("max_depth", torch.tensor(float(max_depth), dtype=torch.float64))

    @torch.no_grad()
    def update(self, depth: Tensor) -> None:
        batch_min = float(depth.detach().amin(dim=(-2, -1)).mean())
        batch_max = float(depth.detach().amax(dim=(-2, -1)).mean())
        self.min_depth.mul_(0.99).add_(0.01 * max(self.floor, batch_min * 0.9))
        self.max_depth.mul_(0.99).add_(0.01 * batch_max * 1.1)

    def bins(self, num_bins: int = NUM_DEPTH_BINS, binning: str = "linear") -> Tensor:
        return depth_bins(float(self.min_depth), float(self.max_depth), num_bins, binning)


def cost_volume(
    current: Tensor, lookups: Tensor, poses: Tensor, K: Tensor, inv_K: Tensor, bins: Tensor
) -> tuple[Tensor, Tensor]:
    """Matching costs of the current features against warped lookup features at every depth.

    Args:
        current: (B, C, h, w) features of the current frame.
        lookups: (B, L, C, h, w) features of the lookup frames.
        poses: (B, L, 4, 4) current camera -> lookup camera transforms; an all-zero pose marks a
            missing lookup frame (the start of a sequence), which is skipped.
        K, inv_K: (B, 4, 4) intrinsics in pixels of the (h, w) feature grid, and their inverse.
        bins: (D,) hypothesised depths.

    Returns:
        ``(cost, missing)``, both (B, D, h, w): the mean over lookup frames of the mean absolute
        feature difference, where the warped point lands at least 2 pixels inside the lookup grid
        and the current pixel lies 2 pixels inside its grid; ``missing`` marks the pixels and
        depths no lookup frame measured, whose cost is set to the pixel's largest cost.
    """
    batch, num_lookups, _, height, width = lookups.shape
    num_bins = len(bins)
    depths = bins.to(current)[:, None, None, None].expand(num_bins, 1, height, width)
    inner = torch.zeros(height, width, device=current.device, dtype=current.dtype)
    inner[2:-2, 2:-2] = 1.0
    volumes, masks = [], []
    for b in range(batch):
        total = current.new_zeros(num_bins, height, width)
        counts = current.new_zeros(num_bins, height, width)
        points = backproject(depths, inv_K[b : b + 1].expand(num_bins, 4, 4))
        for i in range(num_lookups):
            pose = poses[b, i]
            if pose.sum() == 0:
                continue
            grid = project(
                points,
                K[b : b + 1].expand(num_bins, 4, 4),
                pose.expand(num_bins, 4, 4),
                height,
                width,
            )
            warped = nn.functional.grid_sample(
                lookups[b, i].expand(num_bins, -1, -1, -1),
                grid,
                mode="bilinear",
                padding_mode="zeros",
                align_corners=True,
            )
            x = (grid[..., 0].detach() / 2 + 0.5) * (width - 1)
            y = (grid[..., 1].detach() / 2 + 0.5) * (height - 1)
            inside = (x >= BORDER) & (x <= width - BORDER) & (y >= BORDER) & (y <= height - BORDER)
            diffs = (warped - current[b : b + 1]).abs().mean(1) * inside * inner
            total = total + diffs
            counts = counts + (diffs > 0)
        volume = total / (counts + 1e-7)
        missing = (volume == 0).to(volume.dtype)
        volume = volume * (1 - missing) + volume.amax(0, keepdim=True) * missing
        volumes.append(volume)
        masks.append(missing)
    return torch.stack(volumes), torch.stack(masks)


def confidence_mask(cost: Tensor, missing: Tensor) -> Tensor:
    """(B, h, w) 1 where every depth bin of the pixel was measured (a positive, non-missing
    cost), else 0."""
    measured = ((cost * (1 - missing)) > 0).sum(1)
    return (measured == cost.shape[1]).to(cost.dtype)


def lowest_cost_depth(cost: Tensor, bins: Tensor) -> Tensor:
    """(B, h, w) the depth of each pixel's lowest cost, zero costs (nothing measured) ignored."""
    costs = torch.where(cost == 0, torch.full_like(cost, MISSING_COST), cost)
    return bins.to(cost.device)[costs.argmin(1)]


def matching_mask(teacher_depth: Tensor, matching_depth: Tensor) -> Tensor:
    """Where the cost volume can be trusted: its lowest-cost depth and the single-frame teacher's
    depth differ by less than 100% of each other (the reference's motion mask; the consistency
    loss pulls the multi-frame depth to the teacher's elsewhere). Same shapes in and out, bool."""
    return ((matching_depth - teacher_depth) / teacher_depth < 1.0) & (
        (teacher_depth - matching_depth) / matching_depth < 1.0
    )
