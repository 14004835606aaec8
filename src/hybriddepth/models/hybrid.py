"""Hybrid-depth stage 2: CLIP + DINOv2 features aligned pixel-wise with learnable depth prompts.

The net honours the depth-net contract ([0, 1] images -> {scale: disparity}), so the Monodepth2
trainer, evaluator and demo run it unchanged ("Monodepth2 w/ Hybrid-depth"). Defaults follow the
paper; the authors' public code departs in places, each a named option of ``HybridConfig``
(its fields say what each option does; the docs' table of departures gives their source lines).
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, fields
from functools import partial

import open_clip
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from hybriddepth.errors import ConfigError, check_choice
from hybriddepth.models.contract import (
    INITIAL_DISPARITY,
    NUM_SCALES,
    network_input,
    start_disparity_at,
)
from hybriddepth.models.dpt_head import DepthAnythingHead, ResidualConvUnit
from hybriddepth.models.registry import register_depth_net
from hybriddepth.models.towers import ClipVisualTower, DinoTower, TextTower, create_clip
from hybriddepth.models.towers.dino import TINY_VIT

# X: where each learnable depth token goes. No full stop: neither the paper nor the authors'
# tokens ([SOT] this patch appears to be <|depth_i|> [EOT]) end the sentence with one.
TEMPLATE = "This patch appears to be X"
CLIP_TEMPERATURE = 0.07  # CLIP's initial temperature: the paper's ALIGN scale is its inverse
# The fusion width by decoder: ours takes Depth-Anything's for a ViT-B backbone (128: at 640x192
# the decoder then costs a fifth of the two trunks, not as much again); the authors' head, theirs.
DECODER_FEATURES = {"hybrid": 128, "authors": 256}
ALL_SCALES = tuple(range(NUM_SCALES))
_CHOICES = {
    "fusion": ("project", "authors"),
    "clip_resize": ("bilinear", "nearest"),
    "align": ("replace", "concat", "none"),
    "text_norm": ("row", "frobenius"),
    "decoder": ("hybrid", "authors"),
}


def _check_choice(name: str, value: str) -> None:
    check_choice(name, value, _CHOICES[name])


class DepthPrompts(nn.Module):
    """N learnable word embeddings in the template, encoded by the frozen text tower.

    ``forward()`` returns g (N, D), L2-normalised. With autograd on (a training forward) g is
    computed afresh every call, so no graph outlives the backward that frees it: a step the
    optimiser skips (a non-finite loss, a gradient-scaler overflow), a fused optimiser or a copy
    of the net between steps all find nothing stale. Without autograd (validation, inference) g
    is cached while the tokens and the text tower stay as they are (their in-place version
    counters, moved by loads and by in-place edits), on the same device, dtype and autocast
    state; any training forward drops the cache, since the step after it may change the tokens
    without moving their counters (fused optimisers do). Within ``computed_once()`` every call
    in one autograd and autocast mode returns that mode's first g, graph and all: a step that
    runs the net on several images (Mono-ViFI encodes five frames and three views) pays for one
    text pass, and the uses' gradients add up through it as they would through passes of their
    own.
    """

    def __init__(self, text: TextTower, num_tokens: int = 256, template: str = TEMPLATE):
        super().__init__()
        if num_tokens < 2:
            raise ConfigError(f"num_tokens={num_tokens}: at least 2 depth tokens are needed")
        self.text = text
        token_ids, self.placeholder, _ = text.prompt_template(template)
        self.register_buffer("token_ids", token_ids, persistent=False)
        self.tokens = nn.Parameter(
            torch.randn(num_tokens, text.width) * 0.02
        )  # N(0, 0.02), as the paper
        self._cache: Tensor | None = None
        self._cache_key: tuple | None = None
        self._shared: dict[tuple, Tensor] | None = None  # within computed_once: g per mode

    @contextmanager
    def computed_once(self) -> Iterator[None]:
        """Within: one g for every call in the same autograd and autocast mode (see the class),
        dropped on leaving. The tokens and the text tower must not change within (an optimiser
        step belongs after it)."""
        if self._shared is not None:  # nested: the outer block's
            yield
            return
        self._shared = {}
        try:
            yield
        finally:
            self._shared = None

    def forward(self) -> Tensor:
        if self._shared is None:
            return self._forward()
        mode = (torch.is_grad_enabled(), self._autocast())
        if mode not in self._shared:
            self._shared[mode] = self._forward()
        return self._shared[mode]

    def _forward(self) -> Tensor:
        if torch.is_grad_enabled():
            self._cache = self._cache_key = None
            return self._encode()
        key = self._state_key()
        if self._cache is None or self._cache_key != key:
            self._cache, self._cache_key = self._encode(), key
        return self._cache

    def _encode(self) -> Tensor:
        g = self.text.encode_with_tokens(self.token_ids, self.placeholder, self.tokens)
        return F.normalize(g, dim=-1)

    def _autocast(self) -> torch.dtype | None:
        """The autocast dtype on the tokens' device (None: autocast off)."""
        device = self.tokens.device.type
        return torch.get_autocast_dtype(device) if torch.is_autocast_enabled(device) else None

    def _state_key(self) -> tuple:
        versions = tuple(t._version for t in (self.tokens, *self.text.parameters()))
        return versions, self.tokens.device, self.tokens.dtype, self._autocast()


