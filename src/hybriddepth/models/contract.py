"""The depth-net contract every net honours: [0, 1] RGB images (B, 3, H, W), H and W multiples
of the net's ``input_multiple``, in; ``{scale s: sigmoid disparity (B, 1, H/2^s, W/2^s)}`` for s
in 0..NUM_SCALES-1 out."""

from __future__ import annotations

import torch

from hybriddepth.errors import ConfigError

NUM_SCALES = 4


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
