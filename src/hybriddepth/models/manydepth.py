"""ManyDepth's multi-frame depth nets: the matching of ``hybriddepth.models.matching`` inside a
depth net.

An encoder is split into a stride-4 **stem**, run on the current and the lookup frames, and a
**trunk** that continues from the stem's map joined with the cost volume by the reduce
convolution. ``manydepth_r18`` is the reference (ResNet-18, cost volume after ``layer1``);
``manydepth_hybrid`` is the Hybrid-depth net with the cost volume on CLIP's stride-4 ``layer1``
map, DINO and the fusion on the current frame (the authors' variant keeps DINO frozen:
``dino_trainable="none"``).

A multi-frame net honours the depth-net contract, ``net(images) -> {scale: disparity}``, with an
empty cost volume (the reference's "zero cost volume"); ``net(images, lookups, poses, camera)``
matches the lookup frames, and ``forward_matching`` also returns what the training needs.
"""

from __future__ import annotations

import abc
import math

import torch
from torch import Tensor, nn

from hybriddepth.errors import ConfigError
from hybriddepth.geometry import PinholeCamera
from hybriddepth.models.contract import NUM_SCALES, network_input
from hybriddepth.models.hybrid import HybridDepthNet, align_decode, hybrid_rn50_vitb14, hybrid_tiny
from hybriddepth.models.matching import (
    NUM_DEPTH_BINS,
    DepthBinTracker,
    Matching,
    confidence_mask,
    cost_volume,
    depth_bins,
    lowest_cost_depth,
)
from hybriddepth.models.monodepth2 import DepthDecoder
from hybriddepth.models.registry import (
    derived_builder,
    option_names,
    register_multi_frame_depth_net,
)
from hybriddepth.models.resnet import ResnetEncoder


class MultiFrameDepthNet(nn.Module, abc.ABC):
    """A depth net that matches previous frames in a cost volume on its stride-4 features.

    Subclasses give ``stem(images) -> [maps..., stride-4 map]`` and ``decode(stem_maps, matched,
    images) -> {scale: disparity}``, where ``matched`` is the reduce convolution's output (the
    stride-4 map joined with the masked cost volume). The cost volume and the lookup frames' stem
    run without gradients, as in the reference; its depth range is ``tracker``'s.
    """

    input_multiple = 32
    num_scales = NUM_SCALES

    def __init__(self, matching_channels: int, num_depth_bins: int, binning: str):
        super().__init__()
        depth_bins(0.1, 10.0, num_depth_bins, binning)  # checks the options
        self.num_depth_bins, self.binning = num_depth_bins, binning
        self.tracker = DepthBinTracker()
        self.reduce = nn.Sequential(
            nn.Conv2d(matching_channels + num_depth_bins, matching_channels, 3, padding=1),
            nn.ReLU(inplace=True),
        )

    @abc.abstractmethod
    def stem(self, images: Tensor) -> list[Tensor]:
        """The encoder up to stride 4: its maps, the stride-4 one (which is matched) last."""

    @abc.abstractmethod
    def decode(self, stem_maps: list[Tensor], matched: Tensor, images: Tensor) -> dict[int, Tensor]:
        """The rest of the net: the trunk on ``matched``, then the decoder -> disparities."""

    def bins(self) -> Tensor:
        """The cost volume's depths, from the tracked range."""
        return self.tracker.bins(self.num_depth_bins, self.binning)

    def forward(
        self,
        images: Tensor,
        lookups: Tensor | None = None,
        poses: Tensor | None = None,
        camera: PinholeCamera | None = None,
    ) -> dict[int, Tensor]:
        """{scale: disparity} of ``images``; see ``forward_matching`` for the arguments."""
        return self.forward_matching(images, lookups, poses, camera)[0]

    def forward_matching(
        self,
        images: Tensor,
        lookups: Tensor | None = None,
        poses: Tensor | None = None,
        camera: PinholeCamera | None = None,
    ) -> tuple[dict[int, Tensor], Matching]:
        """Disparities and the matching, from the current frames and their lookup frames.

        Args:
            images: (B, 3, H, W) current frames in [0, 1].
            lookups: (B, L, 3, H, W) previous frames, or None for an empty cost volume.
            poses: (B, L, 4, 4) current camera -> lookup camera; all-zero marks a missing frame.
            camera: intrinsics in pixels of the stride-4 grid (H/4, W/4).
        """
        images = network_input(images, self.input_multiple, type(self).__name__)
        stem_maps = self.stem(images)
        current = stem_maps[-1]
        batch, _, height, width = current.shape
        bins = self.bins().to(current.device)
        with torch.no_grad():
            if lookups is None:
                cost = current.new_zeros(batch, self.num_depth_bins, height, width)
                missing = torch.ones_like(cost)
            else:
                if poses is None or camera is None:
                    raise ValueError("lookup frames need their poses and camera")
                flat = self.stem(lookups.flatten(0, 1).contiguous())[-1]
                cost, missing = cost_volume(
                    current, flat.unflatten(0, lookups.shape[:2]), poses, camera, bins
                )
            confidence = confidence_mask(cost, missing)
        lowest = lowest_cost_depth(cost, bins)
        matched = self.reduce(torch.cat([current, cost * confidence[:, None]], dim=1))
        return self.decode(stem_maps, matched, images), Matching(lowest, confidence)