class HybridEncoder(nn.Module):
    """CLIP and/or DINOv2 towers -> 4 fused feature maps (B, D, h, w) in the text space.

    With both towers every level lives on the DINO grid (stride 14); with one tower, on its grid.
    """

    def __init__(
        self,
        clip: ClipVisualTower | None,
        dino: DinoTower | None,
        text_dim: int,
        fusion: str = "project",
        clip_resize: str = "bilinear",
    ):
        super().__init__()
        if clip is None and dino is None:
            raise ConfigError("the hybrid encoder needs at least one tower (use_clip or use_dino)")
        _check_choice("fusion", fusion)
        _check_choice("clip_resize", clip_resize)
        self.clip, self.dino, self.clip_resize = clip, dino, clip_resize
        clip_ch = clip.channels if clip is not None else [0] * 4
        dino_ch = dino.channels if dino is not None else [0] * 4
        if fusion == "authors":
            self.clip_proj = _authors_clip_projections(clip, dino, text_dim)
            self.proj = None
        else:
            self.clip_proj = None
            self.proj = nn.ModuleList(
                nn.Conv2d(c + d, text_dim, 1) for c, d in zip(clip_ch, dino_ch, strict=True)
            )

    def forward(self, images: Tensor) -> list[Tensor]:
        clip_maps = self.clip(images) if self.clip is not None else None
        return self.fuse(clip_maps, images)

    def fuse(self, clip_maps: Sequence[Tensor] | None, images: Tensor) -> list[Tensor]:
        """The 4 fused levels from the CLIP maps (already computed: a multi-frame net builds
        them around its cost volume) and the DINO tower run on ``images``."""
        clip_maps = clip_maps if clip_maps is not None else [None] * 4
        dino_maps = self.dino(images) if self.dino is not None else [None] * 4
        fused = []
        for k, (c, d) in enumerate(zip(clip_maps, dino_maps, strict=True)):
            if c is not None and d is not None:
                mode = (
                    dict(mode="bilinear", align_corners=False)
                    if self.clip_resize == "bilinear"
                    else dict(mode="nearest")
                )
                c = F.interpolate(c, size=d.shape[-2:], **mode)
            if self.clip_proj is not None:  # the authors': resize, project, then [DINO, CLIP]
                fused.append(torch.cat([d, self.clip_proj[k](c)], dim=1))
                continue
            x = torch.cat([t for t in (c, d) if t is not None], dim=1)
            fused.append(self.proj[k](x))
        return fused


def _authors_clip_projections(
    clip: ClipVisualTower | None, dino: DinoTower | None, text_dim: int
) -> nn.ModuleList:
    """The authors' CLIP side of the fusion: level 0 as it is (RN50's layer1 has 256 channels,
    what 768 DINO channels leave of D = 1024), levels 1-3 by a 1x1 convolution to D - C_dino."""
    if clip is None or dino is None:
        raise ConfigError("fusion='authors' concatenates DINO and CLIP: keep use_clip and use_dino")
    width = [text_dim - d for d in dino.channels]
    if min(width) <= 0 or clip.channels[0] != width[0]:
        raise ConfigError(
            f"fusion='authors' needs CLIP's first level ({clip.channels[0]} channels) to fill "
            f"the text dimension {text_dim} beside DINO's {dino.channels[0]} as it is"
        )
    return nn.ModuleList(
        [nn.Identity()]
        + [nn.Conv2d(c, w, 1) for c, w in zip(clip.channels[1:], width[1:], strict=True)]
    )


