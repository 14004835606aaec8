"""Lift-splat geometry and pooling against independent computations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hybriddepth.bev.lss import BEVGrid, bev_pool, create_frustum, frustum_to_ego
from hybriddepth.data.synthetic import nuscenes as N


def _dense_pool(features, points, grid):
    """A one-hot matrix of point -> voxel, by loops over the voxels' bounds."""
    nx, ny, nz = grid.size
    batch, channels = features.shape[0], features.shape[-1]
    feats = features.reshape(batch, -1, channels)
    pts = points.reshape(batch, -1, 3)
    out = torch.zeros(batch, nz * channels, ny, nx, dtype=features.dtype)
    for b in range(batch):
        one_hot = torch.zeros(nz, ny, nx, pts.shape[1], dtype=features.dtype)
        for k, (x, y, z) in enumerate(pts[b].tolist()):
            for iz in range(nz):
                z0 = grid.z[0] + iz * grid.z[2]
                if not z0 <= z < z0 + grid.z[2]:
                    continue
                for iy in range(ny):
                    y0 = grid.y[0] + iy * grid.y[2]
                    if not y0 <= y < y0 + grid.y[2]:
                        continue
                    for ix in range(nx):
                        x0 = grid.x[0] + ix * grid.x[2]
                        if x0 <= x < x0 + grid.x[2]:
                            one_hot[iz, iy, ix, k] = 1.0
        for iz in range(nz):
            out[b, iz * channels : (iz + 1) * channels] = torch.einsum(
                "yxp,pc->cyx", one_hot[iz], feats[b]
            )
    return out


GRID = BEVGrid(x=(-2.0, 2.0, 1.0), y=(-1.5, 1.5, 0.5), z=(-1.0, 1.0, 1.0))  # 4 x 6 x 2


def _points(batch, *layout, generator):
    # some beyond the grid on every axis, several in a voxel
    return torch.rand(batch, *layout, 3, generator=generator, dtype=torch.float64) * 6.0 - 3.0


def test_bev_pool_equals_a_dense_one_hot_pooling():
    g = torch.Generator().manual_seed(0)
    points = _points(2, 3, 40, generator=g)
    features = torch.randn(2, 3, 40, 5, generator=g, dtype=torch.float64)
    pooled = bev_pool(features, points, GRID)
    assert pooled.shape == (2, 2 * 5, 6, 4)
    torch.testing.assert_close(pooled, _dense_pool(features, points, GRID))
    outside = (GRID.voxel_of(points) < 0).any(-1)
    assert 0 < outside.sum() < outside.numel()  # the case of points outside is exercised
    # nothing is lost from inside: the sums over the grid are the sums of the points inside
    inside_sum = features[~outside].sum(0)
    torch.testing.assert_close(pooled.view(2, 2, 5, 6, 4).sum((0, 1, 3, 4)), inside_sum)


def test_bev_pool_passes_gradcheck():
    g = torch.Generator().manual_seed(1)
    points = _points(1, 30, generator=g)
    features = torch.randn(1, 30, 3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f: bev_pool(f, points, GRID), (features,))


def test_the_default_grid_is_bevdets():
    grid = BEVGrid()
    assert grid.size == (128, 128, 1)
    corner = torch.tensor([[-51.2, -51.2, -5.0], [51.19, 51.19, 2.99], [51.2, 0.0, 0.0]])
    assert grid.voxel_of(corner).tolist() == [[0, 0, 0], [127, 127, 0], [-1, 64, 0]]


def test_the_frustum_spans_the_input_image_at_each_depth_bin():
    frustum = create_frustum((1.0, 60.0, 1.0), (256, 704), (16, 44))
    assert frustum.shape == (59, 16, 44, 3)
    assert frustum[..., 2].unique().tolist() == list(np.arange(1.0, 60.0))
    assert (frustum[0, 0, 0, :2].tolist(), frustum[0, -1, -1, :2].tolist()) == ([0, 0], [703, 255])


def _augmentation(scale, crop, flip_width=None, angle=0.0):
    """BEVDet's image augmentation as a matrix on pixels: resize, crop, flip, rotate."""
    A = torch.tensor([[scale, 0.0, -crop[0]], [0.0, scale, -crop[1]], [0.0, 0.0, 1.0]])
    if flip_width is not None:
        A = torch.tensor([[-1.0, 0.0, flip_width], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ A
    c, s = np.cos(angle), np.sin(angle)
    centre = torch.tensor([[1.0, 0, 100.0], [0, 1.0, 50.0], [0, 0, 1.0]])
    spin = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float32)
    A = centre @ spin @ torch.linalg.inv(centre) @ A
    rotation = torch.eye(3)
    rotation[:2, :2] = A[:2, :2]
    translation = torch.zeros(3)
    translation[:2] = A[:2, 2]
    return rotation, translation


@pytest.mark.parametrize("channel", ["CAM_FRONT", "CAM_BACK_LEFT", "CAM_FRONT_RIGHT"])
@pytest.mark.parametrize("flip", [False, True])
def test_points_projected_and_augmented_lift_back_to_where_they_were(channel, flip):
    """3-D points in front of a camera: projected by K, moved by the augmentation, then lifted
    at their depth by frustum_to_ego, land on their ego coordinates."""
    g = torch.Generator().manual_seed(2)
    camera = torch.rand(50, 3, generator=g) * torch.tensor([20.0, 6.0, 40.0]) - torch.tensor(
        [10.0, 3.0, -1.0]
    )
    K = torch.from_numpy(N.camera_intrinsics(channel, 400, 225)).float()
    pose = torch.from_numpy(N.sensor_to_ego(channel)).float()
    pixels = camera @ K.T
    pixels = pixels / pixels[:, 2:]
    rotation, translation = _augmentation(0.44, (10.0, 30.0), 176.0 if flip else None, 0.05)
    moved = pixels @ rotation.T + translation
    frustum = torch.cat([moved[:, :2], camera[:, 2:]], -1)[:, None, None]  # (50, 1, 1, 3)
    lifted = frustum_to_ego(
        frustum, K[None, None], pose[None, None], rotation[None, None], translation[None, None]
    )[0, 0, :, 0, 0]
    expected = camera @ pose[:3, :3].T + pose[:3, 3]
    torch.testing.assert_close(lifted, expected, rtol=1e-4, atol=1e-3)


def test_the_bev_augmentation_applies_after_the_lift():
    flip_y = torch.diag(torch.tensor([1.0, -1.0, 1.0]))[None]
    frustum = create_frustum((1.0, 5.0, 1.0), (32, 64), (2, 4))
    K = torch.from_numpy(N.camera_intrinsics("CAM_FRONT_LEFT", 64, 32)).float()[None, None]
    pose = torch.from_numpy(N.sensor_to_ego("CAM_FRONT_LEFT")).float()[None, None]
    eye, zero = torch.eye(3)[None, None], torch.zeros(1, 1, 3)
    plain = frustum_to_ego(frustum, K, pose, eye, zero)
    flipped = frustum_to_ego(frustum, K, pose, eye, zero, flip_y)
    torch.testing.assert_close(flipped, plain * torch.tensor([1.0, -1.0, 1.0]))
    assert (plain[..., 1] > 0).float().mean() > 0.9  # the front-left camera looks left
