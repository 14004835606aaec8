"""ManyDepth's multi-frame matching: depth bins, their adaptive range, the cost volume, its masks,
the lookup frames and their poses.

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
  teacher disagree by more than 100%, the "motion mask" of the consistency loss);
- ``lookup_poses`` and ``infer_with_lookups``: the lookup frames' poses and a multi-frame net's
  test-time forward with the reference's evaluation modes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import torch
from torch import Tensor, nn

from hybriddepth.errors import ConfigError, check_choice
from hybriddepth.geometry import (
    PinholeCamera,
    backproject,
    project,
    transformation_from_parameters,
)

if TYPE_CHECKING:
    from hybriddepth.models.manydepth import MultiFrameDepthNet


BINNINGS = ("linear", "inverse")
NUM_DEPTH_BINS = 96
MATCHING_SCALE = 2  # the image pyramid's scale of the cost volume's grid (stride 2**2 = 4)
BORDER = 2.0  # pixels of the matching grid masked at every border (ResNet's zero padding)
MISSING_COST = 100.0  # stands for "no cost" when the lowest cost is looked for


def depth_bins(
    min_depth: float | Tensor,
    max_depth: float | Tensor,
    num_bins: int = NUM_DEPTH_BINS,
    binning: str = "linear",
) -> Tensor:
    """``num_bins`` increasing depths from ``min_depth`` to ``max_depth``, evenly spaced in depth
    ("linear") or in inverse depth ("inverse"); on the device of tensor bounds (0-d)."""
    check_choice("binning", binning, BINNINGS)
    if not isinstance(min_depth, Tensor) and not 0 < min_depth < max_depth:
        raise ConfigError(
            f"depth bins need 0 < min_depth < max_depth, got {min_depth}, {max_depth}"
        )
    low, high = (torch.as_tensor(d, dtype=torch.float64) for d in (min_depth, max_depth))
    steps = torch.linspace(0.0, 1.0, num_bins, dtype=torch.float64, device=low.device)
    if binning == "linear":
        return (low + (high - low) * steps).float()
    return (1 / (1 / high + (1 / low - 1 / high) * steps)).flip(0).float()


class DepthBinTracker(nn.Module):
    """The cost volume's depth range, adapted to the teacher's predictions during training.

    ``update(depth, floor)`` takes the teacher's (B, 1, H, W) depth: the batch mean of each
    image's minimum and maximum, widened by 10% (the minimum no lower than ``floor``, the
    training's minimum depth), enters a moving average with weight 0.01. The range starts at
    [0.1, 10] as in the reference. Float32 buffers (every device has them); no host sync.
    """

    def __init__(self, min_depth: float = 0.1, max_depth: float = 10.0):
        super().__init__()
        self.register_buffer("min_depth", torch.tensor(float(min_depth)))
        self.register_buffer("max_depth", torch.tensor(float(max_depth)))

    @torch.no_grad()
    def update(self, depth: Tensor, floor: float = 0.1) -> None:
        depth = depth.detach().float()
        batch_min = depth.amin(dim=(-2, -1)).mean()
        batch_max = depth.amax(dim=(-2, -1)).mean()
        self.min_depth.mul_(0.99).add_(0.01 * torch.clamp(batch_min * 0.9, min=floor))
        self.max_depth.mul_(0.99).add_(0.01 * batch_max * 1.1)

    def bins(self, num_bins: int = NUM_DEPTH_BINS, binning: str = "linear") -> Tensor:
        return depth_bins(self.min_depth, self.max_depth, num_bins, binning)


def cost_volume(
    current: Tensor, lookups: Tensor, poses: Tensor, camera: PinholeCamera, bins: Tensor
) -> tuple[Tensor, Tensor]:
    """Matching costs of the current features against warped lookup features at every depth.

    Args:
        current: (B, C, h, w) features of the current frame.
        lookups: (B, L, C, h, w) features of the lookup frames.
        poses: (B, L, 4, 4) current camera -> lookup camera transforms; an all-zero pose marks a
            missing lookup frame (the start of a sequence), which is skipped.
        camera: intrinsics in pixels of the (h, w) feature grid.
        bins: (D,) hypothesised depths.

    Returns:
        ``(cost, missing)``, both (B, D, h, w), float32 (also under autocast): the mean over
        lookup frames of the mean absolute feature difference, where the warped point lands in
        [2, w - 2] x [2, h - 2] of the lookup grid (the reference's bounds) and the current
        pixel lies 2 pixels inside its grid; ``missing`` marks the pixels and depths no lookup
        frame measured, whose cost is set to the pixel's largest cost.
    """
    with torch.autocast(current.device.type, enabled=False):  # geometry and costs in float32
        return _cost_volume(current.float(), lookups.float(), poses.float(), camera, bins)


def _cost_volume(current, lookups, poses, camera, bins) -> tuple[Tensor, Tensor]:
    batch, num_lookups, _, height, width = lookups.shape
    num_bins = len(bins)
    depths = bins.to(current)[:, None, None, None].expand(num_bins, 1, height, width)
    K, inv_K = camera.K.float(), camera.inv_K.float()
    edge = int(BORDER)
    inner = torch.zeros(height, width, device=current.device, dtype=current.dtype)
    inner[edge:-edge, edge:-edge] = 1.0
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


def lookup_frame_ids(num_matching_frames: int) -> tuple[int, ...]:
    """The previous frames a multi-frame net matches: -1, -2, ..., -n."""
    if num_matching_frames < 1:
        raise ConfigError(f"num_matching_frames={num_matching_frames}: at least 1 is needed")
    return tuple(range(-1, -1 - num_matching_frames, -1))


def lookup_poses(
    pose_net: nn.Module,
    current: Tensor,
    lookups: Tensor,
    present: Tensor | None = None,
    first: Tensor | None = None,
) -> Tensor:
    """Current camera -> lookup camera transforms (B, L, 4, 4) for lookups -1, -2, ..., -L.

    As the reference: the pose net sees each consecutive pair in temporal order (frame -k, then
    -k+1), its transform is inverted and chained onto the previous one. ``first`` (B, 4, 4) is the
    transform to frame -1 when it is known (the training loss computes it already); lookups that
    are not ``present`` (B, L) get an all-zero pose, which the cost volume skips.
    """
    poses, previous, later = [], None, current
    for i in range(lookups.shape[1]):
        earlier = lookups[:, i]
        if i == 0 and first is not None:
            step = first
        else:
            axisangle, translation = pose_net(torch.cat([earlier, later], dim=1))
            step = transformation_from_parameters(axisangle, translation, invert=True)
        previous = step if previous is None else step @ previous
        poses.append(previous)
        later = earlier
    stacked = torch.stack(poses, dim=1)
    if present is not None:
        stacked = stacked * present[..., None, None].to(stacked.dtype)
    return stacked


MATCHING_MODES = ("previous", "zero_cost_volume", "static_camera")


def infer_with_lookups(
    net: MultiFrameDepthNet,
    pose_net: nn.Module,
    images: Tensor,
    lookups: Tensor,
    camera: PinholeCamera,
    present: Tensor | None = None,
    mode: str = "previous",
) -> dict[int, Tensor]:
    """A multi-frame net's disparities at test time, with the reference's evaluation options.

    Args:
        images: (B, 3, H, W) current frames; lookups: (B, L, 3, H, W) frames -1, ..., -L.
        camera: intrinsics in pixels of the stride-4 grid.
        present: (B, L) False where a lookup frame does not exist (it is skipped: zero pose).
        mode: "previous" (match the lookups), "zero_cost_volume" (all poses zero: single-frame
            mode) or "static_camera" (the current frame as every lookup).
    """
    check_choice("matching mode", mode, MATCHING_MODES)
    if mode == "static_camera":
        lookups, present = images[:, None].expand_as(lookups).contiguous(), None
    poses = lookup_poses(pose_net, images, lookups, present)
    if mode == "zero_cost_volume":
        poses = torch.zeros_like(poses)
    return net(images, lookups, poses, camera)


class Matching(NamedTuple):
    """What a multi-frame net's matching tells the training, both (B, h, w) on the matching grid."""

    lowest_cost_depth: Tensor  # the depth bin of each pixel's lowest cost
    confidence: Tensor  # 1 where every bin was measured (the cost volume is kept there), else 0