def _encode_align_decode(
    net: nn.Module, images: Tensor, weight: Tensor | None, scales: Sequence[int] | None = None
) -> dict[int, Tensor]:
    """The forward of both Hybrid-depth forms: encoder, ALIGN on every level with ``weight`` =
    scale * g (f_d replaces f, or joins it under "concat"; None: no ALIGN), decoder (``scales``:
    those to decode, None for all)."""
    images = network_input(images, net.input_multiple, type(net).__name__)
    return align_decode(net, net.encoder(images), weight, images.shape[-2:], scales)


def align_decode(
    net: nn.Module,
    levels: list[Tensor],
    weight: Tensor | None,
    size: tuple[int, int],
    scales: Sequence[int] | None = None,
) -> dict[int, Tensor]:
    """ALIGN (as ``net.align_mode`` says) on the fused ``levels``, then ``net.decoder`` to
    disparities at the input ``size`` (at ``scales``, None: all the decoder has)."""
    levels = aligned_levels(net.align_mode, levels, weight)
    if scales is None:
        return net.decoder(levels, size)
    return net.decoder(levels, size, scales)


def aligned_levels(mode: str, levels: list[Tensor], weight: Tensor | None) -> list[Tensor]:
    """The levels the decoder reads: ALIGN's f_d with ``weight`` = scale * g in place of each
    fused level f, or ``[f_d, f]`` under "concat" (the authors' order); ``levels`` as they are
    without ALIGN (``weight`` None)."""
    if weight is None:
        return levels
    aligned = [align(f, weight, 1.0) for f in levels]
    if mode == "concat":
        aligned = [torch.cat([f_d, f], dim=1) for f, f_d in zip(levels, aligned, strict=True)]
    return aligned


def align(features: Tensor, g: Tensor, scale: float) -> Tensor:
    """Pixel-wise alignment: (B, D, h, w) features, L2-normalised per pixel, against g (N, D)
    -> (B, N, h, w) scaled cosine similarities (a fixed 1x1 convolution with weight scale * g)."""
    return scale * torch.einsum("bdhw,nd->bnhw", F.normalize(features, dim=1), g)


class FusionBlock(nn.Module):
    """RefineNet-style fusion: (path + residual(skip)), a residual unit, bilinear resizing to
    ``size`` and a 1x1 convolution. The 1x1 runs before the resize: the two commute exactly (a
    bilinear resize mixes pixels with weights summing to 1, the 1x1 mixes channels), and before
    an upsampling it has a quarter of the pixels to do."""

    def __init__(self, channels: int, with_skip: bool = True):
        super().__init__()
        self.skip = ResidualConvUnit(channels) if with_skip else None
        self.refine = ResidualConvUnit(channels)
        self.out = nn.Conv2d(channels, channels, 1)

    def forward(self, path: Tensor, skip: Tensor | None, size: tuple[int, int]) -> Tensor:
        x = path if self.skip is None else path + self.skip(skip)
        x = self.out(self.refine(x))
        return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


