"""The KITTI Eigen evaluation protocol as named presets, computed exactly as Monodepth2 does.

A protocol says which ground-truth pixels count (depth range or ``gt > 0``, Garg crop), how the
prediction's unknown scale is fixed (per-image median scaling, or a fixed factor for stereo-trained
models) and the depth range predictions are clamped to. Every results row names its protocol.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from hybriddepth.constants import MAX_DEPTH, MIN_DEPTH, STEREO_SCALE_FACTOR
from hybriddepth.errors import ConfigError, DataError
from hybriddepth.eval.metrics import (
    DepthMetricAccumulator,
    compute_depth_errors,
    format_metrics_table,
)

GARG_CROP_FRACTIONS = (0.40810811, 0.99189189, 0.03594771, 0.96405229)
"""Garg et al.'s crop as fractions of the GT size: top and bottom rows, left and right columns."""


@dataclass(frozen=True)
class EvalProtocol:
    """How predictions are compared with ground truth; see ``PROTOCOLS`` for the presets."""

    name: str  # how results rows name this protocol, e.g. "eigen"
    min_depth: float = 1e-3  # metres; clamp floor of predictions, range mask floor (exclusive)
    max_depth: float = 80.0  # metres; clamp ceiling of predictions, range mask ceiling (exclusive)
    crop: Literal["garg"] | None = "garg"  # "garg": Garg et al.'s crop; None: the whole map
    gt_mask: Literal["range", "positive"] = "range"  # min_depth < gt < max_depth, or gt > 0
    median_scaling: bool = True  # scale each prediction by median(gt) / median(pred) on its mask
    scale_factor: float = 1.0  # fixed factor on every prediction (5.4 for stereo-trained models)
    model_min_depth: float = MIN_DEPTH  # metres; depth at the network's disparity 1 (nearest)
    model_max_depth: float = MAX_DEPTH  # metres; depth at the network's disparity 0 (farthest)

    def __post_init__(self) -> None:
        if self.crop not in ("garg", None):
            raise ConfigError(
                f"protocol {self.name!r}: crop must be 'garg' or None, got {self.crop!r}"
            )
        if self.gt_mask not in ("range", "positive"):
            raise ConfigError(
                f"protocol {self.name!r}: gt_mask must be 'range' or 'positive', "
                f"got {self.gt_mask!r}"
            )
        if not 0 < self.min_depth < self.max_depth:
            raise ConfigError(
                f"protocol {self.name!r}: need 0 < min_depth < max_depth, "
                f"got {self.min_depth} and {self.max_depth}"
            )
        if not 0 < self.model_min_depth < self.model_max_depth:
            raise ConfigError(
                f"protocol {self.name!r}: need 0 < model_min_depth < model_max_depth, "
                f"got {self.model_min_depth} and {self.model_max_depth}"
            )
        if not self.scale_factor > 0:
            raise ConfigError(
                f"protocol {self.name!r}: scale_factor must be > 0, got {self.scale_factor}"
            )


PROTOCOLS: Mapping[str, EvalProtocol] = MappingProxyType(
    {
        protocol.name: protocol
        for protocol in (
            # Eigen split, raw LiDAR GT projected per frame.
            EvalProtocol("eigen"),
            EvalProtocol("eigen_stereo", median_scaling=False, scale_factor=STEREO_SCALE_FACTOR),
            # Eigen benchmark split, improved (accumulated) GT: Monodepth2 keeps gt > 0, no crop.
            EvalProtocol("eigen_benchmark", crop=None, gt_mask="positive"),
            EvalProtocol(
                "eigen_benchmark_stereo",
                crop=None,
                gt_mask="positive",
                median_scaling=False,
                scale_factor=STEREO_SCALE_FACTOR,
            ),
        )
    }
)
"""The named presets: ``eigen`` and ``eigen_benchmark`` for monocular models (median scaling), and
their ``_stereo`` variants (no median scaling, x5.4)."""


def get_protocol(name: str) -> EvalProtocol:
    """Returns the preset called ``name``.

    Raises:
        ConfigError: no preset has that name (the message lists them).
    """
    try:
        return PROTOCOLS[name]
    except KeyError:
        raise ConfigError(
            f"unknown evaluation protocol {name!r}; expected one of {sorted(PROTOCOLS)}"
        ) from None


def _resolve(protocol: EvalProtocol | str) -> EvalProtocol:
    return get_protocol(protocol) if isinstance(protocol, str) else protocol


