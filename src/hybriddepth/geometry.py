"""Pinhole camera geometry for view synthesis: disparity to depth, poses, back-projection, warping.

Conventions, as in Monodepth2:

- A ``PinholeCamera`` holds a batch's intrinsics at one resolution: ``K`` and ``inv_K``, 4x4 in
  **pixels** of the image being warped, with pixel centres at integer coordinates (column ``u`` =
  0..W-1, row ``v`` = 0..H-1). The primitives ``backproject`` and ``project`` take the matrices.
- A pose ``T`` (4x4) maps points from the target camera's coordinates to the source camera's
  (x right, y down, z forward; translation in the depth's units, metres for metric depth).
- Sampling grids are normalised to [-1, 1] with the ``align_corners=True`` convention (the corner
  pixel centres sit at exactly -1 and 1), and are sampled with that same convention.

Every function works on any device and floating dtype; pixel grids are built per call.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from hybriddepth.constants import MAX_DEPTH, MIN_DEPTH
from hybriddepth.errors import DataError

__all__ = [
    "PinholeCamera",
    "backproject",
    "disp_to_depth",
    "flow_warp",
    "post_process_disparity",
    "project",
    "rotation_from_axisangle",
    "transformation_from_parameters",
    "translation_matrix",
    "warp",
]

# Keeps the axis and the perspective division finite at zero angle / zero depth (Monodepth2's).
_EPS = 1e-7


def disp_to_depth(
    disp: Tensor, min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH
) -> tuple[Tensor, Tensor]:
    """Maps a sigmoid disparity to a depth in [min_depth, max_depth].

    Args:
        disp: Network output in [0, 1], any shape.
        min_depth: Depth at ``disp == 1`` (metres, or the training's arbitrary unit).
        max_depth: Depth at ``disp == 0``.

    Returns:
        ``(scaled_disp, depth)``, both shaped like ``disp``: the inverse depth
        ``1/max + (1/min - 1/max) * disp`` and its reciprocal.
    """
    min_disp = 1.0 / max_depth
    max_disp = 1.0 / min_depth
    scaled_disp = min_disp + (max_disp - min_disp) * disp
    return scaled_disp, 1.0 / scaled_disp


def rotation_from_axisangle(axisangle: Tensor) -> Tensor:
    """Rotation matrix of an axis-angle vector (Rodrigues' formula).

    As in Monodepth2 the axis is ``axisangle / (angle + 1e-7)``, which keeps a zero angle finite
    (the identity). It also shrinks angles near 1e-7 rad and below towards zero, and at exactly
    zero the gradient vanishes, so initialise a learnable axis-angle away from exactly 0 (a pose
    network's output never is).

    Args:
        axisangle: (B, 1, 3) rotation axis scaled by the angle in radians.

    Returns:
        (B, 4, 4) homogeneous rotation (zero translation).
    """
    angle = torch.linalg.vector_norm(axisangle, dim=2, keepdim=True)  # (B, 1, 1)
    axis = (axisangle / (angle + _EPS))[:, 0]  # (B, 3)
    cos, sin = torch.cos(angle[:, 0]), torch.sin(angle[:, 0])  # (B, 1)
    x, y, z = axis.unbind(dim=1)
    zero = torch.zeros_like(x)
    cross = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=1).view(-1, 3, 3)
    eye = torch.eye(3, dtype=axisangle.dtype, device=axisangle.device)
    outer = axis[:, :, None] * axis[:, None, :]
    rotation3 = cos[:, :, None] * eye + sin[:, :, None] * cross + (1.0 - cos)[:, :, None] * outer
    return _homogeneous(rotation3, torch.zeros_like(axis))


def translation_matrix(translation: Tensor) -> Tensor:
    """Homogeneous translation.

    Args:
        translation: (B, 1, 3) translation vector.

    Returns:
        (B, 4, 4) with the identity rotation and ``translation`` in the last column.
    """
    eye = torch.eye(3, dtype=translation.dtype, device=translation.device)
    return _homogeneous(eye.expand(translation.shape[0], 3, 3), translation[:, 0])


def transformation_from_parameters(
    axisangle: Tensor, translation: Tensor, invert: bool = False
) -> Tensor:
    """Rigid transform from a pose network's axis-angle and translation.

    Args:
        axisangle: (B, 1, 3) axis-angle rotation (radians).
        translation: (B, 1, 3) translation.
        invert: Return the inverse transform ``R^T @ translation(-t)`` instead of
            ``translation(t) @ R``; used when the pose net saw the frames in reverse order.

    Returns:
        (B, 4, 4) transform.
    """
    rotation = rotation_from_axisangle(axisangle)
    if invert:
        return rotation.transpose(1, 2) @ translation_matrix(-translation)
    return translation_matrix(translation) @ rotation


@dataclass(frozen=True)
class PinholeCamera:
    """The intrinsics of a batch of images at one resolution (as vidar's and kornia's cameras):
    ``K`` (B, 4, 4) in pixels of that resolution, and its inverse ``inv_K``."""

    K: Tensor
    inv_K: Tensor

    @classmethod
    def from_K(cls, K: Tensor) -> PinholeCamera:
        """The camera of (B, 4, 4) pixel intrinsics ``K``, its inverse computed."""
        return cls(K, torch.linalg.inv(K))

    @classmethod
    def from_batch(cls, batch: Mapping[str, Tensor], scale: int) -> PinholeCamera:
        """The camera of a dataset batch (``"K"``/``"inv_K"``, (B, S, 4, 4)) at pyramid ``scale``."""
        return cls(batch["K"][:, scale], batch["inv_K"][:, scale])

    def to(self, *args, **kwargs) -> PinholeCamera:
        """Both matrices moved or cast as ``Tensor.to`` does."""
        return PinholeCamera(self.K.to(*args, **kwargs), self.inv_K.to(*args, **kwargs))


def backproject(depth: Tensor, inv_K: Tensor) -> Tensor:
    """Lifts every pixel to a homogeneous 3-D point in the camera's coordinates.

    Args:
        depth: (B, 1, H, W) depth along the optical axis (z).
        inv_K: (B, 4, 4) inverse intrinsics, in pixels of ``depth``.

    Returns:
        (B, 4, H*W) points ``depth * inv_K[:3, :3] @ [u, v, 1]`` over a row of ones, pixels in
        row-major order.
    """
    batch, _, height, width = depth.shape
    rays = inv_K[:, :3, :3] @ _pixel_coordinates(height, width, depth)  # (B, 3, H*W)
    points = depth.reshape(batch, 1, -1) * rays
    return torch.cat([points, torch.ones_like(points[:, :1])], dim=1)


def project(points: Tensor, K: Tensor, T: Tensor, height: int, width: int) -> Tensor:
    """Transforms points by ``T``, projects them with ``K`` and normalises to a sampling grid.

    Args:
        points: (B, 4, H*W) homogeneous points, as from :func:`backproject`.
        K: (B, 4, 4) intrinsics, in pixels of the (height, width) image to be sampled.
        T: (B, 4, 4) transform into the camera that ``K`` describes.
        height: H, the grid's height in pixels.
        width: W, the grid's width in pixels.

    Returns:
        (B, H, W, 2) grid of (x, y) in [-1, 1] for ``grid_sample(..., align_corners=True)``;
        points that leave the image fall outside [-1, 1].
    """
    camera = (K @ T)[:, :3, :] @ points  # (B, 3, H*W)
    pixels = camera[:, :2] / (camera[:, 2:3] + _EPS)
    pixels = pixels.reshape(points.shape[0], 2, height, width).permute(0, 2, 3, 1)
    size = torch.tensor([width - 1, height - 1], dtype=pixels.dtype, device=pixels.device)
    return pixels / size * 2.0 - 1.0


def warp(source: Tensor, depth: Tensor, T: Tensor, camera: PinholeCamera) -> Tensor:
    """Synthesises the target view by sampling the source image at the target's reprojection.

    Args:
        source: (B, C, H, W) source image.
        depth: (B, 1, H, W) target depth.
        T: (B, 4, 4) target camera -> source camera transform.
        camera: intrinsics in pixels of (H, W) (shared by both views).

    Returns:
        (B, C, H, W) source resampled into the target view; pixels that project outside the
        source take the nearest border value.
    """
    if source.shape[-2:] != depth.shape[-2:]:
        raise ValueError(
            f"source {tuple(source.shape)} and depth {tuple(depth.shape)} must share (H, W)"
        )
    height, width = depth.shape[-2:]
    grid = project(backproject(depth, camera.inv_K), camera.K, T, height, width)
    # align_corners=True matches how project() normalises. Monodepth2 omits the flag and so,
    # on PyTorch >= 1.3, samples with False: a half-pixel misregistration we do not reproduce.
    return F.grid_sample(source, grid, padding_mode="border", align_corners=True)


def flow_warp(source: Tensor, flow: Tensor) -> Tensor:
    """Backward warping by optical flow: ``out(u, v) = source(u + flow_x(u, v), v + flow_y(u, v))``.

    Args:
        source: (B, C, H, W) image or feature map.
        flow: (B, 2, H, W) displacement in pixels of ``source`` (x right, y down), from each
            output pixel to where it is read.

    Returns:
        (B, C, H, W), bilinear; reads outside the image take the nearest border value.
    """
    if source.shape[-2:] != flow.shape[-2:]:
        raise ValueError(
            f"source {tuple(source.shape)} and flow {tuple(flow.shape)} must share (H, W)"
        )
    height, width = flow.shape[-2:]
    pixels = _pixel_coordinates(height, width, flow)[:2].reshape(1, 2, height, width) + flow
    size = torch.tensor([width - 1, height - 1], dtype=flow.dtype, device=flow.device)
    grid = pixels.permute(0, 2, 3, 1) / size.clamp(min=1) * 2.0 - 1.0
    return F.grid_sample(source, grid, align_corners=True, padding_mode="border")


def _pixel_coordinates(height: int, width: int, like: Tensor) -> Tensor:
    """(3, H*W) homogeneous pixel centres [u, v, 1] in row-major order, on ``like``'s device."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=like.dtype, device=like.device),
        torch.arange(width, dtype=like.dtype, device=like.device),
        indexing="ij",
    )
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)])


