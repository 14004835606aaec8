"""The depth-net contract every net honours: [0, 1] RGB images (B, 3, H, W), H and W multiples
of the net's ``input_multiple``, in; ``{scale s: sigmoid disparity (B, 1, H/2^s, W/2^s)}`` for s
in 0..NUM_SCALES-1 out."""

from __future__ import annotations

import math

import torch
from torch import nn

from hybriddepth.errors import ConfigError, check_number

NUM_SCALES = 4
# Where a disparity head trained from random weights starts (about 2 m in the [0.1, 100] m range,
# 10 m on KITTI's stereo scale), rather than at the 0.5 (0.2 m) of a zero-mean bias: from 0.2 m a
# stereo warp samples outside the image almost everywhere, auto-masking then keeps the identity
# loss at most pixels, and a net can stay there (the tiny hybrid did at 3 of 4 seeds on one
# thread; at 0 of 4 with this start).
INITIAL_DISPARITY = 0.05


def start_disparity_at(head: nn.Conv2d, disparity: float) -> None:
    """Sets ``head``'s bias so that its sigmoid starts near ``disparity``."""
    check_number("initial_disparity", disparity, lambda d: 0 < d < 1, "a number in (0, 1)")
    nn.init.constant_(head.bias, math.log(disparity / (1 - disparity)))


def network_input(images: torch.Tensor, multiple: int, what: str) -> torch.Tensor:
    """``images`` checked ((B, 3, H, W), H and W multiples of ``multiple``) and contiguous.

    Contiguous (NCHW) because PyTorch 2.14's CPU convolutions corrupt the heap in the backward of
    some strided convolutions of channels-last activations (a 1x1 stride-2 convolution of 8 to 16
    channels at 48x160 aborts the process: "double free or corruption"), and channels-last inputs
    keep every activation channels-last; colour jitter and images permuted from HWC arrays are.
    """
    if images.ndim != 4 or images.shape[1] != 3:
        raise ConfigError(f"{what} takes (B, 3, H, W) images, got shape {tuple(images.shape)}")
    height, width = images.shape[-2:]
    if height % multiple or width % multiple:
        raise ConfigError(
            f"{what} needs an image height and width that are multiples of {multiple}, "
            f"got {height}x{width}; resize to e.g. {max(multiple, round(height / multiple) * multiple)}x"
            f"{max(multiple, round(width / multiple) * multiple)}"
        )
    return images.contiguous()