def garg_crop(height: int, width: int) -> tuple[int, int, int, int]:
    """Returns the Garg crop of a (height, width) map as (top, bottom, left, right) pixel bounds.

    Rows ``top:bottom`` and columns ``left:right`` are kept; the bounds truncate (int32 cast), as
    Monodepth2 does per image. For 375 x 1242 this is (153, 371, 44, 1197).
    """
    fractions = np.array(GARG_CROP_FRACTIONS) * np.array([height, height, width, width])
    top, bottom, left, right = fractions.astype(np.int32).tolist()
    return top, bottom, left, right


def eval_mask(gt_depth: np.ndarray, protocol: EvalProtocol | str) -> np.ndarray:
    """Returns the (H, W) bool mask of the GT pixels the protocol evaluates.

    Args:
        gt_depth: (H, W) ground-truth depth in metres, 0 where there is none.
        protocol: an ``EvalProtocol`` or the name of a preset.
    """
    protocol = _resolve(protocol)
    if protocol.gt_mask == "range":
        mask = (gt_depth > protocol.min_depth) & (gt_depth < protocol.max_depth)
    else:
        mask = gt_depth > 0
    if protocol.crop == "garg":
        top, bottom, left, right = garg_crop(*gt_depth.shape)
        crop = np.zeros_like(mask)
        crop[top:bottom, left:right] = True
        mask &= crop
    return mask


def prepare_prediction(
    disp: np.ndarray | torch.Tensor, gt_shape: tuple[int, int], protocol: EvalProtocol | str
) -> np.ndarray:
    """Turns a network's sigmoid disparity into a depth map of the GT's size.

    The disparity is mapped to ``[1 / model_max_depth, 1 / model_min_depth]``, resized bilinearly
    with half-pixel centres (as ``cv2.resize(..., INTER_LINEAR)``, no antialiasing) and inverted,
    the order Monodepth2 uses. The resize runs in float64: the metrics are float64 too, and the
    difference from OpenCV's float32 resize is at float32 rounding (~1e-7 relative).

    Args:
        disp: (h, w) sigmoid disparity in [0, 1], numpy or torch.
        gt_shape: (H, W) of the ground-truth map.
        protocol: an ``EvalProtocol`` or the name of a preset.

    Returns:
        (H, W) float64 depth in metres, unscaled (the protocol's scaling comes later).
    """
    protocol = _resolve(protocol)
    if disp.ndim != 2:
        raise DataError(f"disparity must be a (h, w) map; found shape {tuple(disp.shape)}")
    if isinstance(disp, torch.Tensor):
        disp_t = disp.detach().to("cpu", torch.float64)
    else:
        disp_t = torch.from_numpy(np.asarray(disp, dtype=np.float64))
    min_disp, max_disp = 1 / protocol.model_max_depth, 1 / protocol.model_min_depth
    scaled = min_disp + (max_disp - min_disp) * disp_t
    resized = F.interpolate(
        scaled[None, None], size=tuple(map(int, gt_shape)), mode="bilinear", align_corners=False
    )
    return (1 / resized[0, 0]).numpy()


@dataclass
class EvalResult:
    """What ``evaluate_depth_maps`` found.

    Attributes:
        protocol: name of the protocol used.
        num_images: number of images evaluated.
        metrics: each metric of ``METRIC_NAMES`` averaged over images.
        per_image: per image, its metrics.
        ratios: per image, its median-scaling ratio median(gt) / median(pred); empty without
            median scaling.
        ratio_median: median of ``ratios``; None without median scaling.
        ratio_std: standard deviation of ``ratios / ratio_median`` (relative, as Monodepth2 prints
            it); None without median scaling.
        per_class: with label maps, per class present: the metrics over its pixels of all images
            pooled, and ``pixels``, their count; empty without.
    """

    protocol: str
    num_images: int
    metrics: dict[str, float]
    per_image: list[dict[str, float]]
    ratios: list[float]
    ratio_median: float | None
    ratio_std: float | None
    per_class: dict[str, dict[str, float]] = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        """Returns the result as plain JSON-serialisable types."""
        return dataclasses.asdict(self)

    def table(self) -> str:
        """Returns the protocol, image count, scale ratios and the Monodepth2 metrics table."""
        extra: dict[str, object] = {"protocol": self.protocol, "images": self.num_images}
        if self.ratio_median is not None:
            extra["scale ratio"] = f"median {self.ratio_median:.3f}, std {self.ratio_std:.3f}"
        return format_metrics_table(self.metrics, extra)


