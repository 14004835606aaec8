"""BEVDet (Huang et al. 2021) as its R50 config builds it, in pure PyTorch, with two image
encoders: ``bevdet_r50`` (ResNet-50 stages 3-4 and an FPN to 256 channels at stride 16, as
BEVDet) and ``bevdet_hybrid`` (the Hybrid-depth encoder with ALIGN, our design: its levels, all
on the DINO grid, resampled to stride 16, concatenated and projected to 256), and tiny versions
of both for tests and the demo.

Pipeline: image encoder -> LSS view transformer (a 1x1 conv to depth bins + context, softmax over
depth, their outer product lifted by ``lss.frustum_to_ego`` and summed by ``lss.bev_pool``) ->
BEV encoder (ResNet BasicBlocks [2, 2, 2] at 2x, 4x, 8x channels, FPN_LSS back to the BEV size)
-> ``centerhead.CenterHead``.

Input: ``images`` (B, N, 3, H, W) in [0, 1] and the geometry ``frustum_to_ego`` takes; output the
head's maps per task.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from hybriddepth.bev.centerhead import CenterHead, HeadConfig
from hybriddepth.bev.lss import BEVGrid, bev_pool, create_frustum, frustum_to_ego
from hybriddepth.checkpoint import (
    STAGE1_FILE,
    load_network_into,
    load_stage1,
    resolve_network_file,
)
from hybriddepth.errors import ConfigError
from hybriddepth.models import create_depth_net
from hybriddepth.models.hybrid import HybridDepthNet, aligned_levels
from hybriddepth.models.registry import _create, register_bev_net
from hybriddepth.models.resnet import create_timm_features

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
FEATURE_STRIDE = 16


def _conv_bn_relu(cin: int, cout: int, kernel: int = 3) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class ResNetFPN(nn.Module):
    """A timm ResNet's stride-16 and stride-32 stages -> BEVDet's CustomFPN: 1x1 laterals, the
    stride-32 map upsampled and added, a 3x3 conv; (B, out, H/16, W/16)."""

    def __init__(self, backbone: str, out_channels: int, pretrained: bool | str):
        super().__init__()
        self.body = create_timm_features(
            backbone, pretrained, out_indices=(3, 4), zero_init_last=True
        )
        low, high = self.body.feature_info.channels()
        self.lateral = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in (low, high))
        self.output = nn.Conv2d(out_channels, out_channels, 3, padding=1)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: Tensor) -> Tensor:
        low, high = self.body((images - self.mean) / self.std)
        top = F.interpolate(self.lateral[1](high), size=low.shape[-2:], mode="nearest")
        return self.output(self.lateral[0](low) + top)


class HybridImageEncoder(nn.Module):
    """A Hybrid-depth net's encoder and ALIGN (``aligned_levels``, the levels its decoder
    reads; the depth decoder itself dropped) as a BEV image encoder: the images resized to the net's input multiple, every level
    resampled (bilinear) to the image's stride-16 grid, concatenated, a 1x1 conv + BN + ReLU to
    ``out_channels`` and a 3x3 conv."""

    def __init__(self, net: HybridDepthNet, out_channels: int):
        super().__init__()
        if not isinstance(net, HybridDepthNet):
            raise ConfigError(f"{type(net).__name__} is not a Hybrid-depth net")
        self.multiple = net.input_multiple
        del net.decoder  # its depth decoder has no part here (DDP wants every weight used)
        self.net = net
        self.project = _conv_bn_relu(4 * net.level_width, out_channels, 1)
        self.output = nn.Conv2d(out_channels, out_channels, 3, padding=1)

    def forward(self, images: Tensor) -> Tensor:
        height, width = images.shape[-2:]
        multiple = self.multiple
        size = [max(multiple, round(s / multiple) * multiple) for s in (height, width)]
        if list(images.shape[-2:]) != size:
            images = F.interpolate(images, size=size, mode="bilinear", align_corners=False)
        net = self.net
        levels = aligned_levels(
            net.align_mode, net.encoder(images.contiguous()), net.align_weight()
        )
        grid = (height // FEATURE_STRIDE, width // FEATURE_STRIDE)
        levels = [F.interpolate(f, size=grid, mode="bilinear", align_corners=False) for f in levels]
        return self.output(self.project(torch.cat(levels, 1)))


class LSSViewTransformer(nn.Module):
    """BEVDet's view transformer: a 1x1 conv to D depth bins + C context channels, softmax over
    the bins, their outer product lifted and pooled onto the BEV grid."""

    def __init__(
        self,
        in_channels: int,
        context_channels: int,
        image_size: tuple[int, int],
        grid: BEVGrid,
        depth_bins: tuple[float, float, float] = (1.0, 60.0, 1.0),
    ):
        super().__init__()
        self.grid, self.context_channels = grid, context_channels
        feature_size = (image_size[0] // FEATURE_STRIDE, image_size[1] // FEATURE_STRIDE)
        self.register_buffer(
            "frustum", create_frustum(depth_bins, image_size, feature_size), persistent=False
        )
        self.depth_bins = self.frustum.shape[0]
        self.depth_net = nn.Conv2d(in_channels, self.depth_bins + context_channels, 1)

    def forward(self, features: Tensor, geometry: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """``features`` (B*N, C_in, fH, fW) -> the BEV map (B, C, ny, nx) and the depth
        distributions (B, N, D, fH, fW)."""
        batch, cameras = geometry["intrinsics"].shape[:2]
        x = self.depth_net(features)
        depth = x[:, : self.depth_bins].softmax(1)
        context = x[:, self.depth_bins :]
        volume = depth[:, :, None] * context[:, None]  # (B*N, D, C, fH, fW)
        volume = volume.view(batch, cameras, *volume.shape[1:]).permute(0, 1, 2, 4, 5, 3)
        points = frustum_to_ego(
            self.frustum,
            geometry["intrinsics"],
            geometry["camera_to_ego"],
            geometry["post_rotation"],
            geometry["post_translation"],
            geometry.get("bev_augmentation"),
        )
        bev = bev_pool(volume, points, self.grid)
        return bev, depth.view(batch, cameras, *depth.shape[1:])


class BasicBlock(nn.Module):
    """ResNet's basic block (two 3x3 convs), a strided 1x1 shortcut when the shape changes."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(cin, cout, 3, stride, 1, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
            nn.Conv2d(cout, cout, 3, 1, 1, bias=False),
            nn.BatchNorm2d(cout),
        )
        self.shortcut = (
            nn.Identity()
            if stride == 1 and cin == cout
            else nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
        )

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(self.body(x) + self.shortcut(x))


