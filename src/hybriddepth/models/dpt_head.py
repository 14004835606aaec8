"""Depth-Anything's DPT head, the decoder of the authors' stage-2 network (``decoder="authors"``).

The authors decode the four fused levels with the DPT head of Depth-Anything (Yang et al., CVPR
2024), built with projections to 256/512/1024/1024 channels and 256 features. Every level lives
on the patch grid (h, w) of the DINOv2 tower (stride 14):

- reassemble: level k -> 1x1 projection -> a transposed convolution x4 (k=0) or x2 (k=1), the
  identity (k=2), a 3x3 convolution of stride 2 (k=3): strides 3.5, 7, 14 and 28 of the input;
- ``scratch.layer{k}_rn``: 3x3 convolutions to ``features`` channels, without bias;
- RefineNet fusion top-down (``scratch.refinenet{4..1}``): the path plus a residual unit of the
  skip, a residual unit, bilinear upsampling (``align_corners=True``) to the next level's size
  (x2 after the last), a 1x1 convolution; residual units are ``x + conv(relu(conv(relu(x))))``;
- ``scratch.output_conv1`` (3x3 to features / 2), bilinear upsampling to 16 h x 16 w
  (``align_corners=True``: x16, not DPT's x14, as the authors' code does), ``output_conv2``
  (3x3 to 32, ReLU, 1x1 to 1, ReLU), and bilinear resizing to the input size followed by a
  ReLU: one disparity at scale 0, non-negative and not bounded by 1 (their ``disp_to_depth``
  reads it as Monodepth2's sigmoid disparity all the same).

Module names follow the authors' checkpoint keys (``depth_head.`` stripped), so their weights map
one to one. Their head also builds a fifth projection and refinenet4's skip unit, which its
forward never runs; those are left out here (every parameter here takes part in the forward).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch.nn.functional as F
from torch import Tensor, nn

HEAD_UPSAMPLING = 16  # output_conv1 is upsampled to 16x the patch grid
OUTPUT_FEATURES = 32  # channels of output_conv2's first convolution


class ResidualConvUnit(nn.Module):
    """``x + conv2(relu(conv1(relu(x))))``, 3x3 convolutions with bias."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FeatureFusionBlock(nn.Module):
    """(path [+ resConfUnit1(skip)]) -> resConfUnit2 -> bilinear resize -> 1x1 ``out_conv``."""

    def __init__(self, channels: int, with_skip: bool = True):
        super().__init__()
        if with_skip:
            self.resConfUnit1 = ResidualConvUnit(channels)
        self.resConfUnit2 = ResidualConvUnit(channels)
        self.out_conv = nn.Conv2d(channels, channels, 1)

    def forward(
        self, path: Tensor, skip: Tensor | None = None, size: tuple[int, int] | None = None
    ) -> Tensor:
        if skip is not None:
            path = path + self.resConfUnit1(skip)
        path = self.resConfUnit2(path)
        resize = {"size": size} if size is not None else {"scale_factor": 2}
        path = F.interpolate(path, **resize, mode="bilinear", align_corners=True)
        return self.out_conv(path)


class DepthAnythingHead(nn.Module):
    """Four levels (B, C_k, h, w) on the DINO patch grid -> {0: disparity (B, 1, H, W)}.

    Args:
        in_channels: channels of each level (the authors: 1024 fused + N ALIGN logits).
        features: the fusion width (256).
        projections: the reassembly widths (256, 512, 1024, 1024); tiny nets scale them down.

    Attributes:
        input_multiple: 14, the patch side: the patch grid must tile the input exactly.
        num_scales: 1 (only scale 0 is decoded).
    """

    input_multiple = 14
    num_scales = 1

    def __init__(
        self,
        in_channels: Sequence[int],
        features: int = 256,
        projections: Sequence[int] = (256, 512, 1024, 1024),
    ):
        super().__init__()
        self.projects = nn.ModuleList(
            nn.Conv2d(c, p, 1) for c, p in zip(in_channels, projections, strict=True)
        )
        p = projections
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(p[0], p[0], 4, stride=4),
                nn.ConvTranspose2d(p[1], p[1], 2, stride=2),
                nn.Identity(),
                nn.Conv2d(p[3], p[3], 3, stride=2, padding=1),
            ]
        )
        scratch = nn.Module()
        for k in range(4):
            scratch.add_module(
                f"layer{k + 1}_rn", nn.Conv2d(p[k], features, 3, padding=1, bias=False)
            )
            scratch.add_module(f"refinenet{k + 1}", FeatureFusionBlock(features, with_skip=k < 3))
        scratch.output_conv1 = nn.Conv2d(features, features // 2, 3, padding=1)
        scratch.output_conv2 = nn.Sequential(
            nn.Conv2d(features // 2, OUTPUT_FEATURES, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(OUTPUT_FEATURES, 1, 1),
            nn.ReLU(),
        )
        self.scratch = scratch

    def forward(
        self, levels: Sequence[Tensor], size: tuple[int, int], scales: Sequence[int] = (0,)
    ) -> dict[int, Tensor]:
        """{0: disparity}; ``scales`` is the decoders' common argument (this one has scale 0)."""
        s = self.scratch
        layers = [
            getattr(s, f"layer{k + 1}_rn")(self.resize_layers[k](self.projects[k](x)))
            for k, x in enumerate(levels)
        ]
        path = s.refinenet4(layers[3], size=layers[2].shape[-2:])
        path = s.refinenet3(path, layers[2], size=layers[1].shape[-2:])
        path = s.refinenet2(path, layers[1], size=layers[0].shape[-2:])
        path = s.refinenet1(path, layers[0])
        grid_h, grid_w = levels[0].shape[-2:]
        out = F.interpolate(
            s.output_conv1(path),
            size=(grid_h * HEAD_UPSAMPLING, grid_w * HEAD_UPSAMPLING),
            mode="bilinear",
            align_corners=True,
        )
        out = s.output_conv2(out)
        return {0: F.relu(F.interpolate(out, size=size, mode="bilinear", align_corners=True))}
