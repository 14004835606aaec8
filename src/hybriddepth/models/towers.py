"""The feature towers of Hybrid-depth: CLIP RN50 (image, and a frozen text encoder) and DINOv2.

Image towers take [0, 1] RGB images (B, 3, H, W), apply their own normalisation and return four
NCHW feature maps. Weights are chosen the same way everywhere: ``None`` builds a randomly
initialised network; a tag (``"openai"``, ``"lvd142m"``) asks open_clip / timm for published
weights, which needs internet or a filled Hugging Face cache (set ``HF_HUB_OFFLINE=1`` on machines
without internet so that this fails at once instead of retrying); a path loads a local
``.safetensors`` file or a ``.pt``/``.pth``/``.bin`` state dict, read without unpickling code,
after checking that every key and shape fits.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import open_clip
import safetensors.torch
import timm
import torch
import torch.nn.functional as F
from open_clip.constants import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    OPENAI_DATASET_MEAN,
    OPENAI_DATASET_STD,
)
from open_clip.modified_resnet import ModifiedResNet
from torch import nn

from hybriddepth.errors import ConfigError
from hybriddepth.models.weights import shapes, state_mismatch

WeightsPath = str | os.PathLike[str]

_WEIGHTS_SUFFIXES = (".safetensors", ".pt", ".pth", ".bin")
_CLIP_WEIGHTS_HINT = (
    "for the paper's weights (OpenAI's CLIP RN50 release in open_clip's layout, open_clip tag "
    "'openai') download open_clip_model.safetensors (or open_clip_pytorch_model.bin) from "
    "https://huggingface.co/timm/resnet50_clip.openai and pass its path as the weights"
)
_STEM = ("conv1", "bn1", "act1", "conv2", "bn2", "act2", "conv3", "bn3", "act3", "avgpool")
_STAGES = ("layer1", "layer2", "layer3", "layer4")


def create_clip(
    arch: str = "RN50",
    weights: WeightsPath | None = None,
    tiny: bool = False,
    *,
    quick_gelu: bool = True,
) -> open_clip.CLIP:
    """An open_clip CLIP model, randomly initialised or with the given weights.

    Args:
        arch: open_clip architecture name (ignored when ``tiny``).
        weights: None (random), an open_clip tag such as ``"openai"``, or a local file path. A
            file is loaded into whichever architecture is built, ``tiny`` included.
        tiny: build a tiny CLIP of the same kind for tests: a ModifiedResNet with one block per
            stage (32/64/128/256 channels), 64-pixel images, a 2-layer 32-wide text transformer
            with CLIP's 49408-token vocabulary and 77-token context, 32-d embeddings.
        quick_gelu: force QuickGELU in the text transformer, as every published RN50 CLIP
            (OpenAI's included) was trained with it; False keeps the architecture's own
            activation (GELU for "RN50"). The key layout is the same either way.

    Returns:
        The CLIP model (``.visual`` is a ModifiedResNet for RN50-style architectures).
    """
    published = weights is not None and not _is_path(weights)
    if tiny:
        if published:
            raise ConfigError(f"tiny CLIP has no published weights ({weights!r}); pass a file")
        model = _tiny_clip(quick_gelu)
    else:
        if arch not in open_clip.list_models():
            raise ConfigError(f"unknown open_clip architecture {arch!r}; try 'RN50'")
        if published:
            return _published_clip(arch, str(weights), quick_gelu)
        model = open_clip.create_model(arch, pretrained=None, force_quick_gelu=quick_gelu)
    if weights is not None:
        _load_weights_file(model, Path(weights), _CLIP_WEIGHTS_HINT)
    return model


def _tiny_clip(quick_gelu: bool) -> open_clip.CLIP:
    # embed_dim 64 > the tiny ViT width 32, as RN50 CLIP (1024) > ViT-B (768): every fusion works
    vision = open_clip.CLIPVisionCfg(layers=(1, 1, 1, 1), width=8, image_size=64)
    text = open_clip.CLIPTextCfg(context_length=77, vocab_size=49408, width=32, heads=2, layers=2)
    return open_clip.CLIP(embed_dim=64, vision_cfg=vision, text_cfg=text, quick_gelu=quick_gelu)


def _published_clip(arch: str, tag: str, quick_gelu: bool) -> open_clip.CLIP:
    tags = open_clip.list_pretrained_tags_by_model(arch)
    if tag not in tags:
        raise ConfigError(
            f"open_clip has no weights {tag!r} for {arch!r} (tags: {tags}); give a tag or the path "
            f"of a local weights file; {_CLIP_WEIGHTS_HINT}"
        )
    try:
        return open_clip.create_model(arch, pretrained=tag, force_quick_gelu=quick_gelu)
    except (RuntimeError, OSError) as err:  # open_clip reports a failed download as RuntimeError
        raise ConfigError(
            f"could not fetch CLIP {arch} weights {tag!r} ({err}); without internet use a local "
            f"file: {_CLIP_WEIGHTS_HINT}"
        ) from err


def _is_path(weights: WeightsPath) -> bool:
    """Whether a weights value names a file rather than a library tag."""
    if isinstance(weights, os.PathLike):
        return True
    return weights.endswith(_WEIGHTS_SUFFIXES) or "/" in weights or os.sep in weights


def _read_state_dict(path: Path, hint: str) -> dict[str, torch.Tensor]:
    """A flat {name: tensor} dict from a safetensors file or a plain torch state dict."""
    if not path.is_file():
        raise ConfigError(f"weights file {path} does not exist; {hint}")
    try:
        if path.suffix == ".safetensors":
            state = safetensors.torch.load_file(str(path))
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # each format fails in its own way on a corrupt or foreign file
        raise ConfigError(
            f"cannot read weights file {path} ({type(err).__name__}): it must be a safetensors "
            f"file or a plain torch state dict (pickled objects and TorchScript archives are "
            f"refused, never unpickled); {hint}"
        ) from err
    if not isinstance(state, Mapping) or not all(
        isinstance(value, torch.Tensor) for value in state.values()
    ):
        raise ConfigError(f"weights file {path} does not hold a flat state dict of tensors; {hint}")
    return dict(state)


def _load_weights_file(model: nn.Module, path: Path, hint: str) -> None:
    """Strict load of a weights file, refused with the first key that does not fit."""
    state = _read_state_dict(path, hint)
    problem = state_mismatch(shapes(model.state_dict()), shapes(state))
    if problem:
        raise ConfigError(
            f"weights file {path} does not fit {type(model).__name__} ({problem}): "
            f"it holds another architecture; {hint}"
        )
    model.load_state_dict(state, strict=True)


# What a tower subtracts from and divides its [0, 1] input by: CLIP's own statistics (its
# pretraining), ImageNet's (DINOv2's pretraining; the authors' stage 1 gives them to CLIP too), or
# nothing (the authors' stage 2 feeds the towers raw [0, 1] images).
NORMALISATIONS = {
    "clip": (OPENAI_DATASET_MEAN, OPENAI_DATASET_STD),
    "imagenet": (IMAGENET_MEAN, IMAGENET_STD),
    "none": ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0)),
}


class _InputNormalisation:
    """Towers normalise [0, 1] inputs with ``mean`` / ``std`` buffers of their own (not saved:
    they follow the tower's ``normalisation`` option)."""

    def _register_normalisation(self, mode: str, option: str) -> None:
        if mode not in NORMALISATIONS:
            raise ConfigError(f"{option}={mode!r}: choose one of {sorted(NORMALISATIONS)}")
        mean, std = NORMALISATIONS[mode]
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)


class ClipVisualTower(_InputNormalisation, nn.Module):
    """CLIP's ModifiedResNet without its attention pool: 4 maps at strides 4, 8, 16, 32.

    The attention pool is dropped: it only works at the square training size and the depth net
    uses the stage outputs. Modules are shared with ``visual`` (not copied) and keep open_clip's
    names, so ``visual``'s state dict minus ``attnpool.*`` loads into this tower.

    ``normalisation`` names the input's ``NORMALISATIONS`` entry ("clip": CLIP's own).

    Attributes:
        channels: channels of the 4 maps (256/512/1024/2048 for RN50).
        strides: their strides (4, 8, 16, 32).
    """

    strides = (4, 8, 16, 32)

    def __init__(self, visual: ModifiedResNet, normalisation: str = "clip"):
        super().__init__()
        if not isinstance(visual, ModifiedResNet):
            raise ConfigError(
                f"ClipVisualTower needs an RN50-style CLIP (ModifiedResNet image tower), got "
                f"{type(visual).__name__}; build the CLIP with arch 'RN50'"
            )
        for name in (*_STEM, *_STAGES):
            self.add_module(name, getattr(visual, name))
        self.channels: list[int] = [getattr(self, name)[-1].bn3.num_features for name in _STAGES]
        self._register_normalisation(normalisation, "clip_normalisation")

    @classmethod
    def from_clip(cls, clip_model: open_clip.CLIP, normalisation: str = "clip") -> ClipVisualTower:
        """The image tower of an open_clip CLIP (shares its modules)."""
        return cls(clip_model.visual, normalisation)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        """[0, 1] RGB (B, 3, H, W) -> [(B, channels[k], H / strides[k], W / strides[k])] * 4.

        Sizes are floored at each halving, as in any strided ResNet.
        """
        first = self.stem(images)
        return [first, *self.trunk(first)]

    def stem(self, images: torch.Tensor) -> torch.Tensor:
        """The stride-4 part: normalisation, the 3-conv stem and ``layer1`` -> the first map
        (B, channels[0], H / 4, W / 4). A multi-frame net matches frames on it."""
        x = (images - self.mean) / self.std
        for name in (*_STEM, _STAGES[0]):
            x = getattr(self, name)(x)
        return x

    def trunk(self, first: torch.Tensor) -> list[torch.Tensor]:
        """``layer2`` to ``layer4`` on a stride-4 map -> the other three maps."""
        features = []
        for name in _STAGES[1:]:
            first = getattr(self, name)(first)
            features.append(first)
        return features


DINO_TRAINABLE = ("all", "last_block", "none")
# DINOv2 resamples its position embedding by a scale factor with this offset added to the grid
# size (bicubic, no antialiasing): the grid it was trained and is used with at any input size.
_POS_EMBED_OFFSET = 0.1


class DinoTower(_InputNormalisation, nn.Module):
    """A DINOv2 ViT from timm (ViT-B/14 by default) -> 4 intermediate block outputs as NCHW maps.

    Any input size works: the input is resized (bilinear) to the nearest multiple of the patch
    size on each side, halves rounding up and at least one patch, so 640x192 runs at 644x196 and
    gives 46x14 tokens. The forward is DINOv2's own: its 37x37 position embedding is resampled to
    the token grid as DINOv2 does it (bicubic by a scale factor of (grid + 0.1) / 37, no
    antialiasing; timm's resampling to an exact size gives other embeddings), and each tapped
    block goes through the final LayerNorm when ``norm`` (``get_intermediate_layers(...,
    norm=True)``, as DPT heads on DINOv2 and the authors read it). The blocks after the last
    index and the head are pruned (and the final norm without ``norm``), so every parameter of
    the tower takes part in ``forward``.

    Args:
        model_name: timm model name of a DINOv2-style ViT (a class token, no registers).
        indices: block indices (0-based, increasing) whose outputs are returned.
        weights: None/False (random), True (timm's default published weights), a timm tag such as
            ``"lvd142m"``, or a local file holding the timm model's state dict.
        norm: apply the final LayerNorm to each returned block output.
        normalisation: the input's ``NORMALISATIONS`` entry ("imagenet": DINOv2's own).
        **timm_kwargs: passed to ``timm.create_model`` (e.g. ``embed_dim=32, depth=4,
            num_heads=2`` for a tiny tower); ``dynamic_img_size`` is always on.

    Attributes:
        channels: channels of the 4 maps (768 for ViT-B).
        patch_size: the patch side (14); the maps have stride ``patch_size`` w.r.t. the resized
            input.
        indices: the block indices returned.
    """

    def __init__(
        self,
        model_name: str = "vit_base_patch14_dinov2",
        indices: Sequence[int] = (2, 5, 8, 11),
        weights: WeightsPath | bool | None = None,
        norm: bool = True,
        normalisation: str = "imagenet",
        **timm_kwargs,
    ):
        super().__init__()
        if not timm.is_model(model_name):
            raise ConfigError(f"unknown timm model {model_name!r}; try 'vit_base_patch14_dinov2'")
        kwargs = {**timm_kwargs, "dynamic_img_size": True}
        model = _create_timm(model_name, weights, kwargs)
        _check_dinov2_layout(model, model_name)
        self.indices = _check_indices(indices, len(model.blocks))
        model.prune_intermediate_layers(list(self.indices), prune_norm=not norm, prune_head=True)
        self.model, self.norm = model, norm
        patch_h, patch_w = model.patch_embed.patch_size
        if patch_h != patch_w:
            raise ConfigError(f"{model_name} has non-square patches {patch_h}x{patch_w}")
        self.patch_size: int = patch_h
        self.channels: list[int] = [model.embed_dim] * len(self.indices)
        self._register_normalisation(normalisation, "dino_normalisation")
        self.trainable = "all"

    def set_trainable(self, mode: str) -> None:
        """ "all" parameters train, only the "last_block" returned (the authors' stage 2 trains
        ``blocks.11`` alone), or "none" (frozen, and kept in eval mode)."""
        if mode not in DINO_TRAINABLE:
            raise ConfigError(f"dino_trainable={mode!r}: choose one of {DINO_TRAINABLE}")
        self.trainable = mode
        self.requires_grad_(mode == "all")
        if mode == "last_block":
            self.model.blocks[self.indices[-1]].requires_grad_(True)
        self.train(self.training)

    def train(self, mode: bool = True) -> DinoTower:
        return super().train(mode and self.trainable != "none")

    def input_size(self, height: int, width: int) -> tuple[int, int]:
        """The (height, width) an input of this size is resized to: nearest patch multiples."""
        p = self.patch_size
        return max(1, (height + p // 2) // p) * p, max(1, (width + p // 2) // p) * p

    def position_embedding(self, height: int, width: int) -> torch.Tensor:
        """(1, 1 + height * width, C): the class token's entry and the patch grid's, resampled to
        a ``height`` x ``width`` token grid as DINOv2 resamples it."""
        pos_embed = self.model.pos_embed
        side = math.isqrt(pos_embed.shape[1] - 1)
        if (height, width) == (side, side):
            return pos_embed
        channels = pos_embed.shape[-1]
        grid = pos_embed[:, 1:].float().reshape(1, side, side, channels).permute(0, 3, 1, 2)
        scale = ((height + _POS_EMBED_OFFSET) / side, (width + _POS_EMBED_OFFSET) / side)
        grid = F.interpolate(grid, scale_factor=scale, mode="bicubic", antialias=False)
        grid = grid.permute(0, 2, 3, 1).reshape(1, height * width, channels)
        return torch.cat([pos_embed[:, :1], grid.to(pos_embed.dtype)], dim=1)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        """[0, 1] RGB (B, 3, H, W) -> [(B, C, h, w)] * 4 with (h, w) = input_size(H, W) / patch."""
        size = self.input_size(*images.shape[-2:])
        if size != tuple(images.shape[-2:]):
            images = F.interpolate(images, size=size, mode="bilinear", align_corners=False)
        model = self.model
        patches = model.patch_embed((images - self.mean) / self.std)  # (B, h, w, C)
        batch, height, width, channels = patches.shape
        x = torch.cat([model.cls_token.expand(batch, -1, -1), patches.flatten(1, 2)], dim=1)
        x = x + self.position_embedding(height, width)
        maps = []
        for i, block in enumerate(model.blocks):
            x = block(x)
            if i in self.indices:
                tokens = (model.norm(x) if self.norm else x)[:, 1:]
                maps.append(tokens.reshape(batch, height, width, channels).permute(0, 3, 1, 2))
        return maps


def _check_dinov2_layout(model: nn.Module, name: str) -> None:
    """DinoTower runs the token path itself: one class token, an absolute position embedding
    with an entry for it over a square grid, no registers, no dropout or pre-norm around it."""

    def inert(module: nn.Module | None) -> bool:
        return (
            module is None
            or isinstance(module, nn.Identity)
            or (isinstance(module, nn.Dropout) and module.p == 0)
        )

    pos_embed = getattr(model, "pos_embed", None)
    grid = pos_embed.shape[1] - 1 if pos_embed is not None else 0
    if (
        getattr(model, "cls_token", None) is None
        or getattr(model, "num_reg_tokens", 0)
        or getattr(model, "no_embed_class", True)
        or grid < 1
        or math.isqrt(grid) ** 2 != grid
        or not all(inert(getattr(model, n, None)) for n in ("pos_drop", "patch_drop", "norm_pre"))
    ):
        raise ConfigError(
            f"{name} is not a DINOv2-style ViT (one class token with a position embedding over a "
            "square grid, no registers, no dropout); use vit_base_patch14_dinov2"
        )


def _create_timm(model_name: str, weights: WeightsPath | bool | None, kwargs: dict) -> nn.Module:
    if weights is None or weights is False:
        return timm.create_model(model_name, pretrained=False, **kwargs)
    if weights is not True and _is_path(weights):
        model = timm.create_model(model_name, pretrained=False, **kwargs)
        hint = (
            f"save the state dict of timm.create_model({model_name!r}) or {_timm_hint(model_name)}"
        )
        _load_weights_file(model, Path(weights), hint)
        return model
    name = model_name if weights is True else f"{model_name}.{weights}"
    try:
        timm.models.get_pretrained_cfg(name, allow_unregistered=False)
    except RuntimeError as err:  # timm's answer to an unknown tag
        raise ConfigError(
            f"timm has no weights {name!r} ({err}); published: "
            f"{timm.list_pretrained(model_name + '*')}; or pass the path of a local file"
        ) from err
    try:
        return timm.create_model(name, pretrained=True, **kwargs)
    except OSError as err:  # the Hugging Face hub's errors (offline, not cached) are OSErrors
        raise ConfigError(
            f"could not fetch timm weights {name!r} ({err}); without internet {_timm_hint(name)}"
        ) from err


def _timm_hint(name: str) -> str:
    """Where the file of timm's published weights for ``name`` comes from."""
    cfg = timm.models.get_pretrained_cfg(name)
    if cfg is None:
        return "pass the path of a local weights file"
    source = f"https://huggingface.co/{cfg.hf_hub_id}" if cfg.hf_hub_id else cfg.url
    return (
        f"download timm's {cfg.architecture}.{cfg.tag} weights (model.safetensors) from {source} "
        f"and pass its path as the weights"
    )


def _check_indices(indices: Sequence[int], depth: int) -> tuple[int, ...]:
    indices = tuple(int(i) for i in indices)
    increasing = list(indices) == sorted(set(indices))
    if not indices or not increasing or indices[0] < 0 or indices[-1] >= depth:
        raise ConfigError(
            f"DINO indices {indices} must be increasing block indices in 0..{depth - 1}"
        )
    return indices


TEXT_TRAINABLE = ("none", "authors", "all")


class TextTower(nn.Module):
    """CLIP's text encoder, frozen, with an exact truncated-context path and learnable words.

    CLIP's text transformer is causal and pools at the end-of-text (EOT) token, so positions
    after the last EOT of a batch can never change its features: every encode runs the context
    truncated to (last EOT + 1) tokens, e.g. 8 of 77 for "This patch appears to be close".

    The tower is built frozen (``requires_grad=False`` on every parameter; ``set_trainable``
    opens parts of it) and stays in eval mode when a parent module calls ``.train()`` (CLIP's
    text transformer has no dropout). Gradients still flow through it to the ``learnable`` words
    of ``encode_with_tokens``. Modules are shared with the CLIP model they come from (and so are
    frozen there too).

    Attributes:
        width: token embedding width (512 for RN50).
        embed_dim: output feature dimension (1024 for RN50).
        context_length: tokenizer context (77).
        tokenizer: open_clip's BPE tokenizer.
    """

    def __init__(
        self,
        *,
        token_embedding: nn.Embedding,
        positional_embedding: torch.Tensor,
        transformer: open_clip.transformer.Transformer,
        ln_final: nn.Module,
        text_projection: torch.Tensor | nn.Linear | None,
        attn_mask: torch.Tensor,
    ):
        super().__init__()
        self.token_embedding = token_embedding
        self.positional_embedding = positional_embedding
        self.transformer = transformer
        self.ln_final = ln_final
        self.text_projection = text_projection
        self.register_buffer("attn_mask", attn_mask, persistent=False)
        self.width: int = transformer.width
        self.context_length: int = positional_embedding.shape[0]
        if text_projection is None:
            self.embed_dim: int = self.width
        elif isinstance(text_projection, nn.Linear):
            self.embed_dim = text_projection.out_features
        else:
            self.embed_dim = text_projection.shape[1]
        self.tokenizer = open_clip.SimpleTokenizer(context_length=self.context_length)
        self.requires_grad_(False)
        self.train(False)

    @classmethod
    def from_clip(cls, clip_model: open_clip.CLIP) -> TextTower:
        """The text encoder of an open_clip CLIP (causal, EOT-pooled; shares its modules)."""
        if getattr(clip_model, "text_pool_type", None) != "argmax" or clip_model.attn_mask is None:
            raise ConfigError(
                "TextTower needs a CLIP with open_clip's native causal text tower pooled at the "
                "EOT token (text_pool_type 'argmax'), such as RN50"
            )
        return cls(
            token_embedding=clip_model.token_embedding,
            positional_embedding=clip_model.positional_embedding,
            transformer=clip_model.transformer,
            ln_final=clip_model.ln_final,
            text_projection=clip_model.text_projection,
            attn_mask=clip_model.attn_mask,
        )

    def set_trainable(self, mode: str) -> None:
        """Which parts train: "none" (the paper: frozen; gradients still reach learnable words),
        "authors" (their stage 2: the token and positional embeddings, the final LayerNorm and
        the projection; the transformer blocks stay frozen) or "all" (their ManyDepth)."""
        if mode not in TEXT_TRAINABLE:
            raise ConfigError(f"text_trainable={mode!r}: choose one of {TEXT_TRAINABLE}")
        self.requires_grad_(mode == "all")
        if mode != "authors":
            return
        modules = [self.token_embedding, self.ln_final]
        if isinstance(self.text_projection, nn.Module):
            modules.append(self.text_projection)
        for module in modules:
            module.requires_grad_(True)
        for parameter in (self.positional_embedding, self.text_projection):
            if isinstance(parameter, nn.Parameter):
                parameter.requires_grad_(True)

    def train(self, mode: bool = True) -> TextTower:
        """Stay in eval mode whatever ``mode`` is: the tower is frozen."""
        return super().train(False)

    def tokenize(self, prompts: Sequence[str]) -> torch.Tensor:
        """Prompts -> token ids (N, context_length), EOT-terminated, zero-padded, on CPU."""
        return self.tokenizer(list(prompts))

    def encode_tokens(self, tokens: torch.Tensor) -> torch.Tensor:
        """Token ids (N, context_length) -> unnormalised features (N, embed_dim).

        Equals open_clip's ``encode_text`` (pooling at the largest token id, the EOT).
        """
        tokens = tokens.to(self.token_embedding.weight.device)
        eot = tokens.argmax(dim=-1)
        length = int(eot.max()) + 1
        return self._encode_embeddings(self.token_embedding(tokens[:, :length]), eot)

    def encode_prompts(self, prompts: Sequence[str]) -> torch.Tensor:
        """Prompts -> unnormalised features (N, embed_dim)."""
        return self.encode_tokens(self.tokenize(prompts))

    def prompt_template(
        self, template: str, placeholder: str = "X"
    ) -> tuple[torch.Tensor, int, int]:
        """Tokenise a template once for ``encode_with_tokens``.

        Args:
            template: a prompt with one placeholder word, e.g. "This patch appears to be X.".
            placeholder: the word standing for the learnable token; it must be one token that
                occurs exactly once in the template.

        Returns:
            token_ids (L,) truncated after the EOT, the placeholder's position, the EOT position
            (L - 1).
        """
        token_ids = self.tokenize([template])[0]
        eot = int(token_ids.argmax())
        token_ids = token_ids[: eot + 1]
        word = self.tokenizer.encode(placeholder)
        if len(word) != 1:
            raise ConfigError(f"placeholder {placeholder!r} is {len(word)} tokens, not one")
        positions = (token_ids == word[0]).nonzero().flatten().tolist()
        if len(positions) != 1:
            raise ConfigError(
                f"template {template!r} must contain the placeholder {placeholder!r} exactly once "
                f"as a word (found {len(positions)})"
            )
        return token_ids, positions[0], eot

    def encode_with_tokens(
        self, token_ids: torch.Tensor, placeholder_index: int, learnable: torch.Tensor
    ) -> torch.Tensor:
        """Encode one template with each learnable word embedding at the placeholder.

        Args:
            token_ids: (L,) template tokens ending at the EOT, from ``prompt_template``.
            placeholder_index: position of the placeholder in ``token_ids``.
            learnable: (N, width) word embeddings; gradients flow back to them.

        Returns:
            Unnormalised features (N, embed_dim).
        """
        words = self.token_embedding(token_ids.to(self.token_embedding.weight.device))
        n = learnable.shape[0]
        x = torch.cat(
            [
                words[:placeholder_index].expand(n, -1, -1),
                learnable.to(words.dtype).unsqueeze(1),
                words[placeholder_index + 1 :].expand(n, -1, -1),
            ],
            dim=1,
        )
        eot = torch.full((n,), x.shape[1] - 1, device=x.device)
        return self._encode_embeddings(x, eot)

    def _encode_embeddings(self, x: torch.Tensor, eot: torch.Tensor) -> torch.Tensor:
        """Word embeddings (N, L, width) -> features (N, embed_dim) pooled at ``eot`` (N,)."""
        cast_dtype = self.transformer.get_cast_dtype()
        length = x.shape[1]
        x = x.to(cast_dtype) + self.positional_embedding[:length].to(cast_dtype)
        x = self.transformer(x, attn_mask=self.attn_mask[:length, :length])
        x = self.ln_final(x)
        return self._project(x[torch.arange(x.shape[0], device=x.device), eot])

    def _project(self, x: torch.Tensor) -> torch.Tensor:
        # open_clip's projection is a matrix, a Linear (with proj_bias) or absent
        if self.text_projection is None:
            return x
        if isinstance(self.text_projection, nn.Linear):
            return self.text_projection(x)
        return x @ self.text_projection
