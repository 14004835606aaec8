"""ResNet feature encoders on timm, with Monodepth2's input normalisation."""

from __future__ import annotations

from pathlib import Path

import timm
import torch
from torch import nn

from hybriddepth.errors import ConfigError, check_choice
from hybriddepth.models.towers import world
from hybriddepth.models.weights import check_finite, read_state_dict, shapes, state_mismatch

# Monodepth2 normalises every input this way (not with the ImageNet mean/std).
MONODEPTH2_MEAN, MONODEPTH2_STD = 0.45, 0.225

# The torchvision ImageNet weights Monodepth2 started from, by their timm names.
IMAGENET_TAGS = {"resnet18": "resnet18.tv_in1k", "resnet50": "resnet50.tv_in1k"}


def create_timm_features(
    arch: str,
    pretrained: bool | str = False,
    in_chans: int = 3,
    out_indices: tuple[int, ...] = (0, 1, 2, 3, 4),
    zero_init_last: bool = False,
    **arch_kwargs,
) -> nn.Module:
    """A timm ``features_only`` model returning the stages ``out_indices`` (all 5 by default:
    strides 2..32).

    Args:
        arch: timm architecture, e.g. ``"resnet18"``.
        pretrained: False (random init), True (the ImageNet weights Monodepth2 used, fetched by
            timm from its hub), ``"world"`` (the world-pretrained ResNet-18 shipped with the
            package), or a local weights file (.safetensors or .pth/.bin state dict), loaded by
            timm, which also adapts the first convolution to ``in_chans``.
        in_chans: input channels (6 for a pose net on two stacked frames).
        zero_init_last: timm's zeroing of every block's last BatchNorm scale, which starts
            training with all residual branches switched off; False is torchvision's (and so
            Monodepth2's) initialisation.
        arch_kwargs: passed to the timm constructor (e.g. ``layers``, ``channels`` for tiny nets).
    """
    name = IMAGENET_TAGS.get(arch, arch)
    options = dict(
        features_only=True,
        out_indices=out_indices,
        in_chans=in_chans,
        zero_init_last=zero_init_last,
        **arch_kwargs,
    )
    hint = None
    if pretrained == world.WORLD:
        pretrained, hint = world.world_file("resnet"), world.refusal_hint("resnet")
    if isinstance(pretrained, (str, Path)):
        path = Path(pretrained)
        if not path.is_file():
            raise ConfigError(f"pretrained weights file {path} not found")
        _check_weights_file(path, timm.create_model(name, pretrained=False, **options), hint)
        return timm.create_model(
            name, pretrained=True, pretrained_cfg_overlay={"file": str(path)}, **options
        )
    if not pretrained:
        return timm.create_model(name, pretrained=False, **options)
    try:
        return timm.create_model(name, pretrained=True, **options)
    except Exception as err:  # timm raises hub/network errors of many types
        raise ConfigError(
            f"could not fetch the ImageNet weights of {name} ({type(err).__name__}: {err}). "
            "Offline? Download them where you have a connection (timm.create_model"
            f"('{name}', pretrained=True) caches them) or pass pretrained=<local .safetensors file>; "
            "pretrained=false trains from scratch; for a ResNet-18, pretrained=world takes the "
            "world-pretrained one shipped with the package."
        ) from err


def _check_weights_file(path: Path, model: nn.Module, hint: str | None = None) -> None:
    """Refuses a weights file that would not fill ``model`` (timm loads non-strictly and only
    warns, which would leave the encoder silently random). The classifier (``fc.*``) may be there;
    the first convolution may have 3 channels where the model has more (timm adapts it)."""
    advice = "download it again (a .safetensors or a state-dict .pth)"
    state = read_state_dict(path, advice)
    found = shapes(state)
    expected = shapes(model.state_dict())
    problem = state_mismatch(
        expected, found, allow_unexpected=True, any_shape=[next(iter(expected))]
    )
    if problem:
        raise ConfigError(
            f"pretrained weights file {path} does not fit a {type(model).__name__} encoder: {problem}; "
            + (hint or "give the ImageNet state dict of the same timm architecture")
        )
    check_finite(state, str(path), advice)


INPUT_NORMALISATIONS = ("monodepth2", "none")


class ResnetEncoder(nn.Module):
    """ResNet trunk: [0, 1] images (B, C, H, W) -> 5 feature maps at strides 2, 4, 8, 16, 32.

    ``normalisation``: "monodepth2" feeds (x - 0.45) / 0.225, "none" the [0, 1] images as they
    are (the authors' stage-2 pose net).
    """

    def __init__(
        self,
        arch: str = "resnet18",
        pretrained: bool | str = False,
        in_chans: int = 3,
        normalisation: str = "monodepth2",
        **arch_kwargs,
    ):
        super().__init__()
        check_choice("input_normalisation", normalisation, INPUT_NORMALISATIONS)
        self.body = create_timm_features(arch, pretrained, in_chans, **arch_kwargs)
        self.channels: list[int] = self.body.feature_info.channels()
        self.normalise = normalisation == "monodepth2"

    def _input(self, images: torch.Tensor) -> torch.Tensor:
        return (images - MONODEPTH2_MEAN) / MONODEPTH2_STD if self.normalise else images

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        return self.body(self._input(images))

    def stem(self, images: torch.Tensor) -> list[torch.Tensor]:
        """The first two maps (strides 2 and 4): conv1-bn-act, then maxpool and ``layer1``.
        A multi-frame net matches frames on the stride-4 one."""
        body = self.body
        first = body.act1(body.bn1(body.conv1(self._input(images))))
        return [first, body.layer1(body.maxpool(first))]

    def trunk(self, stride4: torch.Tensor) -> list[torch.Tensor]:
        """``layer2`` to ``layer4`` on a stride-4 map -> the last three maps."""
        features = []
        for name in ("layer2", "layer3", "layer4"):
            stride4 = getattr(self.body, name)(stride4)
            features.append(stride4)
        return features
