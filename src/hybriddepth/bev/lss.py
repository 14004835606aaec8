"""Lift-splat (LSS) as BEVDet does it: a frustum of depth bins per image feature, lifted to the
ego frame through the image augmentation, the camera and its mounting, and pooled onto the BEV
grid by summing (``bev_pool``: ``index_add_``, pure PyTorch, differentiable in the features).

Frames: ego x forward, y left, z up (nuScenes'); the BEV map's rows are y and its columns x,
both increasing with the index (row 0 at ``y_min``, column 0 at ``x_min``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class BEVGrid:
    """Voxels of the BEV map: [min, max) per axis at ``step`` (BEVDet-R50's by default)."""

    x: tuple[float, float, float] = (-51.2, 51.2, 0.8)
    y: tuple[float, float, float] = (-51.2, 51.2, 0.8)
    z: tuple[float, float, float] = (-5.0, 3.0, 8.0)

    @property
    def size(self) -> tuple[int, int, int]:
        """(nx, ny, nz) voxels."""
        return tuple(round((hi - lo) / step) for lo, hi, step in (self.x, self.y, self.z))

    def voxel_of(self, points: Tensor) -> Tensor:
        """(..., 3) ego points -> (..., 3) integer (ix, iy, iz), -1 on an axis they fall outside."""
        lows = points.new_tensor([self.x[0], self.y[0], self.z[0]])
        steps = points.new_tensor([self.x[2], self.y[2], self.z[2]])
        index = torch.floor((points - lows) / steps).long()
        limit = torch.tensor(self.size, device=points.device)
        return torch.where((index >= 0) & (index < limit), index, -1)


def create_frustum(
    depth_bins: tuple[float, float, float],
    image_size: tuple[int, int],
    feature_size: tuple[int, int],
) -> Tensor:
    """(D, fH, fW, 3) points (u, v, d): every feature cell placed in the (augmented) input image
    as BEVDet places them, ``linspace(0, W - 1, fW)`` (not the cells' centres, which lie at
    16 j + 7.5: up to 7.5 px apart at the edges), at each depth ``arange(*depth_bins)``."""
    (height, width), (f_h, f_w) = image_size, feature_size
    d = torch.arange(*depth_bins, dtype=torch.float32)
    u = torch.linspace(0, width - 1, f_w)
    v = torch.linspace(0, height - 1, f_h)
    d, v, u = torch.meshgrid(d, v, u, indexing="ij")
    return torch.stack([u, v, d], -1)


def frustum_to_ego(
    frustum: Tensor,
    intrinsics: Tensor,
    camera_to_ego: Tensor,
    post_rotation: Tensor,
    post_translation: Tensor,
    bev_augmentation: Tensor | None = None,
) -> Tensor:
    """The frustum's points in the ego frame, per camera.

    Args:
        frustum: (D, fH, fW, 3) from :func:`create_frustum`, in augmented image pixels.
        intrinsics: (B, N, 3, 3) each camera's K (in pixels of the image before augmentation).
        camera_to_ego: (B, N, 4, 4) each camera's mounting.
        post_rotation, post_translation: (B, N, 3, 3), (B, N, 3) the image augmentation: an
            original pixel (u, v, 1) goes to ``post_rotation @ (u, v, 1) + post_translation``
            (resize, crop, flip, rotate; the third row and column the identity).
        bev_augmentation: (B, 3, 3) rotation / scale / flip of the BEV (BEVDet's ``bda``), or None.

    Returns:
        (B, N, D, fH, fW, 3) ego coordinates (x forward, y left, z up), metres.
    """
    points = frustum - post_translation[:, :, None, None, None]  # (B, N, D, fH, fW, 3)
    points = torch.einsum("bnij,bndhwj->bndhwi", torch.linalg.inv(post_rotation), points)
    points = torch.cat([points[..., :2] * points[..., 2:3], points[..., 2:3]], -1)  # u d, v d, d
    rotation = camera_to_ego[..., :3, :3] @ torch.linalg.inv(intrinsics)
    points = torch.einsum("bnij,bndhwj->bndhwi", rotation, points)
    points = points + camera_to_ego[:, :, None, None, None, :3, 3]
    if bev_augmentation is not None:
        points = torch.einsum("bij,bndhwj->bndhwi", bev_augmentation, points)
    return points


def bev_pool(features: Tensor, points: Tensor, grid: BEVGrid) -> Tensor:
    """Sums every point's feature into its voxel; points outside the grid are dropped.

    Args:
        features: (B, ..., C) a feature per point (any point layout between B and C).
        points: (B, ..., 3) the points' ego coordinates, the same layout.

    Returns:
        (B, nz * C, ny, nx), the z slices' channels one after another (BEVDet's
        ``cat(unbind(dim=2), 1)``).
    """
    batch, channels = features.shape[0], features.shape[-1]
    nx, ny, nz = grid.size
    index = grid.voxel_of(points.reshape(batch, -1, 3))  # (B, P, 3)
    inside = (index >= 0).all(-1)
    sample = torch.arange(batch, device=features.device)[:, None].expand_as(inside)
    ix, iy, iz = index.unbind(-1)
    flat = ((sample * nz + iz) * ny + iy) * nx + ix
    out = features.new_zeros(batch * nz * ny * nx, channels)
    out.index_add_(0, flat[inside], features.reshape(batch, -1, channels)[inside])
    out = out.view(batch, nz, ny, nx, channels).permute(0, 1, 4, 2, 3)
    return out.reshape(batch, nz * channels, ny, nx)
