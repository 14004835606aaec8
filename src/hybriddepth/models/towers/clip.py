"""CLIP RN50: the image tower (``ClipVisualTower``) and the frozen text encoder (``TextTower``),
built by ``create_clip`` from open_clip."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path

import open_clip
import torch
import torch.nn.functional as F
from open_clip.modified_resnet import ModifiedResNet
from open_clip.transformer import Attention, ResidualAttentionBlock
from torch import nn

from hybriddepth.errors import ConfigError, check_choice
from hybriddepth.models.towers import world
from hybriddepth.models.towers.normalisation import InputNormalisation
from hybriddepth.models.weights import (
    WeightsPath,
    is_weights_path,
    load_weights_file,
)

RN50_URL = (
    "https://openaipublic.azureedge.net/clip/models/"
    "afeb0e10f9e5a86da6080e35cf09123aca3b358a0c3e3b6c78a7b63bc04b6762/RN50.pt"
)
_CLIP_WEIGHTS_HINT = (
    f"for the paper's weights (OpenAI's CLIP RN50, open_clip tag 'openai') download OpenAI's "
    f"RN50.pt ({RN50_URL}) or open_clip_model.safetensors from "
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
        weights: None (random), an open_clip tag such as ``"openai"``, ``"world"`` (the
            world-pretrained tiny CLIP shipped with the package), or a local file path. A file
            is loaded into whichever architecture is built, ``tiny`` included.
        tiny: build a tiny CLIP of the same kind for tests: a ModifiedResNet with one block per
            stage (32/64/128/256 channels), 64-pixel images, a 2-layer 32-wide text transformer
            with CLIP's 49408-token vocabulary and 77-token context, 64-d embeddings.
        quick_gelu: force QuickGELU in the text transformer, as every published RN50 CLIP
            (OpenAI's included) was trained with it; False keeps the architecture's own
            activation (GELU for "RN50"). The key layout is the same either way.

    Returns:
        The CLIP model (``.visual`` is a ModifiedResNet for RN50-style architectures).
    """
    hint = world.refusal_hint("clip") if weights == world.WORLD else _CLIP_WEIGHTS_HINT
    weights = world.resolve(weights, "clip")
    published = weights is not None and not is_weights_path(weights)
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
        load_weights_file(model, Path(weights), hint, _from_openai_layout)
    return model


_OPENAI_METADATA = ("input_resolution", "context_length", "vocab_size")


