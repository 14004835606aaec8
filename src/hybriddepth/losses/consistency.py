"""Mono-ViFI's depth consistency: the log-depth difference of two predictions of one view.

``log_depth_consistency`` of ``pred`` and ``target`` (B, 1, H, W) depths over the pixels of
``mask`` is, per image, ``mean(d^2) - beta * mean(d)^2`` with ``d = log(pred) - log(target)``
(Eigen et al.'s scale-invariant error), then averaged over the batch. At Mono-ViFI's ``beta =
0.5`` it is not scale-invariant: a prediction ``k`` times the target scores ``0.5 log(k)^2``
(``beta = 1`` would score 0), so it also pulls the two depths to one scale.
"""

from __future__ import annotations

import torch
from torch import Tensor

LOG_EPS = 1e-7  # inside the logarithms, as Mono-ViFI's


def log_depth_consistency(
    pred: Tensor, target: Tensor, mask: Tensor | None = None, beta: float = 0.5
) -> Tensor:
    """The batch mean of ``mean(d^2) - beta mean(d)^2`` over each image's ``mask`` pixels."""
    mask = torch.ones_like(pred) if mask is None else mask.to(pred.dtype)
    d = (torch.log(pred + LOG_EPS) - torch.log(target + LOG_EPS)) * mask
    count = mask.flatten(1).sum(dim=1) + 1e-8
    squares = (d**2).flatten(1).sum(dim=1) / count
    mean = d.flatten(1).sum(dim=1) / count
    return (squares - beta * mean**2).mean()
