"""Monodepth2's and ManyDepth's losses on hand-computed cases and on a frame pair of the
procedural world."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from hybriddepth.data.io import read_rgb, read_uint16_png
from hybriddepth.data.kitti import read_calib_file, read_poses_file
from hybriddepth.data.synthetic import generate_world, resolve_config
from hybriddepth.geometry import (
    PinholeCamera,
    backproject,
    project,
    transformation_from_parameters,
    warp,
)
from hybriddepth.losses import (
    edge_aware_smoothness,
    manydepth_loss,
    min_reprojection,
    monodepth2_loss,
    photometric_error,
    ssim,
)

SCALES = (0, 1, 2, 3)


def constant_image(values, height=5, width=6):
    """(1, C, H, W) double image whose channel c is values[c] everywhere.

    Double, because in float32 the variance E[x^2] - E[x]^2 of a constant cancels to ~1e-8
    instead of 0, which against C2 = 9e-4 moves SSIM by ~1e-5.
    """
    return torch.tensor(values, dtype=torch.float64)[None, :, None, None].expand(
        1, -1, height, width
    )


def pyramid(image: torch.Tensor) -> dict[int, torch.Tensor]:
    """Scale s -> image downsampled by 2^s (area averaging, an antialiased resize)."""
    return {s: F.interpolate(image, scale_factor=0.5**s, mode="area") for s in SCALES}


# --- SSIM and photometric error -----------------------------------------------------------------


def test_ssim_of_identical_images_is_zero():
    image = torch.rand(2, 3, 7, 9, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(ssim(image, image), torch.zeros_like(image), atol=1e-6, rtol=0)


def test_ssim_of_textured_images_matches_a_window_by_window_computation():
    """Monodepth2's SSIM: 3x3 box statistics of the reflection-padded images, from a plain loop
    over every pixel's window in float64."""
    gen = torch.Generator().manual_seed(3)
    x, y = torch.rand(2, 1, 2, 5, 7, generator=gen)
    px, py = (
        np.pad(t.double().numpy(), ((0, 0), (0, 0), (1, 1), (1, 1)), "reflect") for t in (x, y)
    )
    expected = np.zeros(x.shape)
    for b, c, i, j in np.ndindex(*x.shape):
        wx, wy = px[b, c, i : i + 3, j : j + 3], py[b, c, i : i + 3, j : j + 3]
        mx, my = wx.mean(), wy.mean()
        vx, vy = (wx * wx).mean() - mx * mx, (wy * wy).mean() - my * my
        cxy = (wx * wy).mean() - mx * my
        value = ((2 * mx * my + 0.01**2) * (2 * cxy + 0.03**2)) / (
            (mx * mx + my * my + 0.01**2) * (vx + vy + 0.03**2)
        )
        expected[b, c, i, j] = np.clip((1 - value) / 2, 0, 1)
    # float32 statistics (E[x^2] - E[x]^2) leave errors of a few 1e-6
    torch.testing.assert_close(ssim(x, y).double(), torch.from_numpy(expected), atol=1e-5, rtol=0)


def test_ssim_of_two_constant_images_matches_the_formula():
    # Zero variances leave SSIM = (2ab + C1) / (a^2 + b^2 + C1) for constants a and b.
    a, b = 0.2, 0.6
    expected = (1 - (2 * a * b + 0.01**2) / (a**2 + b**2 + 0.01**2)) / 2
    value = ssim(constant_image([a]), constant_image([b]))
    assert value.shape == (1, 1, 5, 6)
    torch.testing.assert_close(value, torch.full_like(value, expected), atol=1e-6, rtol=0)


def test_photometric_error_of_constant_offsets():
    target = torch.rand(1, 3, 6, 8, generator=torch.Generator().manual_seed(1))
    offsets = torch.tensor([0.1, -0.2, 0.3])[None, :, None, None]
    error = photometric_error(target + offsets, target, alpha=0.0)
    assert error.shape == (1, 1, 6, 8)
    torch.testing.assert_close(error, torch.full_like(error, 0.2))

    a, b = 0.2, 0.6
    structural = (1 - (2 * a * b + 0.01**2) / (a**2 + b**2 + 0.01**2)) / 2
    error = photometric_error(constant_image([a] * 3), constant_image([b] * 3))
    expected = 0.85 * structural + 0.15 * (b - a)
    torch.testing.assert_close(error, torch.full_like(error, expected), atol=1e-6, rtol=0)


# --- smoothness ---------------------------------------------------------------------------------


def ramp(height=4, width=9, offset=1.0, slope=0.5):
    """(1, 1, H, W) disparity offset + slope * u, and its closed-form normalised x-gradient."""
    u = torch.arange(width, dtype=torch.float32)
    disp = (offset + slope * u).expand(1, 1, height, width)
    return disp, slope / (offset + slope * (width - 1) / 2)