def _from_openai_layout(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """OpenAI's released CLIP (``RN50.pt``, a TorchScript archive, half precision) has open_clip's
    key layout plus three sizes and the constant causal attention masks (which open_clip rebuilds,
    as its own OpenAI loader drops them); an open_clip file passes unchanged. The tensors are cast
    to float32 by the load."""
    return {
        k: v for k, v in state.items() if k not in _OPENAI_METADATA and not k.endswith("attn_mask")
    }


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


class ClipVisualTower(InputNormalisation, nn.Module):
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
        self.tokenizer = _tokenizer(self.context_length)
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
        check_choice("text_trainable", mode, TEXT_TRAINABLE)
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
        prefix = words[:placeholder_index]
        rest = torch.cat(
            [
                learnable.to(words.dtype).unsqueeze(1),
                words[placeholder_index + 1 :].expand(n, -1, -1),
            ],
            dim=1,
        )
        if _shares_prefixes(self.transformer):
            return self._encode_after_prefix(prefix, rest)
        x = torch.cat([prefix.expand(n, -1, -1), rest], dim=1)
        eot = torch.full((n,), x.shape[1] - 1, device=x.device)
        return self._encode_embeddings(x, eot)

    def _encode_after_prefix(self, prefix: torch.Tensor, rest: torch.Tensor) -> torch.Tensor:
        """Prompts that all start with ``prefix`` (P, width), each going on with its ``rest``
        (N, S, width), ending at the EOT -> features (N, embed_dim).

        Under the causal mask a token's states depend only on the tokens before it, so the
        prefix's states at every layer are the same in all N prompts: they are computed once,
        and only the N x S later tokens go through the layers, attending to the prefix's keys
        and values. The features are ``_encode_embeddings``'s of the whole prompts to float
        rounding, for S / (P + S) of the work (2 of 8 tokens for the paper's template).
        """
        cast_dtype = self.transformer.get_cast_dtype()
        p, length = prefix.shape[0], prefix.shape[0] + rest.shape[1]
        position = self.positional_embedding[:length].to(cast_dtype)
        head = (prefix.to(cast_dtype) + position[:p]).unsqueeze(0)  # (1, P, width)
        tail = rest.to(cast_dtype) + position[p:]  # (N, S, width)
        mask = self.attn_mask[:length, :length]
        for block in self.transformer.resblocks:
            head, tail = _block_after_prefix(block, head, tail, mask)
        return self._project(self.ln_final(tail[:, -1]))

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


@functools.cache
def _tokenizer(context_length: int) -> open_clip.SimpleTokenizer:
    """open_clip's BPE tokenizer, read once per context length: reading its vocabulary takes
    about 0.1 s, two thirds of a tiny hybrid net's construction. It only memoises encodings."""
    return open_clip.SimpleTokenizer(context_length=context_length)


def _shares_prefixes(transformer: nn.Module) -> bool:
    """Whether ``_block_after_prefix`` computes what ``transformer``'s blocks do: open_clip's
    plain pre-norm blocks with fused-projection attention and nothing else in them, in eval
    mode (other towers, or a shared transformer put in training, take the whole prompts
    through the transformer)."""
    blocks = getattr(transformer, "resblocks", None)
    if blocks is None or getattr(transformer, "grad_checkpointing", False):
        return False
    for block in blocks:
        attn = getattr(block, "attn", None)
        if not (
            type(block) is ResidualAttentionBlock
            and type(attn) is Attention
            and not block.training
            and not hasattr(block, "ln_1_kv")
            and attn.in_proj_weight is not None
            and attn.logit_scale is None
            and attn.head_scale is None
            and all(isinstance(m, nn.Identity) for m in (attn.ln_q, attn.ln_k, attn.ln_inner))
        ):
            return False
    return True


def _block_after_prefix(
    block: nn.Module, head: torch.Tensor, tail: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """One open_clip ``ResidualAttentionBlock`` on a shared prefix ``head`` (1, P, C) and the
    N sequences' later tokens ``tail`` (N, S, C); ``mask`` is the causal (P+S, P+S) one."""
    attn = block.attn
    p, n = head.shape[1], tail.shape[0]

    def split(x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        q, k, v = F.linear(block.ln_1(x), attn.in_proj_weight, attn.in_proj_bias).chunk(3, -1)
        return tuple(
            t.unflatten(-1, (attn.num_heads, attn.head_dim)).transpose(1, 2) for t in (q, k, v)
        )

    def attend(q, k, v, rows: slice) -> torch.Tensor:
        m = mask[rows, : k.shape[2]]
        m = m if m.dtype == torch.bool else m.to(q.dtype)  # as open_clip's block passes it
        x = F.scaled_dot_product_attention(q, k, v, attn_mask=m, scale=attn.scale)
        return block.ls_1(attn.out_proj(x.transpose(1, 2).flatten(2)))

    q_head, k_head, v_head = split(head)
    q_tail, k_tail, v_tail = split(tail)
    keys = torch.cat([k_head.expand(n, -1, -1, -1), k_tail], dim=2)
    values = torch.cat([v_head.expand(n, -1, -1, -1), v_tail], dim=2)
    head = head + attend(q_head, k_head, v_head, slice(0, p))
    tail = tail + attend(q_tail, keys, values, slice(p, None))
    head = head + block.ls_2(block.mlp(block.ln_2(head)))
    tail = tail + block.ls_2(block.mlp(block.ln_2(tail)))
    return head, tail
