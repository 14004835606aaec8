"""Monodepth2's separate pose network: a ResNet on two stacked frames and a small pose decoder."""

from __future__ import annotations

import torch
from torch import nn

from hybriddepth.models.registry import register_pose_net
from hybriddepth.models.resnet import ResnetEncoder


class PoseDecoder(nn.Module):
    """Deepest feature (B, C, h, w) -> axis-angle (B, 1, 3) and translation (B, 1, 3).

    1x1 conv to 256 + ReLU, two 3x3 convs + ReLU, 1x1 conv to 6, mean over the map, x0.01 (the
    small scale keeps the initial motion near zero, as in Monodepth2).
    """

    def __init__(self, in_channels: int, width: int = 256):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, width, 1),
            nn.ReLU(),
            nn.Conv2d(width, width, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(width, width, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(width, 6, 1),
        )

    def forward(self, feature: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pose = 0.01 * self.net(feature).mean(dim=(2, 3)).view(-1, 1, 6)
        return pose[..., :3], pose[..., 3:]


class SeparatePoseNet(nn.Module):
    """Two [0, 1] frames stacked in temporal order (B, 6, H, W) -> (axisangle, translation), each (B, 1, 3).

    The transform maps points of the earlier frame's camera to the later one's; the caller inverts
    it for a source frame that precedes the target.
    """

    def __init__(self, encoder: ResnetEncoder, decoder_width: int = 256):
        super().__init__()
        self.encoder = encoder
        self.decoder = PoseDecoder(encoder.channels[-1], decoder_width)

    def forward(self, pair: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # contiguous: see hybriddepth.models.monodepth2.network_input
        return self.decoder(self.encoder(pair.contiguous())[-1])


@register_pose_net
def posenet_r18(
    pretrained: bool | str = False, input_normalisation: str = "monodepth2"
) -> nn.Module:
    """Monodepth2's separate ResNet-18 pose net (ImageNet conv1 weights adapted to 6 channels);
    ``input_normalisation="none"`` feeds raw [0, 1] frames, as the authors' stage 2."""
    return SeparatePoseNet(
        ResnetEncoder("resnet18", pretrained, in_chans=6, normalisation=input_normalisation)
    )


@register_pose_net
def posenet_tiny(input_normalisation: str = "monodepth2") -> nn.Module:
    """A tiny pose net for tests and quick demos."""
    encoder = ResnetEncoder(
        "resnet18",
        False,
        in_chans=6,
        normalisation=input_normalisation,
        layers=(1, 1, 1, 1),
        channels=(8, 16, 32, 64),
    )
    return SeparatePoseNet(encoder, decoder_width=32)