def test_smoothness_of_constant_disparity_is_zero():
    image = torch.rand(1, 3, 4, 9, generator=torch.Generator().manual_seed(2))
    assert edge_aware_smoothness(torch.full((1, 1, 4, 9), 0.3), image).item() == 0.0


def test_smoothness_of_a_ramp_on_a_flat_image_is_its_normalised_slope():
    disp, gradient = ramp()
    value = edge_aware_smoothness(disp, torch.full((1, 3, 4, 9), 0.5))
    assert value.item() == pytest.approx(gradient, rel=1e-5)
    # Mean normalisation: scaling the disparity changes nothing.
    assert edge_aware_smoothness(10 * disp, torch.zeros(1, 3, 4, 9)).item() == pytest.approx(
        gradient, rel=1e-5
    )


def test_smoothness_is_suppressed_by_exp_of_the_image_edge():
    height, width, step = 4, 9, 0.5
    disp, gradient = ramp(height, width)
    image = torch.zeros(1, 3, height, width)
    image[..., 5:] = step  # one edge, between columns 4 and 5, of the W-1 horizontal differences
    value = edge_aware_smoothness(disp, image)
    expected = gradient * ((width - 2) + math.exp(-step)) / (width - 1)
    assert value.item() == pytest.approx(expected, rel=1e-5)


# --- minimum reprojection and auto-masking ------------------------------------------------------


def test_min_reprojection_prefers_a_lower_identity_error():
    reprojection = torch.tensor([[[[0.3, 0.2]], [[0.4, 0.1]]]])  # (B=1, S=2, H=1, W=2)
    identity = torch.tensor([[[[0.1, 0.9]], [[0.5, 0.8]]]])
    per_pixel, warp_chosen = min_reprojection(
        reprojection, identity, torch.Generator().manual_seed(0)
    )
    assert per_pixel.shape == warp_chosen.shape == (1, 1, 2)
    torch.testing.assert_close(per_pixel, torch.tensor([[[0.1, 0.1]]]), atol=1e-4, rtol=0)
    assert warp_chosen.tolist() == [[[False, True]]]


def test_min_reprojection_without_automask_is_the_plain_minimum():
    reprojection = torch.rand(2, 3, 4, 5, generator=torch.Generator().manual_seed(3))
    per_pixel, warp_chosen = min_reprojection(reprojection, None)
    torch.testing.assert_close(per_pixel, reprojection.min(dim=1).values)
    assert warp_chosen.dtype == torch.bool and warp_chosen.all()


def test_min_reprojection_tie_breaker_follows_the_generator():
    errors = torch.zeros(1, 2, 3, 3)
    first = min_reprojection(errors, errors, torch.Generator().manual_seed(4))
    again = min_reprojection(errors, errors, torch.Generator().manual_seed(4))
    torch.testing.assert_close(first[0], again[0])
    assert torch.equal(first[1], again[1])
    assert 0 < first[0].abs().max() < 1e-4  # the tie-breaker is tiny and present


# --- the full loss ------------------------------------------------------------------------------