def _homogeneous(rotation: Tensor, translation: Tensor) -> Tensor:
    """(B, 4, 4) from a (B, 3, 3) rotation and a (B, 3) translation."""
    top = torch.cat([rotation, translation[:, :, None]], dim=2)
    bottom = torch.zeros_like(top[:, :1])
    bottom[:, :, 3] = 1.0
    return torch.cat([top, bottom], dim=1)


Disparity = TypeVar("Disparity", np.ndarray, torch.Tensor)


def post_process_disparity(disp: Disparity, disp_flipped_back: Disparity) -> Disparity:
    """Blends a disparity with that of the flipped image, Monodepth2's post-processing.

    Ramps over the width: columns in the left 5% take ``disp_flipped_back``, those in the right 5%
    take ``disp``, the middle 80% the mean of both, with linear ramps over the 5% in between. (A
    prediction's artefacts lie along its image's left border, pixels no other view sees; flipping
    moves those of the flipped prediction to the right.)

    Args:
        disp: (..., H, W) disparity of the images, numpy or torch.
        disp_flipped_back: (..., H, W) disparity of the horizontally flipped images, flipped back.

    Returns:
        (..., H, W) blended disparity, of the inputs' type (torch: dtype and device too).
    """
    if disp.shape != disp_flipped_back.shape:
        raise DataError(
            f"disp and disp_flipped_back must have the same shape; found "
            f"{tuple(disp.shape)} and {tuple(disp_flipped_back.shape)}"
        )
    ramp = np.linspace(0.0, 1.0, disp.shape[-1])
    left_mask = 1.0 - np.clip(20.0 * (ramp - 0.05), 0.0, 1.0)
    right_mask = left_mask[::-1].copy()
    if isinstance(disp, torch.Tensor):
        left_mask = torch.as_tensor(left_mask, dtype=disp.dtype, device=disp.device)
        right_mask = torch.as_tensor(right_mask, dtype=disp.dtype, device=disp.device)
    else:
        left_mask, right_mask = left_mask.astype(disp.dtype), right_mask.astype(disp.dtype)
    mean = 0.5 * (disp + disp_flipped_back)
    return right_mask * disp + left_mask * disp_flipped_back + (1.0 - left_mask - right_mask) * mean
