"""Camera geometry against closed forms, and its gradients against finite differences."""

import math

import pytest
import torch
from torch.autograd import gradcheck

from hybriddepth.geometry import (
    PinholeCamera,
    backproject,
    disp_to_depth,
    project,
    rotation_from_axisangle,
    transformation_from_parameters,
    translation_matrix,
    warp,
)

DOUBLE = torch.float64


def intrinsics(fx: float, fy: float, cx: float, cy: float, batch: int = 1, dtype=DOUBLE):
    """(K, inv_K), each (batch, 4, 4), in pixels."""
    K = torch.eye(4, dtype=dtype)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = fx, fy, cx, cy
    K = K.expand(batch, 4, 4).clone()
    return K, torch.linalg.inv(K)


def skew(w: torch.Tensor) -> torch.Tensor:
    """(B, 3) -> (B, 3, 3) cross-product matrices."""
    x, y, z = w.unbind(1)
    zero = torch.zeros_like(x)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=1).view(-1, 3, 3)


def small_pose(batch: int, generator: torch.Generator) -> torch.Tensor:
    axisangle = 0.02 * torch.randn(batch, 1, 3, dtype=DOUBLE, generator=generator)
    translation = 0.1 * torch.randn(batch, 1, 3, dtype=DOUBLE, generator=generator)
    return transformation_from_parameters(axisangle, translation)


def test_disp_to_depth_endpoints_and_inverse_depth():
    disp = torch.tensor([0.0, 0.5, 1.0])
    scaled, depth = disp_to_depth(disp, min_depth=0.1, max_depth=100.0)
    assert depth[0].item() == pytest.approx(100.0)
    assert depth[2].item() == pytest.approx(0.1)
    assert scaled[1].item() == pytest.approx(0.01 + 9.99 * 0.5)
    torch.testing.assert_close(scaled * depth, torch.ones(3))


