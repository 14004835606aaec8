"""Depth error metrics of the Eigen protocol: pure functions on valid pixels, and an accumulator.

The functions take only the pixels that count (masking, cropping and scaling are the protocol's
job, see :mod:`hybriddepth.eval.protocol`), so they can be checked against arithmetic done by hand.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

from hybriddepth.errors import DataError

METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
"""The metrics in the order of the Monodepth2 results table (errors first, then accuracies)."""

ArrayLike = np.ndarray | torch.Tensor


def _as_float64(values: ArrayLike, name: str) -> np.ndarray:
    """Returns ``values`` flattened to a float64 numpy vector, rejecting depths that are not > 0."""
    if isinstance(values, torch.Tensor):
        values = values.detach().cpu().numpy()
    flat = np.asarray(values, dtype=np.float64).reshape(-1)
    if flat.size == 0:
        raise DataError(f"{name} must hold at least one valid pixel; found none")
    if not np.all(np.isfinite(flat) & (flat > 0)):
        raise DataError(
            f"{name} depths must be finite and > 0 (mask and clamp first); "
            f"found values in [{flat.min()}, {flat.max()}]"
        )
    return flat


def compute_depth_errors(gt: ArrayLike, pred: ArrayLike) -> dict[str, float]:
    """Computes the Eigen depth metrics of one image, in float64.

    Args:
        gt: (P,) ground-truth depths of the valid pixels, metres, > 0.
        pred: (P,) predicted depths of the same pixels, metres, > 0 (already scaled and clamped).

    Returns:
        ``{name: value for name in METRIC_NAMES}``: abs_rel mean(|g-p|/g), sq_rel mean((g-p)^2/g),
        rmse sqrt(mean((g-p)^2)) in metres, rmse_log sqrt(mean((ln g - ln p)^2)), and a1, a2, a3
        the fraction of pixels with max(g/p, p/g) < 1.25, 1.25^2, 1.25^3.

    Raises:
        DataError: the inputs differ in size, are empty, or hold a depth that is not finite and > 0.
    """
    g = _as_float64(gt, "gt")
    p = _as_float64(pred, "pred")
    if g.shape != p.shape:
        raise DataError(f"gt and pred must hold the same pixels; found {g.size} and {p.size}")
    diff = g - p
    ratio = np.maximum(g / p, p / g)
    return {
        "abs_rel": float(np.mean(np.abs(diff) / g)),
        "sq_rel": float(np.mean(diff**2 / g)),
        "rmse": float(np.sqrt(np.mean(diff**2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2))),
        "a1": float(np.mean(ratio < 1.25)),
        "a2": float(np.mean(ratio < 1.25**2)),
        "a3": float(np.mean(ratio < 1.25**3)),
    }


class DepthMetricAccumulator:
    """Averages per-image metrics over images (each image weighs the same, whatever its pixels).

    Attributes:
        count: number of images added.

    Example:
        >>> acc = DepthMetricAccumulator()
        >>> _ = acc.add(np.array([1.0, 2.0]), np.array([1.0, 2.0]))
        >>> acc.count, acc.mean()["abs_rel"]
        (1, 0.0)
    """

    def __init__(self) -> None:
        self._sums = dict.fromkeys(METRIC_NAMES, 0.0)
        self.count = 0

    def add(
        self, metrics_or_gt: Mapping[str, float] | ArrayLike, pred: ArrayLike | None = None
    ) -> dict[str, float]:
        """Adds one image, given either its metrics or its valid pixels.

        Args:
            metrics_or_gt: a metrics mapping holding every key of ``METRIC_NAMES`` (other keys are
                ignored), or (P,) ground-truth depths in metres when ``pred`` is given.
            pred: (P,) predicted depths in metres, or None when passing metrics.

        Returns:
            The image's metrics, as added.
        """
        if pred is None:
            if not isinstance(metrics_or_gt, Mapping):
                raise TypeError("add() takes a metrics mapping, or gt and pred arrays")
            missing = [name for name in METRIC_NAMES if name not in metrics_or_gt]
            if missing:
                raise KeyError(f"metrics lack {missing}; expected all of {list(METRIC_NAMES)}")
            metrics = {name: float(metrics_or_gt[name]) for name in METRIC_NAMES}
        else:
            metrics = compute_depth_errors(metrics_or_gt, pred)
        for name in METRIC_NAMES:
            self._sums[name] += metrics[name]
        self.count += 1
        return metrics

    def mean(self) -> dict[str, float]:
        """Returns each metric averaged over the images added.

        Raises:
            ValueError: no image was added.
        """
        if self.count == 0:
            raise ValueError("no image was added; the mean of zero images is undefined")
        return {name: total / self.count for name, total in self._sums.items()}


def format_metrics_table(
    metrics: Mapping[str, float], extra: Mapping[str, object] | None = None
) -> str:
    """Formats metrics as the two-line Monodepth2 table, optionally after ``key: value`` lines.

    Args:
        metrics: a value for every key of ``METRIC_NAMES``.
        extra: lines to print first, e.g. ``{"protocol": "eigen", "scale ratio median": 31.2}``;
            float values get 3 decimals.

    Returns:
        The text, without a trailing newline, e.g.::

             abs_rel |   sq_rel |     rmse | rmse_log |       a1 |       a2 |       a3
               0.115 |    0.903 |    4.863 |    0.193 |    0.877 |    0.959 |    0.981
    """
    lines = [
        f"{key}: {value:.3f}" if isinstance(value, float) else f"{key}: {value}"
        for key, value in (extra or {}).items()
    ]
    lines.append(" | ".join(f"{name:>8}" for name in METRIC_NAMES))
    lines.append(" | ".join(f"{metrics[name]:8.3f}" for name in METRIC_NAMES))
    return "\n".join(lines)