def smooth_texture(generator, height=16, width=32):
    """(1, 3, H, W) low-frequency random texture in [0, 1]."""
    coarse = torch.rand(1, 3, height // 4, width // 4, generator=generator)
    return F.interpolate(coarse, size=(height, width), mode="bicubic", align_corners=False).clamp(
        0, 1
    )


def test_monodepth2_loss_is_finite_and_differentiable_in_disparity_and_pose():
    generator = torch.Generator().manual_seed(5)
    target = smooth_texture(generator)
    sources = [torch.roll(target, 1, dims=-1), torch.roll(target, -1, dims=-1)]
    K = torch.tensor([[[16.0, 0, 15.5, 0], [0, 16.0, 7.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]]])
    logits = {s: torch.zeros(1, 1, 16 // 2**s, 32 // 2**s, requires_grad=True) for s in SCALES}
    # Not exactly 0: there Monodepth2's Rodrigues (axis = w / (|w| + 1e-7)) has zero gradient.
    axisangle = torch.full((2, 1, 3), 1e-3, requires_grad=True)
    translation = torch.tensor([[[0.01, 0.0, 0.0]], [[-0.01, 0.0, 0.0]]], requires_grad=True)
    transforms = transformation_from_parameters(axisangle, translation)
    out = monodepth2_loss(
        {s: torch.sigmoid(logit) for s, logit in logits.items()},
        target,
        sources,
        [transforms[:1], transforms[1:]],
        PinholeCamera.from_K(K),
        pyramid(target),
        generator=generator,
    )
    for key in ("loss", "photometric", "smoothness", "automask_fraction"):
        assert out[key].ndim == 0 and torch.isfinite(out[key]), key
    assert 0 < out["automask_fraction"] <= 1
    assert sorted(out["warped"]) == [0, 1] and out["warped"][0].shape == target.shape
    assert not out["warped"][0].requires_grad
    out["loss"].backward()
    for name, leaf in [
        *((f"disp {s}", v) for s, v in logits.items()),
        ("translation", translation),
    ]:
        assert torch.isfinite(leaf.grad).all() and leaf.grad.abs().sum() > 0, name
    assert torch.isfinite(axisangle.grad).all() and axisangle.grad.abs().sum() > 0


def test_monodepth2_loss_without_automask_uses_every_pixel():
    generator = torch.Generator().manual_seed(6)
    target = smooth_texture(generator)
    K = torch.tensor([[[16.0, 0, 15.5, 0], [0, 16.0, 7.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]]])
    source = smooth_texture(generator)
    out = monodepth2_loss(
        {0: torch.full((1, 1, 16, 32), 0.5)},
        target,
        [source],
        [torch.eye(4)[None]],
        PinholeCamera.from_K(K),
        {0: target},
        automask=False,
    )
    assert out["automask_fraction"].item() == 1.0
    # Identity pose: the warp is the source itself, and the loss its photometric error; both
    # expected values come from the source, not from what the loss warped.
    torch.testing.assert_close(out["warped"][0], source, atol=1e-5, rtol=0)
    expected = photometric_error(source, target).mean()
    torch.testing.assert_close(out["photometric"], expected)


def _identity_setup(generator: torch.Generator):
    target = smooth_texture(generator)
    K = torch.tensor([[[16.0, 0, 15.5, 0], [0, 16.0, 7.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]]])
    common = dict(
        target=target,
        sources=[smooth_texture(generator)],
        poses=[torch.eye(4)[None]],
        camera=PinholeCamera.from_K(K),
        target_pyramid={0: target},
    )
    return target, common


def test_manydepth_multi_frame_loss_masks_reprojection_and_pulls_to_the_teacher_elsewhere():
    target, common = _identity_setup(torch.Generator().manual_seed(7))
    mask = torch.zeros(1, 1, 16, 32)
    mask[..., :, 8:] = 1  # the cost volume is trusted on the right three quarters
    disp = torch.full((1, 1, 16, 32), 0.5, requires_grad=True)
    teacher = torch.full((1, 1, 16, 32), 2.0, requires_grad=True)
    out = manydepth_loss({0: disp}, mask=mask, teacher_depths={0: teacher}, **common)
    # identity pose: the warp is the source, its error the photometric error, averaged over the
    # mask only (not over every pixel, as Monodepth2's loss averages)
    error = photometric_error(common["sources"][0], target)
    torch.testing.assert_close(out["photometric"], (error * mask).sum() / mask.sum())
    depth = 1 / (1 / 100 + (1 / 0.1 - 1 / 100) * 0.5)
    torch.testing.assert_close(out["consistency"], torch.tensor(abs(depth - 2.0) * 0.25))
    assert out["smoothness"].item() == 0.0  # constant disparity
    torch.testing.assert_close(out["loss"], out["photometric"] + out["consistency"])
    assert out["reprojection_fraction"].item() == 0.75
    out["loss"].backward()
    assert disp.grad.abs().sum() > 0 and teacher.grad is None  # the teacher is a fixed target


def test_manydepth_teacher_loss_drops_auto_masked_pixels_and_averages_over_the_rest():
    generator = torch.Generator().manual_seed(8)
    target, common = _identity_setup(generator)
    disps = {0: torch.full((1, 1, 16, 32), 0.5)}
    plain = manydepth_loss(disps, automask=False, **common)
    error = photometric_error(common["sources"][0], target)
    torch.testing.assert_close(plain["photometric"], error.mean())
    assert plain["reprojection_fraction"].item() == 1.0 and plain["consistency"].item() == 0
    # identity pose: every warp equals its unwarped source, so the tie-breaker decides: about
    # half of the pixels are kept, and their mean error is what the loss averages
    big = torch.Generator().manual_seed(9)
    target = smooth_texture(big, 64, 128)
    K = common["camera"].K * torch.tensor([4.0, 4.0, 1.0, 1.0])[:, None]
    masked = manydepth_loss(
        {0: torch.full((1, 1, 64, 128), 0.5)},
        target,
        [target.flip(-1)],
        [torch.eye(4)[None]],
        PinholeCamera.from_K(K),
        {0: target},
        generator=torch.Generator().manual_seed(0),
    )
    assert 0.45 < masked["reprojection_fraction"].item() < 0.55
    kept = photometric_error(target.flip(-1), target)
    assert kept.min() < masked["photometric"] < kept.max()


def test_monodepth2_loss_rejects_missing_scale_zero_and_unpaired_poses():
    image, K = torch.rand(1, 3, 8, 8), torch.eye(4)[None]
    with pytest.raises(ValueError, match="scale 0"):
        monodepth2_loss({1: torch.rand(1, 1, 4, 4)}, image, [image], [K], K, K, pyramid(image))
    with pytest.raises(ValueError, match="one pose per source"):
        monodepth2_loss({0: torch.rand(1, 1, 8, 8)}, image, [image], [], K, K, pyramid(image))


# --- a frame pair of the procedural world -------------------------------------------------------


class WorldPair:
    """Frames 1-3 of image_02 in drive 1 of a tiny world, with true depth, K and camera-2 poses."""

    def __init__(self, root: Path):
        date_dir = root / "kitti" / "2030_01_01"
        self.drive = date_dir / "2030_01_01_drive_0001_sync"
        P = read_calib_file(date_dir / "calib_cam_to_cam.txt")["P_rect_02"].reshape(3, 4)
        K = np.eye(4)
        K[:3, :3] = P[:, :3]
        # P_rect_02 = K [I | t]: camera 2 sits at -t in rectified camera 0's coordinates.
        camera2_in_camera0 = np.eye(4)
        camera2_in_camera0[:3, 3] = -np.linalg.inv(P[:, :3]) @ P[:, 3]
        self.camera2_to_world = read_poses_file(self.drive / "poses.txt") @ camera2_in_camera0
        self.camera = PinholeCamera.from_K(torch.tensor(K, dtype=torch.float32)[None])
        depth_png = self.drive / "proj_depth" / "groundtruth" / "image_02" / "0000000002.png"
        depth = read_uint16_png(depth_png).astype(np.float32) / 256  # 0 = sky
        self.depth = torch.from_numpy(depth)[None, None]

    def image(self, frame: int) -> torch.Tensor:
        """(1, 3, H, W) in [0, 1]."""
        rgb = np.asarray(read_rgb(self.drive / "image_02" / "data" / f"{frame:010d}.png"))
        return torch.from_numpy(rgb.astype(np.float32) / 255).permute(2, 0, 1)[None]

    def target_to(self, source: int, target: int = 2) -> torch.Tensor:
        """(1, 4, 4) target camera -> source camera."""
        T = np.linalg.inv(self.camera2_to_world[source]) @ self.camera2_to_world[target]
        return torch.tensor(T, dtype=torch.float32)[None]


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> WorldPair:
    root = tmp_path_factory.mktemp("world")
    generate_world(root, resolve_config("tiny", seed=3), progress=False)
    return WorldPair(root)


def test_true_depth_and_pose_warp_the_next_frame_onto_the_target(world):
    target, source, T = world.image(2), world.image(3), world.target_to(3)
    depth = world.depth.clamp(min=1e-3)  # sky pixels are masked out below
    height, width = depth.shape[-2:]
    grid = project(backproject(depth, world.camera.inv_K), world.camera.K, T, height, width)
    mask = (world.depth > 0) & (grid.abs() <= 1).all(dim=-1)[:, None]
    assert mask.float().mean() > 0.5

    warped = warp(source, depth, T, world.camera)
    error_warped = photometric_error(warped, target)[mask].mean()
    error_unwarped = photometric_error(source, target)[mask].mean()
    assert error_warped < 0.5 * error_unwarped
    l1_warped = (warped - target).abs().mean(1, keepdim=True)[mask].mean()
    l1_unwarped = (source - target).abs().mean(1, keepdim=True)[mask].mean()
    assert l1_warped < 0.5 * l1_unwarped


def test_monodepth2_loss_is_lower_for_the_true_disparity(world):
    min_depth, max_depth = 0.1, 100.0
    # Invert disp_to_depth; sky (no depth) gets disparity 0, the farthest depth.
    inverse_depth = torch.where(world.depth > 0, 1 / world.depth.clamp(min=1e-3), 1 / max_depth)
    true_disp = ((inverse_depth - 1 / max_depth) / (1 / min_depth - 1 / max_depth)).clamp(0, 1)
    target = world.image(2)

    def loss(disp_at_0: torch.Tensor) -> float:
        disps = {s: F.interpolate(disp_at_0, scale_factor=0.5**s, mode="area") for s in SCALES}
        out = monodepth2_loss(
            disps,
            target,
            [world.image(1), world.image(3)],
            [world.target_to(1), world.target_to(3)],
            world.camera,
            pyramid(target),
            min_depth=min_depth,
            max_depth=max_depth,
            generator=torch.Generator().manual_seed(0),
        )
        return out["loss"].item()

    assert loss(true_disp) < 0.5 * loss(torch.full_like(true_disp, 0.2))