def evaluate_depth_maps(
    pred_disps: Sequence[np.ndarray | torch.Tensor],
    gt_depths: Sequence[np.ndarray],
    protocol: EvalProtocol | str,
    labels: Sequence[np.ndarray] | None = None,
    classes: Sequence[str] = (),
) -> EvalResult:
    """Evaluates sigmoid disparities against GT depth maps, image by image.

    Per image: ``prepare_prediction``; the protocol's mask; the prediction times ``scale_factor``
    and then, with median scaling, times median(gt) / median(pred) on the masked pixels; clamped to
    [min_depth, max_depth]; ``compute_depth_errors``. Metrics are averaged over images.

    With ``labels``, the same scaled predictions are also scored class by class: a class's pixels
    of every image are pooled (a class may cover a handful of pixels of one image), so its row
    says where the image-averaged error comes from.

    Args:
        pred_disps: per image, an (h, w) sigmoid disparity (any resolution).
        gt_depths: per image, its (H, W) ground-truth depth in metres, 0 where there is none.
        protocol: an ``EvalProtocol`` or the name of a preset.
        labels: per image, an (H, W) map of class ids aligned with its GT (ids outside
            ``classes`` are left out of the per-class rows).
        classes: the name of each class id.

    Raises:
        DataError: the counts differ or are zero, a GT or label map does not fit, or a GT map
            has no pixel the protocol evaluates (named by index).
    """
    protocol = _resolve(protocol)
    if len(gt_depths) != len(pred_disps):
        raise DataError(
            f"GT has {len(gt_depths)} maps but there are {len(pred_disps)} predictions (one per "
            "split line); export the GT for this split"
        )
    if len(gt_depths) == 0:
        raise DataError("no image to evaluate: the predictions and GT are empty")
    if labels is not None and len(labels) != len(gt_depths):
        raise DataError(
            f"{len(labels)} label maps for {len(gt_depths)} GT maps: give one per GT map"
        )
    accumulator = DepthMetricAccumulator()
    per_image, ratios = [], []
    pooled: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
    for index, (disp, gt_depth) in enumerate(zip(pred_disps, gt_depths, strict=True)):
        gt_depth = np.asarray(gt_depth, dtype=np.float64)
        if gt_depth.ndim != 2:
            raise DataError(f"GT map {index} must be (H, W); found shape {gt_depth.shape}")
        if labels is not None and np.shape(labels[index]) != gt_depth.shape:
            raise DataError(
                f"label map {index} is {np.shape(labels[index])} but its GT map is "
                f"{gt_depth.shape}: give label maps aligned with the GT"
            )
        mask = eval_mask(gt_depth, protocol)
        if not mask.any():
            raise DataError(
                f"GT map {index} has no pixel that protocol {protocol.name!r} evaluates "
                "(no depth in range inside the crop); check the GT export for this split"
            )
        gt = gt_depth[mask]
        pred = prepare_prediction(disp, gt_depth.shape, protocol)[mask] * protocol.scale_factor
        if protocol.median_scaling:
            ratio = float(np.median(gt) / np.median(pred))
            ratios.append(ratio)
            pred *= ratio
        pred = np.clip(pred, protocol.min_depth, protocol.max_depth)
        per_image.append(accumulator.add(gt, pred))
        if labels is not None:
            ids = np.asarray(labels[index])[mask]
            for class_id in np.unique(ids):
                if 0 <= class_id < len(classes):
                    chosen = ids == class_id
                    pooled.setdefault(int(class_id), []).append((gt[chosen], pred[chosen]))
    ratio_median = float(np.median(ratios)) if ratios else None
    ratio_std = float(np.std(np.array(ratios) / ratio_median)) if ratios else None
    return EvalResult(
        protocol=protocol.name,
        num_images=accumulator.count,
        metrics=accumulator.mean(),
        per_image=per_image,
        ratios=ratios,
        ratio_median=ratio_median,
        ratio_std=ratio_std,
        per_class={
            classes[class_id]: {
                **compute_depth_errors(*map(np.concatenate, zip(*parts, strict=True))),
                "pixels": sum(len(g) for g, _ in parts),
            }
            for class_id, parts in sorted(pooled.items())
        },
    )