class DisparityHead(nn.Module):
    """One scale's head: a 3x3 convolution to half the features and ReLU on the fused path,
    bilinear resizing to the scale's size, a 3x3 convolution to one channel and a sigmoid
    (Monodepth2's disparity). As in DPT's head, the wide convolution runs before the upsampling
    (for scale 0: on the stride-2 path, a quarter of the pixels); the other scales' paths are at
    their own size already. The last bias starts at ``INITIAL_DISPARITY``."""

    def __init__(self, features: int):
        super().__init__()
        self.reduce = nn.Conv2d(features, features // 2, 3, padding=1)
        self.conv = nn.Conv2d(features // 2, 1, 3, padding=1)
        start_disparity_at(self.conv, INITIAL_DISPARITY)

    def forward(self, path: Tensor, size: tuple[int, int]) -> Tensor:
        x = F.relu(self.reduce(path))
        if tuple(x.shape[-2:]) != tuple(size):
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
        return torch.sigmoid(self.conv(x))


class DPTDecoder(nn.Module):
    """DPT-style decoder: 4 maps on any grids -> {s: sigmoid disparity (B, 1, H/2^s, W/2^s)}.

    Reassemble: 1x1 projection, resampling to strides 4/8/16/32 of the input, 3x3 convolution.
    Fusion runs top-down to strides 16, 8, 4 and 2; heads read stride 8 (scale 3), 4 (scale 2)
    and 2 (scales 1 and 0, the latter upsampled inside its head). ``scales`` picks the scales
    decoded (inference needs scale 0 only; training all four).
    """

    input_multiple = 32
    num_scales = NUM_SCALES

    def __init__(self, in_channels: Sequence[int], features: int = 256):
        super().__init__()
        widths = [max(features // 4, 8), max(features // 2, 8), features, features]
        self.project = nn.ModuleList(
            nn.Conv2d(c, w, 1) for c, w in zip(in_channels, widths, strict=True)
        )
        self.resample = nn.ModuleList(nn.Conv2d(w, features, 3, padding=1) for w in widths)
        self.fuse = nn.ModuleList(FusionBlock(features, with_skip=k < 3) for k in range(4))
        self.heads = nn.ModuleList(DisparityHead(features) for _ in range(NUM_SCALES))

    def forward(
        self, levels: Sequence[Tensor], size: tuple[int, int], scales: Sequence[int] = ALL_SCALES
    ) -> dict[int, Tensor]:
        height, width = size
        grid = [(height // s, width // s) for s in (4, 8, 16, 32)]
        maps = [
            self.resample[k](
                F.interpolate(
                    self.project[k](x), size=grid[k], mode="bilinear", align_corners=False
                )
            )
            for k, x in enumerate(levels)
        ]
        path = self.fuse[3](maps[3], None, grid[2])  # stride 32 -> 16
        paths = {3: self.fuse[2](path, maps[2], grid[1])}  # -> 8: scale 3
        paths[2] = self.fuse[1](paths[3], maps[1], grid[0])  # -> 4: scale 2
        paths[1] = self.fuse[0](paths[2], maps[0], (height // 2, width // 2))  # -> 2: scales 1, 0
        paths[0] = paths[1]
        return {s: self.heads[s](paths[s], (height >> s, width >> s)) for s in sorted(set(scales))}


def _decoder(kind: str, in_channels: int, features: int | None, has_dino: bool) -> nn.Module:
    _check_choice("decoder", kind)
    if features is None:
        features = DECODER_FEATURES[kind]
    elif isinstance(features, bool) or not isinstance(features, int) or features < 2:
        raise ConfigError(f"decoder_features={features!r}: give an integer of 2 or more")
    if kind == "hybrid":
        return DPTDecoder([in_channels] * 4, features)
    if not has_dino:
        raise ConfigError(
            "decoder='authors' reads every level on the DINO patch grid: keep use_dino"
        )
    widths = (features, 2 * features, 4 * features, 4 * features)  # 256/512/1024/1024 at 256
    return DepthAnythingHead([in_channels] * 4, features, widths)


class _DecodedNet(nn.Module):
    """What a Hybrid-depth net's input size and output scales follow: its decoder's."""

    @property
    def input_multiple(self) -> int:
        return self.decoder.input_multiple

    @property
    def num_scales(self) -> int:
        return self.decoder.num_scales


class HybridDepthNet(_DecodedNet):
    """Hybrid encoder -> ALIGN with the learnable depth prompts -> decoder.

    Input [0, 1] RGB (B, 3, H, W), H and W multiples of ``input_multiple``; output
    {s: (B, 1, H/2^s, W/2^s)} for the decoder's ``num_scales`` scales.
    """

    def __init__(
        self,
        encoder: HybridEncoder,
        prompts: DepthPrompts,
        align_mode: str = "replace",
        align_scale: float = 1 / CLIP_TEMPERATURE,
        text_norm: str = "row",
        decoder: str = "hybrid",
        decoder_features: int | None = None,
    ):
        super().__init__()
        _check_choice("align", align_mode)
        _check_choice("text_norm", text_norm)
        if not math.isfinite(align_scale) or align_scale <= 0:
            raise ConfigError(f"align_scale={align_scale}: give a positive similarity scale")
        self.encoder, self.prompts = encoder, prompts
        self.align_mode, self.align_scale, self.text_norm = align_mode, align_scale, text_norm
        num_tokens, text_dim = prompts.tokens.shape[0], prompts.text.embed_dim
        width = {"replace": num_tokens, "concat": text_dim + num_tokens, "none": text_dim}
        self.level_width = width[align_mode]  # of each level the decoder reads
        has_dino = encoder.dino is not None
        self.decoder = _decoder(decoder, self.level_width, decoder_features, has_dino)
        if align_mode == "none":
            prompts.tokens.requires_grad_(False)  # unused: nothing may wait for its gradient

    def forward(self, images: Tensor) -> dict[int, Tensor]:
        return _encode_align_decode(self, images, self.align_weight())

    def align_weight(self) -> Tensor | None:
        """ALIGN's 1x1 weight ``align_scale * g`` (N, D); None without ALIGN."""
        if self.align_mode == "none":
            return None
        g = self.prompts()
        if self.text_norm == "frobenius":
            g = g / g.norm()
        return self.align_scale * g

    def for_inference(self, fold: bool = True) -> FoldedHybridDepthNet:
        """This net with the prompt embeddings folded into ALIGN as a fixed 1x1 convolution and
        no text tower: what is exported and served (it shares the encoder and decoder).
        ``fold=False`` skips the text pass and leaves that weight zero: the form a saved
        inference state loads into."""
        if fold:
            with torch.no_grad():
                weight = self.align_weight()  # None without ALIGN
        elif self.align_mode == "none":
            weight = None
        else:
            tokens = self.prompts.tokens
            weight = tokens.new_zeros(len(tokens), self.prompts.text.embed_dim)
        return FoldedHybridDepthNet(self.encoder, self.decoder, self.align_mode, weight)

    def stage1_modules(self) -> dict[str, nn.Module]:
        """The parts a stage-1 (coarse) checkpoint holds: the encoder (towers and fusion), which
        the coarse stage trains, and the frozen text tower it ranks against."""
        return {"encoder": self.encoder, "text": self.prompts.text}


class FoldedHybridDepthNet(_DecodedNet):
    """Hybrid-depth for inference: encoder, ALIGN as a constant 1x1 convolution (weight
    ``align_scale * g``, a buffer), decoder. It holds no text tower: the learned prompts are
    constants once training ends. Built by ``HybridDepthNet.for_inference()``."""

    def __init__(
        self, encoder: HybridEncoder, decoder: nn.Module, align_mode: str, weight: Tensor | None
    ):
        super().__init__()
        self.encoder, self.decoder, self.align_mode = encoder, decoder, align_mode
        if weight is not None:
            self.register_buffer("align_weight", weight.detach().clone())

    def forward(self, images: Tensor) -> dict[int, Tensor]:
        """{0: disparity}: inference reads scale 0 only, so the other heads do not run."""
        return _encode_align_decode(self, images, getattr(self, "align_weight", None), (0,))


@dataclass(frozen=True)
class HybridConfig:
    """The architecture options of a Hybrid-depth net (the module docstring says what each
    means; defaults: the paper). The builders take them as keyword arguments; each value is
    checked where it is used, when the net is built."""

    num_tokens: int = 256  # learnable depth prompts N ("This patch appears to be X", X learnt)
    align: str = "replace"  # replace (paper: the decoder reads f_d alone) | concat (authors:
    # [f_d, f]) | none (the fused f without language alignment: the "w/o fi-gc" ablation)
    align_scale: float = 1 / CLIP_TEMPERATURE  # s in f_d = s * <f / |f|, g_j>
    text_norm: str = "row"  # g with unit rows | frobenius (also / the N x D matrix's Frobenius
    # norm, each row 1/sqrt(N): the authors' 100 then is 100/sqrt(N) * cos)
    fusion: str = "project"  # project (paper: [CLIP, DINO], a learnable 1x1 to the text
    # dimension D) | authors ([DINO, CLIP], CLIP's level 0 as it is, levels 1-3 by a 1x1)
    clip_resize: str = "bilinear"  # CLIP maps to the DINO grid: bilinear | nearest (authors:
    # legacy nearest, floor(dst * in / out))
    use_clip: bool = True  # the CLIP RN50 tower (false: the "DINOv2 only" ablation)
    use_dino: bool = True  # the DINOv2 tower (false: the "CLIP only" ablation)
    clip_normalisation: str = "clip"  # CLIP's input mean/std: clip | imagenet | none
    dino_normalisation: str = "imagenet"  # DINOv2's: imagenet | clip | none (raw [0, 1])
    text_trainable: str = "none"  # the text tower: none (paper: frozen; the tokens always
    # train) | authors (token and positional embeddings, final LayerNorm, projection) | all
    dino_trainable: str = "all"  # all (paper) | last_block (authors' stage 2) | none
    dino_norm: bool = True  # DINOv2's final LayerNorm on every tapped block
    decoder: str = "hybrid"  # hybrid (our DPT-style decoder, sigmoid disparities at 4 scales) |
    # authors (Depth-Anything's DPT head, one ReLU disparity at scale 0)
    decoder_features: int | None = None  # the decoder's fusion width (None: 128 for ours,
    # Depth-Anything's for ViT-B; 256 for the authors')


HYBRID_OPTIONS = frozenset(f.name for f in fields(HybridConfig))


def _build(
    clip_model: open_clip.CLIP, dino_tower: Callable[..., DinoTower], config: HybridConfig
) -> HybridDepthNet:
    """The net from a CLIP model and ``dino_tower(norm=, normalisation=)`` building its DINO."""
    c = config
    dino = dino_tower(norm=c.dino_norm, normalisation=c.dino_normalisation) if c.use_dino else None
    text = TextTower.from_clip(clip_model)
    text.set_trainable(c.text_trainable)
    clip = ClipVisualTower(clip_model.visual, c.clip_normalisation) if c.use_clip else None
    if dino is not None:
        dino.set_trainable(c.dino_trainable)
    encoder = HybridEncoder(clip, dino, text.embed_dim, c.fusion, c.clip_resize)
    prompts = DepthPrompts(text, c.num_tokens)
    return HybridDepthNet(
        encoder, prompts, c.align, c.align_scale, c.text_norm, c.decoder, c.decoder_features
    )


def _options(builder: Callable[..., nn.Module]) -> Callable[..., nn.Module]:
    """Declares to the registry that ``builder`` takes ``HybridConfig``'s fields as ``**options``
    besides its own parameters."""
    own = {
        name for name, p in inspect.signature(builder).parameters.items() if p.kind != p.VAR_KEYWORD
    }
    builder.option_names = frozenset(own) | HYBRID_OPTIONS
    return builder


@register_depth_net
@_options
def hybrid_rn50_vitb14(
    clip_weights: str | None = None, dino_weights: str | None = None, **options
) -> nn.Module:
    """Hybrid-depth with CLIP RN50 and DINOv2 ViT-B/14 (the paper's model): ``HybridConfig``'s
    options.

    ``clip_weights``: None (random), an open_clip tag ("openai") or a local file;
    ``dino_weights``: None, a timm tag / True, or a local file.
    """
    return _build(
        create_clip("RN50", clip_weights),
        partial(DinoTower, "vit_base_patch14_dinov2", weights=dino_weights),
        HybridConfig(**options),
    )


@register_depth_net
@_options
def hybrid_tiny(
    clip_weights: str | None = None, dino_weights: str | None = None, **options
) -> nn.Module:
    """A tiny Hybrid-depth (tiny CLIP, 4-block 32-wide ViT) for tests and quick demos:
    ``HybridConfig``'s options, with 16 tokens and 16 decoder features by default.

    ``clip_weights`` / ``dino_weights``: None (random), ``"world"`` (the world-pretrained towers
    shipped with the package) or a local file of the tiny tower's shapes.
    """
    return _build(
        create_clip("RN50", clip_weights, tiny=True),
        partial(DinoTower, weights=dino_weights, **TINY_VIT),
        HybridConfig(**{"num_tokens": 16, "decoder_features": 16, **options}),
    )
