"""Monodepth2's self-supervised losses (photometric reprojection with SSIM, auto-masking,
edge-aware smoothness) and ManyDepth's (the consistency loss against the teacher).

Images are (B, 3, H, W) in [0, 1]. The losses compare **un-augmented** images: the depth and pose
networks see colour-jittered inputs, but the caller passes the original frames here, so that the
photometric error measures geometry rather than the augmentation.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple, TypedDict

import torch
import torch.nn.functional as F
from torch import Tensor

from hybriddepth.constants import MAX_DEPTH, MIN_DEPTH
from hybriddepth.geometry import PinholeCamera, disp_to_depth, warp

_SSIM_C1 = 0.01**2
_SSIM_C2 = 0.03**2
# Breaks exact ties between identical frames (e.g. a static camera) in favour of neither side.
_TIE_BREAK_STD = 1e-5
# Keeps the mean-normalisation finite for an all-zero disparity.
_EPS = 1e-7


class Monodepth2Loss(TypedDict):
    """What :func:`monodepth2_loss` returns. Scalars are 0-d tensors."""

    loss: Tensor  # total to minimise (differentiable)
    photometric: Tensor  # min-reprojection term, mean over scales
    smoothness: Tensor  # unweighted edge-aware smoothness, mean over scales
    automask_fraction: Tensor  # fraction of pixels where a warped source won, scale 0 (detached)
    warped: dict[int, Tensor]  # source index -> (B, 3, H, W) warped at scale 0 (detached)


def ssim(x: Tensor, y: Tensor) -> Tensor:
    """Per-pixel SSIM **dissimilarity** ``clamp((1 - SSIM) / 2, 0, 1)``: 0 for identical images.

    Local statistics use a 3x3 box window over reflection-padded images, C1 = 0.01^2 and
    C2 = 0.03^2 (Monodepth2's choice, for images in [0, 1]).

    Args:
        x: (B, C, H, W) image.
        y: (B, C, H, W) image.

    Returns:
        (B, C, H, W) dissimilarity in [0, 1].
    """
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x = _box_mean(x)
    mu_y = _box_mean(y)
    sigma_x = _box_mean(x * x) - mu_x * mu_x
    sigma_y = _box_mean(y * y) - mu_y * mu_y
    sigma_xy = _box_mean(x * y) - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + _SSIM_C1) * (2 * sigma_xy + _SSIM_C2)
    denominator = (mu_x * mu_x + mu_y * mu_y + _SSIM_C1) * (sigma_x + sigma_y + _SSIM_C2)
    return torch.clamp((1 - numerator / denominator) / 2, 0, 1)


def _box_mean(x: Tensor) -> Tensor:
    """Means over the 3x3 windows of (B, C, H + 2, W + 2) -> (B, C, H, W), as ``avg_pool2d(x,
    3, stride=1)``, by separable sums of shifted slices: five times faster on a CPU, where
    ``avg_pool2d`` took a third of a training step, and the same to float rounding."""
    rows = x[..., :-2] + x[..., 1:-1] + x[..., 2:]
    return (rows[..., :-2, :] + rows[..., 1:-1, :] + rows[..., 2:, :]) / 9


def photometric_error(pred: Tensor, target: Tensor, alpha: float = 0.85) -> Tensor:
    """Per-pixel photometric error ``alpha * SSIM dissimilarity + (1 - alpha) * L1``.

    Args:
        pred: (B, C, H, W) synthesised (or unwarped source) image in [0, 1].
        target: (B, C, H, W) target image in [0, 1].
        alpha: Weight of the SSIM term.

    Returns:
        (B, 1, H, W) error, both terms averaged over channels.
    """
    l1 = (pred - target).abs().mean(1, keepdim=True)
    structural = ssim(pred, target).mean(1, keepdim=True)
    return alpha * structural + (1 - alpha) * l1


def edge_aware_smoothness(disp: Tensor, image: Tensor) -> Tensor:
    """Edge-aware first-order smoothness of a disparity map.

    The disparity is divided by its per-image mean first, so the term does not reward shrinking
    the (scale-ambiguous) disparity. Gradients are down-weighted by ``exp(-|image gradient|)``
    so depth edges may sit at image edges.

    Args:
        disp: (B, 1, h, w) disparity.
        image: (B, 3, h, w) image at the same resolution, in [0, 1].

    Returns:
        Scalar ``mean(|dx d| exp(-mean_c |dx I|)) + mean(|dy d| exp(-mean_c |dy I|))``.
    """
    disp = disp / (disp.mean(dim=(2, 3), keepdim=True) + _EPS)
    disp_dx, disp_dy = _finite_differences(disp)
    image_dx, image_dy = _finite_differences(image)
    weight_x = torch.exp(-image_dx.mean(1, keepdim=True))
    weight_y = torch.exp(-image_dy.mean(1, keepdim=True))
    return (disp_dx * weight_x).mean() + (disp_dy * weight_y).mean()


def min_reprojection(
    reprojection: Tensor,
    identity: Tensor | None,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """Per-pixel minimum over sources, with Monodepth2's auto-masking.

    With auto-masking, the errors of the unwarped sources join the minimum: where the scene does
    not move relative to the camera (static frames, objects moving with the car), an unwarped
    source matches better than any warp, and such pixels then carry no depth gradient.

    Args:
        reprojection: (B, S, H, W) error of each warped source.
        identity: (B, S', H, W) error of each unwarped source, or None to disable auto-masking.
            A tiny N(0, 1e-5^2) noise is added to break exact ties.
        generator: Random generator for that noise (None: the global one).

    Returns:
        ``(per_pixel, warp_chosen)``: (B, H, W) minimum error, and (B, H, W) bool, True where a
        warped source gave the minimum (all True without auto-masking).
    """
    if identity is None:
        return reprojection.min(dim=1).values, torch.ones_like(reprojection[:, 0], dtype=torch.bool)
    noise = torch.randn(
        identity.shape, generator=generator, dtype=identity.dtype, device=identity.device
    )
    combined = torch.cat([identity + noise * _TIE_BREAK_STD, reprojection], dim=1)
    per_pixel, index = combined.min(dim=1)
    return per_pixel, index >= identity.shape[1]


def monodepth2_loss(
    disps: Mapping[int, Tensor],
    target: Tensor,
    sources: Sequence[Tensor],
    poses: Sequence[Tensor],
    camera: PinholeCamera,
    target_pyramid: Mapping[int, Tensor],
    min_depth: float = MIN_DEPTH,
    max_depth: float = MAX_DEPTH,
    automask: bool = True,
    smoothness_weight: float = 1e-3,
    generator: torch.Generator | None = None,
    mask: Tensor | None = None,
) -> Monodepth2Loss:
    """Monodepth2's multi-scale self-supervised loss for one target frame.

    At each scale s the disparity is upsampled (bilinear) to the full (H, W), converted to depth,
    and every source is warped into the target; the per-pixel minimum reprojection error (with
    auto-masking) is averaged, plus ``smoothness_weight * smoothness / 2**s`` computed at the
    scale's own resolution. The total is the mean over scales.

    Args:
        disps: Scale s -> (B, 1, H/2^s, W/2^s) sigmoid disparity; must contain scale 0.
        target: (B, 3, H, W) un-augmented target frame in [0, 1].
        sources: Un-augmented source frames, each (B, 3, H, W).
        poses: One (B, 4, 4) target camera -> source camera transform per source.
        camera: intrinsics in pixels of (H, W).
        target_pyramid: Scale s -> (B, 3, H/2^s, W/2^s) un-augmented target, for smoothness.
        min_depth: Depth at disparity 1 (the depth unit of ``poses``' translations).
        max_depth: Depth at disparity 0.
        automask: Let unwarped sources join the minimum (see :func:`min_reprojection`).
        smoothness_weight: Weight of the smoothness term at scale 0.
        generator: Random generator for the auto-mask tie-breaker (None: the global one).
        mask: (B, 1, H, W) weights of the per-pixel minimum before its mean over all pixels
            (Mono-ViFI's for the pixels of an affine view that its frame fills); None: all 1.

    Returns:
        A :class:`Monodepth2Loss`.
    """
    _check_inputs(disps, sources, poses)
    # The unwarped sources do not depend on the disparity, so their error is shared by all
    # scales; only the tie-breaking noise is drawn afresh per scale, as in Monodepth2.
    identity = None
    if automask:
        identity = torch.cat([photometric_error(source, target) for source in sources], dim=1)

    terms = {}
    for scale, disp in sorted(disps.items()):
        _, warped, reprojection = _reproject(
            disp, target, sources, poses, camera, min_depth, max_depth
        )
        per_pixel, warp_chosen = min_reprojection(reprojection, identity, generator)
        if mask is not None:
            per_pixel = per_pixel * mask[:, 0]
        terms[scale] = _ScaleTerms(
            photometric=per_pixel.mean(),
            smoothness=edge_aware_smoothness(disp, target_pyramid[scale]),
            warp_chosen=warp_chosen,
            warped=warped,
        )

    total = [t.photometric + smoothness_weight * t.smoothness / 2**s for s, t in terms.items()]
    return Monodepth2Loss(
        loss=torch.stack(total).mean(),
        photometric=torch.stack([t.photometric for t in terms.values()]).mean(),
        smoothness=torch.stack([t.smoothness for t in terms.values()]).mean(),
        automask_fraction=terms[0].warp_chosen.float().mean(),
        warped={i: image.detach() for i, image in enumerate(terms[0].warped)},
    )


class ManyDepthLoss(TypedDict):
    """What :func:`manydepth_loss` returns. Scalars are 0-d tensors."""

    loss: Tensor  # total to minimise (differentiable)
    photometric: Tensor  # masked mean of the min-reprojection error, mean over scales
    consistency: Tensor  # |depth - teacher's| off the mask, mean over scales
    smoothness: Tensor  # unweighted edge-aware smoothness, mean over scales
    reprojection_fraction: Tensor  # share of pixels in the mask, scale 0 (detached)
    depth: dict[int, Tensor]  # scale -> (B, 1, H, W) depth at the full resolution
    warped: dict[int, Tensor]  # source index -> (B, 3, H, W) warped at scale 0 (detached)


def manydepth_loss(
    disps: Mapping[int, Tensor],
    target: Tensor,
    sources: Sequence[Tensor],
    poses: Sequence[Tensor],
    camera: PinholeCamera,
    target_pyramid: Mapping[int, Tensor],
    min_depth: float = MIN_DEPTH,
    max_depth: float = MAX_DEPTH,
    mask: Tensor | None = None,
    teacher_depths: Mapping[int, Tensor] | None = None,
    automask: bool = True,
    smoothness_weight: float = 1e-3,
    generator: torch.Generator | None = None,
) -> ManyDepthLoss:
    """ManyDepth's loss, for its single-frame teacher and for its multi-frame net.

    At each scale the disparity is upsampled to (H, W) and turned into depth, every source is
    warped into the target and the per-pixel minimum error over sources is taken. Unlike
    Monodepth2's, the reprojection is then **averaged over the pixels it applies to**:

    - teacher (``mask`` None): where the warp beats every unwarped source (auto-masking; with a
      tiny N(0, 1e-5^2) tie-breaker on the unwarped error), or everywhere without ``automask``;
    - multi-frame net: where ``mask`` (B, 1, H, W) is 1 (the reference: where the cost volume is
      trusted and no matching augmentation was applied; no auto-masking). Elsewhere the
      consistency term ``mean(|depth - teacher depth| * (1 - mask))`` pulls the depth to
      ``teacher_depths[scale]`` (full-resolution depths, detached here).

    Per scale: reprojection + consistency + ``smoothness_weight * smoothness / 2**s``; the total
    is the mean over scales. Arguments otherwise as :func:`monodepth2_loss`.
    """
    _check_inputs(disps, sources, poses)
    identity = None
    if mask is None and automask:
        errors = [photometric_error(source, target) for source in sources]
        identity = torch.cat(errors, dim=1).min(dim=1, keepdim=True).values
    totals, photometric, consistency, smoothness, depths = [], [], [], [], {}
    fraction, warped_0 = None, []
    for scale, disp in sorted(disps.items()):
        depth, warped, errors = _reproject(
            disp, target, sources, poses, camera, min_depth, max_depth
        )
        depths[scale] = depth
        reprojection = errors.min(dim=1, keepdim=True).values
        if mask is not None:
            use = mask.to(reprojection.dtype)
        elif identity is not None:
            noise = torch.randn(
                identity.shape, generator=generator, dtype=identity.dtype, device=identity.device
            )
            use = (reprojection <= identity + noise * _TIE_BREAK_STD).to(reprojection.dtype)
        else:
            use = torch.ones_like(reprojection)
        photometric.append((reprojection * use).sum() / (use.sum() + _EPS))
        if teacher_depths is not None:
            gap = (depth - teacher_depths[scale].detach()).abs()
            consistency.append((gap * (1 - use)).mean())
        else:
            consistency.append(reprojection.new_zeros(()))
        smoothness.append(edge_aware_smoothness(disp, target_pyramid[scale]))
        totals.append(
            photometric[-1] + consistency[-1] + smoothness_weight * smoothness[-1] / 2**scale
        )
        if scale == 0:
            fraction, warped_0 = use.detach().mean(), warped
    return ManyDepthLoss(
        loss=torch.stack(totals).mean(),
        photometric=torch.stack(photometric).mean(),
        consistency=torch.stack(consistency).mean(),
        smoothness=torch.stack(smoothness).mean(),
        reprojection_fraction=fraction,
        depth=depths,
        warped={i: image.detach() for i, image in enumerate(warped_0)},
    )


class _ScaleTerms(NamedTuple):
    photometric: Tensor  # scalar
    smoothness: Tensor  # scalar, unweighted
    warp_chosen: Tensor  # (B, H, W) bool
    warped: list[Tensor]  # per source, (B, 3, H, W)


def _reproject(
    disp: Tensor,
    target: Tensor,
    sources: Sequence[Tensor],
    poses: Sequence[Tensor],
    camera: PinholeCamera,
    min_depth: float,
    max_depth: float,
) -> tuple[Tensor, list[Tensor], Tensor]:
    """One scale's view synthesis: the disparity upsampled to the target's size as depth
    (B, 1, H, W), every source warped by it, and their photometric errors (B, S, H, W)."""
    _, depth = disp_to_depth(_upsample(disp, target), min_depth, max_depth)
    warped = [warp(src, depth, T, camera) for src, T in zip(sources, poses, strict=True)]
    return depth, warped, torch.cat([photometric_error(w, target) for w in warped], dim=1)


def _check_inputs(disps: Mapping[int, Tensor], sources: Sequence, poses: Sequence) -> None:
    if 0 not in disps:
        raise ValueError(f"disps must contain scale 0, got scales {sorted(disps)}")
    if not sources or len(sources) != len(poses):
        raise ValueError(
            f"need one pose per source, got {len(sources)} sources, {len(poses)} poses"
        )


def _upsample(disp: Tensor, like: Tensor) -> Tensor:
    """``disp`` resized bilinearly to ``like``'s (H, W), as Monodepth2 does before warping."""
    return F.interpolate(disp, size=like.shape[-2:], mode="bilinear", align_corners=False)


def _finite_differences(x: Tensor) -> tuple[Tensor, Tensor]:
    """Absolute forward differences of (B, C, h, w): (B, C, h, w-1) along x, (B, C, h-1, w) along y."""
    return (x[..., :, :-1] - x[..., :, 1:]).abs(), (x[..., :-1, :] - x[..., 1:, :]).abs()