def test_rotation_90_degrees_about_z():
    rotation = rotation_from_axisangle(torch.tensor([[[0.0, 0.0, math.pi / 2]]], dtype=DOUBLE))
    expected = torch.tensor(
        [[0.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
        dtype=DOUBLE,
    )
    # The 1e-7 added to the angle when normalising the axis shortens it by ~1e-7 relative.
    torch.testing.assert_close(rotation[0], expected, atol=1e-6, rtol=0)


def test_rotation_matches_matrix_exponential_of_the_axis_angle():
    generator = torch.Generator().manual_seed(0)
    axisangle = torch.randn(5, 1, 3, dtype=DOUBLE, generator=generator)
    rotation = rotation_from_axisangle(axisangle)
    torch.testing.assert_close(
        rotation[:, :3, :3], torch.linalg.matrix_exp(skew(axisangle[:, 0])), atol=1e-6, rtol=0
    )
    torch.testing.assert_close(
        rotation[:, 3], torch.tensor([0.0, 0, 0, 1], dtype=DOUBLE).expand(5, 4)
    )


def test_rotation_is_identity_with_finite_gradient_at_zero_angle():
    axisangle = torch.zeros(1, 1, 3, requires_grad=True)
    rotation = rotation_from_axisangle(axisangle)
    rotation.sum().backward()
    torch.testing.assert_close(rotation[0], torch.eye(4))
    assert torch.isfinite(axisangle.grad).all()


def test_transformation_applies_rotation_then_translation():
    axisangle = torch.tensor([[[0.1, -0.2, 0.3]]], dtype=DOUBLE)
    translation = torch.tensor([[[1.0, 2.0, -3.0]]], dtype=DOUBLE)
    transform = transformation_from_parameters(axisangle, translation)
    torch.testing.assert_close(transform[:, :3, :3], rotation_from_axisangle(axisangle)[:, :3, :3])
    torch.testing.assert_close(transform[:, :3, 3], translation[:, 0])
    torch.testing.assert_close(translation_matrix(translation)[:, :3, 3], translation[:, 0])


def test_inverted_transformation_is_the_matrix_inverse():
    generator = torch.Generator().manual_seed(1)
    axisangle = torch.randn(4, 1, 3, dtype=DOUBLE, generator=generator)
    translation = torch.randn(4, 1, 3, dtype=DOUBLE, generator=generator)
    forward = transformation_from_parameters(axisangle, translation)
    inverse = transformation_from_parameters(axisangle, translation, invert=True)
    # Not to machine precision: the 1e-7 in the axis normalisation makes R orthogonal only to ~1e-7.
    torch.testing.assert_close(inverse, torch.linalg.inv(forward), atol=1e-6, rtol=0)
    eye = torch.eye(4, dtype=DOUBLE).expand(4, 4, 4)
    torch.testing.assert_close(inverse @ forward, eye, atol=1e-6, rtol=0)


def test_backproject_then_project_with_identity_pose_returns_the_pixel_grid():
    height, width = 5, 7
    generator = torch.Generator().manual_seed(2)
    depth = 1 + 9 * torch.rand(2, 1, height, width, dtype=DOUBLE, generator=generator)
    K, inv_K = intrinsics(6.0, 5.0, 3.2, 2.1, batch=2)
    grid = project(backproject(depth, inv_K), K, torch.eye(4, dtype=DOUBLE)[None], height, width)
    # align_corners=True: the corner pixel centres map to exactly -1 and 1.
    xs = torch.linspace(-1, 1, width, dtype=DOUBLE).expand(2, height, width)
    ys = torch.linspace(-1, 1, height, dtype=DOUBLE)[:, None].expand(2, height, width)
    # Exact up to the 1e-7 added to z before the division (relative 1e-7/depth).
    torch.testing.assert_close(grid, torch.stack([xs, ys], dim=-1), atol=1e-6, rtol=0)


def test_backproject_gives_depth_along_the_optical_axis():
    depth = torch.full((1, 1, 2, 3), 4.0)
    _, inv_K = intrinsics(2.0, 2.0, 1.0, 0.5, dtype=torch.float32)
    points = backproject(depth, inv_K)
    assert points.shape == (1, 4, 6)
    torch.testing.assert_close(points[0, 2], torch.full((6,), 4.0))
    torch.testing.assert_close(points[0, 3], torch.ones(6))
    # Pixel (u=2, v=1) is the last in row-major order: x = (2 - 1) * 4 / 2, y = (1 - 0.5) * 4 / 2.
    torch.testing.assert_close(points[0, :2, -1], torch.tensor([2.0, 1.0]))


def test_warp_with_identity_pose_reproduces_the_source():
    generator = torch.Generator().manual_seed(3)
    source = torch.rand(2, 3, 6, 9, dtype=DOUBLE, generator=generator)
    depth = 0.5 + 20 * torch.rand(2, 1, 6, 9, dtype=DOUBLE, generator=generator)
    K, inv_K = intrinsics(7.0, 7.0, 4.0, 2.5, batch=2)
    identity = torch.eye(4, dtype=DOUBLE).expand(2, 4, 4)
    torch.testing.assert_close(
        warp(source, depth, identity, PinholeCamera(K, inv_K)), source, atol=1e-6, rtol=0
    )


def test_warp_under_x_translation_shifts_by_focal_times_baseline_over_depth():
    height, width, focal, depth_value, shift = 8, 16, 10.0, 5.0, 3
    generator = torch.Generator().manual_seed(4)
    image = torch.rand(1, 3, height, width, dtype=DOUBLE, generator=generator)
    depth = torch.full((1, 1, height, width), depth_value, dtype=DOUBLE)
    K, inv_K = intrinsics(focal, focal, 7.5, 3.5)
    T = translation_matrix(torch.tensor([[[shift * depth_value / focal, 0.0, 0.0]]], dtype=DOUBLE))
    warped = warp(image, depth, T, PinholeCamera(K, inv_K))
    # Target pixel u samples the source at u + shift; the last `shift` columns leave the image.
    # (Up to the 1e-7 added to z before the perspective division.)
    expected = torch.roll(image, shifts=-shift, dims=-1)
    torch.testing.assert_close(
        warped[..., : width - shift], expected[..., : width - shift], atol=1e-6, rtol=0
    )
    torch.testing.assert_close(
        warped[..., width - shift :], image[..., -1:].expand(-1, -1, -1, shift)
    )


def test_warp_keeps_float32_and_rejects_mismatched_sizes():
    K, inv_K = intrinsics(4.0, 4.0, 2.0, 2.0, dtype=torch.float32)
    source = torch.rand(1, 3, 4, 5)
    out = warp(source, torch.ones(1, 1, 4, 5), torch.eye(4)[None], PinholeCamera(K, inv_K))
    assert out.dtype == torch.float32 and out.shape == source.shape
    with pytest.raises(ValueError, match="share"):
        warp(
            torch.rand(1, 3, 8, 10),
            torch.ones(1, 1, 4, 5),
            torch.eye(4)[None],
            PinholeCamera(K, inv_K),
        )


# --- gradients (double precision, small sizes) --------------------------------------------------


def test_gradcheck_rotation_and_transformation():
    generator = torch.Generator().manual_seed(5)
    axisangle = torch.randn(2, 1, 3, dtype=DOUBLE, generator=generator).requires_grad_()
    tiny = (1e-3 * torch.randn(2, 1, 3, dtype=DOUBLE, generator=generator)).requires_grad_()
    translation = torch.randn(2, 1, 3, dtype=DOUBLE, generator=generator).requires_grad_()
    assert gradcheck(rotation_from_axisangle, (axisangle,))
    assert gradcheck(rotation_from_axisangle, (tiny,), eps=1e-9, atol=1e-5)
    for invert in (False, True):
        assert gradcheck(
            lambda a, t, invert=invert: transformation_from_parameters(a, t, invert),
            (axisangle, translation),
        )


def test_gradcheck_backproject_and_project():
    generator = torch.Generator().manual_seed(6)
    height, width = 3, 4
    depth = (
        1 + torch.rand(2, 1, height, width, dtype=DOUBLE, generator=generator)
    ).requires_grad_()
    K, inv_K = intrinsics(3.0, 3.0, 1.5, 1.0, batch=2)
    assert gradcheck(backproject, (depth, inv_K.clone().requires_grad_()))
    points = backproject(depth, inv_K).detach().requires_grad_()
    T = small_pose(2, generator).requires_grad_()
    assert gradcheck(
        lambda p, k, t: project(p, k, t, height, width), (points, K.clone().requires_grad_(), T)
    )


def test_gradcheck_warp_with_respect_to_depth_and_source():
    generator = torch.Generator().manual_seed(7)
    height, width = 4, 5
    source = torch.rand(1, 2, height, width, dtype=DOUBLE, generator=generator).requires_grad_()
    depth = (
        2 + torch.rand(1, 1, height, width, dtype=DOUBLE, generator=generator)
    ).requires_grad_()
    K, inv_K = intrinsics(4.0, 4.0, 2.0, 1.5)
    T = small_pose(1, generator)
    assert gradcheck(lambda s, d: warp(s, d, T, PinholeCamera(K, inv_K)), (source, depth))
