"""Mono-ViFI's VFI-assisted fusion of a frame's encoder features with its neighbours'.

Per encoder level: the previous and next frames' features are warped into the middle frame by
the interpolator's flows (``IFRNet.flows``), each joined with a positional embedding of its flow
(NeRF's: the flow and ``sin`` / ``cos`` of it at ``2^0 .. 2^(F-1)``, 2 + 4F channels); the two
are blended by the interpolator's merge mask; the middle frame's features, joined with the
embedding of a zero flow, are concatenated with the blend, and a 1x1 convolution + ELU brings
them back to the level's width. The decoder then reads the fused levels as it reads the encoder's.

Mono-ViFI (``networks/fusion_module.py``) builds each level's flow by halving the previous
level's, which matches a ResNet's strides 2 .. 32; the flow is resized here to each level's own
size (its displacements scaled with it), so the levels of any encoder, Hybrid-depth's on the
stride-14 DINO grid included, get the flow of their own grid.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from hybriddepth.geometry import flow_warp

NUM_FREQUENCIES = 10  # Mono-ViFI's embed_multires


def embed_flow(flow: Tensor, num_frequencies: int = NUM_FREQUENCIES) -> Tensor:
    """(B, 2, H, W) -> (B, 2 + 4F, H, W): the flow, then ``sin`` and ``cos`` of ``2^k`` times it
    for k = 0 .. F-1 (each two channels, sine first)."""
    parts = [flow]
    for k in range(num_frequencies):
        parts += [torch.sin(flow * 2.0**k), torch.cos(flow * 2.0**k)]
    return torch.cat(parts, dim=1)


def resize_flow(flow: Tensor, size: Sequence[int]) -> Tensor:
    """A flow at ``size`` (H, W): resampled bilinearly, each component scaled by the ratio of
    the sizes along its axis."""
    height, width = flow.shape[-2:]
    resized = F.interpolate(flow, size=tuple(size), mode="bilinear", align_corners=False)
    scale = torch.tensor([size[1] / width, size[0] / height], dtype=flow.dtype)
    return resized * scale.to(flow.device).reshape(1, 2, 1, 1)


class VFIFusion(nn.Module):
    """Fuses per level the middle frame's features with its warped neighbours' (see the module).

    Args:
        channels: the encoder's width at each level.
        num_frequencies: the flow embedding's frequencies.
    """

    def __init__(self, channels: Sequence[int], num_frequencies: int = NUM_FREQUENCIES):
        super().__init__()
        self.num_frequencies = num_frequencies
        embedding = 2 + 4 * num_frequencies
        self.convs = nn.ModuleList(
            nn.Sequential(nn.Conv2d(2 * (c + embedding), c, 1), nn.ELU()) for c in channels
        )

    def forward(
        self,
        features: tuple[Sequence[Tensor], Sequence[Tensor], Sequence[Tensor]],
        flows: tuple[Tensor, Tensor],
        mask: Tensor,
    ) -> list[Tensor]:
        """``features``: the previous, middle and next frames' levels; ``flows``: from the middle
        frame to the previous and to the next one, (B, 2, H, W) in pixels of (H, W); ``mask``:
        (B, 1, H, W) the previous frame's weight. Returns the fused levels."""
        before, middle, after = features
        if not len(before) == len(middle) == len(after) == len(self.convs):
            raise ValueError(
                f"{len(self.convs)} fusion levels, features of {len(before)}, {len(middle)} and "
                f"{len(after)} levels"
            )
        flow_before, flow_after = flows
        fused = []
        for conv, f_before, f_middle, f_after in zip(
            self.convs, before, middle, after, strict=True
        ):
            size = f_middle.shape[-2:]
            sides = []
            for feature, flow in ((f_before, flow_before), (f_after, flow_after)):
                level_flow = resize_flow(flow, size)
                sides.append(
                    torch.cat(
                        [
                            flow_warp(feature, level_flow),
                            embed_flow(level_flow, self.num_frequencies),
                        ],
                        dim=1,
                    )
                )
            weight = F.interpolate(mask, size=tuple(size), mode="bilinear", align_corners=False)
            blend = weight * sides[0] + (1 - weight) * sides[1]
            still = embed_flow(torch.zeros_like(level_flow), self.num_frequencies)
            fused.append(conv(torch.cat([f_middle, still, blend], dim=1)))
        return fused