class ManyDepthResnet(MultiFrameDepthNet):
    """The reference ManyDepth net: a ResNet whose ``layer2`` reads the stride-4 features joined
    with the cost volume, and Monodepth2's decoder (skips: the current frame's stem maps)."""

    def __init__(self, encoder: ResnetEncoder, decoder_channels, num_depth_bins: int, binning: str):
        super().__init__(encoder.channels[1], num_depth_bins, binning)
        self.encoder = encoder
        self.decoder = DepthDecoder(encoder.channels, decoder_channels)

    def stem(self, images: Tensor) -> list[Tensor]:
        return self.encoder.stem(images)

    def decode(self, stem_maps: list[Tensor], matched: Tensor, images: Tensor) -> dict[int, Tensor]:
        return self.decoder([*stem_maps, *self.encoder.trunk(matched)])


class ManyDepthHybridNet(MultiFrameDepthNet):
    """Hybrid-depth as ManyDepth's encoder: CLIP's stem and ``layer1`` (stride 4) are matched,
    ``layer2``-``layer4`` read the reduce convolution's output, the first level keeps the current
    frame's ``layer1`` map (as the reference's skip), DINO runs on the current frame, and fusion,
    ALIGN and the decoder are the single-frame net's (``hybrid``, whose encoder and text tower a
    stage-1 checkpoint fills)."""

    def __init__(self, hybrid: HybridDepthNet, num_depth_bins: int, binning: str):
        clip = hybrid.encoder.clip
        if clip is None:
            raise ConfigError("manydepth_hybrid matches CLIP's stride-4 features: keep use_clip")
        super().__init__(clip.channels[0], num_depth_bins, binning)
        self.hybrid = hybrid

    @property
    def input_multiple(self) -> int:
        """The matching's 32 and the decoder's own multiple (the authors' head: 14)."""
        return math.lcm(MultiFrameDepthNet.input_multiple, self.hybrid.input_multiple)

    @property
    def num_scales(self) -> int:
        return self.hybrid.num_scales

    def stem(self, images: Tensor) -> list[Tensor]:
        return [self.hybrid.encoder.clip.stem(images)]

    def decode(self, stem_maps: list[Tensor], matched: Tensor, images: Tensor) -> dict[int, Tensor]:
        encoder = self.hybrid.encoder
        levels = encoder.fuse([stem_maps[0], *encoder.clip.trunk(matched)], images)
        return align_decode(self.hybrid, levels, self.hybrid.align_weight(), images.shape[-2:])

    def stage1_modules(self) -> dict[str, nn.Module]:
        return self.hybrid.stage1_modules()


@register_multi_frame_depth_net
def manydepth_r18(
    pretrained: bool | str = False, num_depth_bins: int = NUM_DEPTH_BINS, binning: str = "linear"
) -> nn.Module:
    """ManyDepth (Watson et al. 2021) with its ResNet-18 matching encoder."""
    encoder = ResnetEncoder("resnet18", pretrained)
    return ManyDepthResnet(encoder, (16, 32, 64, 128, 256), num_depth_bins, binning)


@register_multi_frame_depth_net
def manydepth_tiny(num_depth_bins: int = NUM_DEPTH_BINS, binning: str = "linear") -> nn.Module:
    """A tiny ManyDepth (the tiny Monodepth2's encoder and decoder) for tests and quick demos."""
    encoder = ResnetEncoder("resnet18", False, layers=(1, 1, 1, 1), channels=(8, 16, 32, 64))
    return ManyDepthResnet(encoder, (8, 8, 16, 16, 32), num_depth_bins, binning)


def _multi_frame_hybrid(name: str, single_frame, doc: str):
    """A registered multi-frame builder ``name`` around the Hybrid-depth builder
    ``single_frame``: its options (but ``use_clip``: CLIP is what is matched) and the matching
    ones, so that the two nets take the same options under the same names."""

    def build(
        num_depth_bins: int = NUM_DEPTH_BINS, binning: str = "linear", **options
    ) -> nn.Module:
        return ManyDepthHybridNet(single_frame(**options), num_depth_bins, binning)

    options = (option_names(single_frame) - {"use_clip"}) | {"num_depth_bins", "binning"}
    return register_multi_frame_depth_net(derived_builder(name, build, options, doc))


manydepth_hybrid = _multi_frame_hybrid(
    "manydepth_hybrid",
    hybrid_rn50_vitb14,
    """ManyDepth w/ Hybrid-depth: CLIP RN50 + DINOv2 ViT-B/14 with the cost volume on CLIP's
    stride-4 map; ``hybrid_rn50_vitb14``'s options (the authors' DINO frozen:
    ``dino_trainable="none"``), and ``num_depth_bins``, ``binning``.""",
)
manydepth_hybrid_tiny = _multi_frame_hybrid(
    "manydepth_hybrid_tiny",
    hybrid_tiny,
    "A tiny ManyDepth w/ Hybrid-depth (``hybrid_tiny``'s towers) for tests and quick demos.",
)
