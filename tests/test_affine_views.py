"""Mono-ViFI's zoom-rotate-crop views: the pixel map on hand cases, views of a linear image,
the round trip back to the frame, and the camera and pose they imply against direct projection."""

import random

import pytest
import torch

from hybriddepth.affine_views import (
    AffineView,
    camera_transform,
    conjugate_pose,
    from_view,
    to_view,
    view_matrices,
)
from hybriddepth.geometry import transformation_from_parameters

H, W = 12, 20


def _apply(matrix: torch.Tensor, u: float, v: float) -> tuple[float, float]:
    x = matrix @ torch.tensor([u, v, 1.0], dtype=matrix.dtype)
    return float(x[0]), float(x[1])


def test_the_pixel_map_on_hand_cases():
    assert torch.equal(
        AffineView(1.0, 0.0, (0.0, 0.0)).matrix(H, W), torch.eye(3, dtype=torch.float64)
    )
    zoom = AffineView(2.0, 0.0, (3.0, 1.0)).matrix(H, W)
    # pixel 0 covers [-0.5, 0.5]; twice as large it covers [-1, 1] of the enlarged frame's pixels
    # centred at 0.5, then the crop moves it by (-3, -1)
    assert _apply(zoom, 0, 0) == pytest.approx((0.5 - 3, 0.5 - 1))
    assert _apply(zoom, 4, 2) == pytest.approx((8.5 - 3, 4.5 - 1))
    turn = AffineView(1.0, 90.0, (0.0, 0.0)).matrix(H, W)
    cx, cy = (W - 1) / 2, (H - 1) / 2
    assert _apply(turn, cx, cy) == pytest.approx((cx, cy))  # about the centre
    assert _apply(turn, cx + 2, cy) == pytest.approx((cx, cy - 2))  # right of it turns up


def test_a_view_of_a_linear_image_reads_it_where_the_map_says():
    v, u = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    image = (0.3 * u - 0.7 * v + 2.0)[None, None]  # bilinear sampling is exact on it
    view = AffineView(1.5, 4.0, (2.5, 1.75))
    matrix = view.matrix(H, W)
    seen, valid = to_view(image, matrix[None])
    inverse = torch.linalg.inv(matrix)
    for a_v, a_u in ((0, 0), (5, 7), (11, 19), (6, 13)):
        p_u, p_v = _apply(inverse, a_u, a_v)
        inside = 0 <= p_u <= W - 1 and 0 <= p_v <= H - 1
        assert bool(valid[0, 0, a_v, a_u]) == inside
        if inside:
            assert float(seen[0, 0, a_v, a_u]) == pytest.approx(
                0.3 * p_u - 0.7 * p_v + 2.0, abs=1e-9
            )
    assert valid.mean() > 0.9  # a zoom of 1.5 at 4 degrees stays almost wholly inside


def test_back_from_the_view_is_the_frame_where_the_view_covers_it():
    v, u = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    image = torch.stack([0.1 * u + 0.2 * v, 1.0 - 0.05 * u])[None]
    rng = random.Random(0)
    views = [AffineView.sample(H, W, rng) for _ in range(3)]
    matrices = view_matrices(views, H, W, image)
    seen, _ = to_view(image.expand(3, -1, -1, -1), matrices)
    back, covered = from_view(seen, matrices)
    assert 0.2 < covered.mean() < 0.9  # a view shows part of the frame: 1 / ratio^2 of it
    mask = covered.bool().expand_as(back)
    torch.testing.assert_close(back[mask], image.expand(3, -1, -1, -1)[mask], atol=1e-9, rtol=0)


def test_sampled_views_stay_in_mono_vifis_ranges_and_inside_the_enlarged_frame():
    rng = random.Random(1)
    for _ in range(200):
        view = AffineView.sample(H, W, rng)
        assert 1.2 <= view.ratio <= 2.0 and -5 <= view.angle <= 5
        assert (
            0 <= view.offset[0] <= (view.ratio - 1) * W
            and 0 <= view.offset[1] <= (view.ratio - 1) * H
        )


def _project(K, T, points):
    x = (K @ T)[:3] @ points
    return x[:2] / x[2:3]


def test_the_view_camera_and_the_conjugated_pose_pair_the_same_pixels():
    """A pixel p of the target frame at depth Z lands at p_src in the source frame under T; in
    the views, V p at depth Z / ratio lands under the conjugated pose at V p_src."""
    torch.manual_seed(0)
    K = torch.tensor(
        [[0.58 * W, 0, 0.5 * W, 0], [0, 1.92 * H, 0.5 * H, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
        dtype=torch.float64,
    )
    T = transformation_from_parameters(
        torch.tensor([[[0.02, -0.05, 0.01]]], dtype=torch.float64),
        torch.tensor([[[0.1, -0.05, 0.9]]], dtype=torch.float64),
    )[0]
    view = AffineView(1.7, -3.0, (4.0, 2.0))
    V = view.matrix(H, W)
    C = camera_transform(K[None], V[None], torch.tensor([view.ratio], dtype=torch.float64))[0]
    assert torch.allclose(C[2], torch.tensor([0, 0, 1 / view.ratio], dtype=torch.float64))
    T_view = conjugate_pose(T[None], C[None])[0]
    pixels = torch.tensor(
        [[3.0, 7.0, 15.0], [2.0, 6.0, 10.0], [1.0, 1.0, 1.0]], dtype=torch.float64
    )
    depth = torch.tensor([4.0, 11.0, 30.0], dtype=torch.float64)
    inv_K = torch.linalg.inv(K)
    points = torch.cat([depth * (inv_K[:3, :3] @ pixels), torch.ones(1, 3, dtype=torch.float64)])
    source = _project(K, T, points)
    seen = V @ pixels
    view_points = torch.cat(
        [(depth / view.ratio) * (inv_K[:3, :3] @ seen), torch.ones(1, 3, dtype=torch.float64)]
    )
    expected = (V @ torch.cat([source, torch.ones(1, 3, dtype=torch.float64)]))[:2]
    torch.testing.assert_close(_project(K, T_view, view_points), expected, atol=1e-9, rtol=0)
    # without the conjugation the views would not pair
    assert not torch.allclose(_project(K, T, view_points), expected, atol=1e-3)