class BEVEncoder(nn.Module):
    """BEVDet's ``CustomResNet`` (BasicBlocks [2, 2, 2], channels 2C, 4C, 8C, each stage at
    stride 2) and ``FPN_LSS`` (the last stage upsampled 4x onto the first, two 3x3 convs to 8C,
    2x up, a 3x3 conv and a 1x1 to ``out_channels``): back at the BEV map's size."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        widths = [2 * in_channels, 4 * in_channels, 8 * in_channels]
        stages, cin = [], in_channels
        for width in widths:
            stages.append(nn.Sequential(BasicBlock(cin, width, 2), BasicBlock(width, width)))
            cin = width
        self.stages = nn.ModuleList(stages)
        self.fuse = nn.Sequential(
            _conv_bn_relu(widths[0] + widths[2], widths[2]), _conv_bn_relu(widths[2], widths[2])
        )
        self.up = nn.Sequential(
            nn.Upsample(scale_factor=2, mode="bilinear", align_corners=True),
            _conv_bn_relu(widths[2], out_channels),
            nn.Conv2d(out_channels, out_channels, 1),
        )

    def forward(self, bev: Tensor) -> Tensor:
        features = []
        x = bev
        for stage in self.stages:
            x = stage(x)
            features.append(x)
        top = F.interpolate(
            features[2], size=features[0].shape[-2:], mode="bilinear", align_corners=True
        )
        return self.up(self.fuse(torch.cat([features[0], top], 1)))


@dataclass(frozen=True)
class BEVDetConfig:
    """Sizes of a BEVDet (BEVDet-R50's by default)."""

    image_size: tuple[int, int] = (256, 704)
    feature_channels: int = 256  # of the image encoder's output
    context_channels: int = 64
    bev_channels: int = 256  # of the BEV encoder's output
    grid: BEVGrid = field(default_factory=BEVGrid)
    head: HeadConfig = field(default_factory=HeadConfig)


class BEVDet(nn.Module):
    """Image encoder -> LSS view transformer -> BEV encoder -> CenterHead (see the module)."""

    def __init__(self, image_encoder: nn.Module, config: BEVDetConfig):
        super().__init__()
        self.config = config
        self.image_encoder = image_encoder
        self.view_transformer = LSSViewTransformer(
            config.feature_channels, config.context_channels, config.image_size, config.grid
        )
        self.bev_encoder = BEVEncoder(config.context_channels, config.bev_channels)
        self.head = CenterHead(config.bev_channels, config.head)

    def forward(self, images: Tensor, geometry: dict[str, Tensor]) -> list[dict[str, Tensor]]:
        if tuple(images.shape[-2:]) != tuple(self.config.image_size):
            raise ConfigError(
                f"BEVDet takes {self.config.image_size[0]}x{self.config.image_size[1]} images, "
                f"got {images.shape[-2]}x{images.shape[-1]}"
            )
        features = self.image_encoder(images.flatten(0, 1))
        bev, _ = self.view_transformer(features, geometry)
        return self.head(self.bev_encoder(bev))


def _config(image_size, classes, tiny: bool) -> BEVDetConfig:
    tasks = (tuple(classes),)  # one task of all the classes, as BEVDet-R50
    if not tiny:
        return BEVDetConfig(image_size=tuple(image_size), head=HeadConfig(tasks=tasks))
    return BEVDetConfig(
        image_size=tuple(image_size),
        feature_channels=32,
        context_channels=16,
        bev_channels=32,
        grid=BEVGrid(x=(-51.2, 51.2, 1.6), y=(-51.2, 51.2, 1.6)),
        head=HeadConfig(tasks=tasks),
    )


_CLASSES = ("car", "pedestrian")


@register_bev_net
def bevdet_r50(image_size=(256, 704), classes=_CLASSES, pretrained: bool | str = True) -> BEVDet:
    """BEVDet-R50: ResNet-50 (torchvision's ImageNet weights through timm with ``pretrained``,
    or a local file) + FPN."""
    encoder = ResNetFPN("resnet50", 256, pretrained)
    return BEVDet(encoder, _config(image_size, classes, tiny=False))


@register_bev_net
def bevdet_r50_tiny(
    image_size=(64, 176), classes=_CLASSES, pretrained: bool | str = False
) -> BEVDet:
    """A tiny BEVDet for tests and the demo: ResNet-18 (``pretrained: world``: the
    world-pretrained one), 32 channels, a 64x64 grid of 1.6 m."""
    return BEVDet(ResNetFPN("resnet18", 32, pretrained), _config(image_size, classes, tiny=True))


def _hybrid_encoder(depth_net: str, depth_args: dict, init_from: str | None, out: int):
    """The Hybrid-depth net as an image encoder, started from ``init_from``: a stage-1
    checkpoint (``hybrid-depth coarse``'s run or its stage1.safetensors) or a trained stage-2
    net of the same architecture (a fine run or its depth_net.safetensors)."""
    net = create_depth_net(depth_net, **depth_args)
    if init_from:
        path = Path(init_from)
        if path.name == STAGE1_FILE or (path / STAGE1_FILE).is_file():
            load_stage1(net, path, "model.init_from")
        else:
            load_network_into(net, resolve_network_file(path, "depth"), "depth", depth_net)
    return HybridImageEncoder(net, out)


@register_bev_net
def bevdet_hybrid(
    image_size=(256, 704),
    classes=_CLASSES,
    depth_net: str = "hybrid_rn50_vitb14",
    depth_args: dict | None = None,
    init_from: str | None = None,
) -> BEVDet:
    """BEVDet with the Hybrid-depth encoder (``depth_net`` with ``depth_args``, started from
    ``init_from``: a stage-1 or stage-2 checkpoint) in place of ResNet-50 + FPN."""
    encoder = _hybrid_encoder(depth_net, depth_args or {}, init_from, 256)
    return BEVDet(encoder, _config(image_size, classes, tiny=False))


@register_bev_net
def bevdet_hybrid_tiny(
    image_size=(64, 176),
    classes=_CLASSES,
    depth_args: dict | None = None,
    init_from: str | None = None,
) -> BEVDet:
    """The tiny BEVDet with the tiny Hybrid-depth net as its image encoder."""
    encoder = _hybrid_encoder("hybrid_tiny", depth_args or {}, init_from, 32)
    return BEVDet(encoder, _config(image_size, classes, tiny=True))


def create_bev_net(name: str, **kwargs) -> BEVDet:
    """A registered BEVDet (``bevdet_r50``, ``bevdet_hybrid`` and their tiny versions)."""
    return _create("bev", name, kwargs)
