"""Hybrid-depth stage 1, coarse depth sensing: lane patches ranked against depth prompts.

The visual towers and the fusion of a Hybrid-depth net learn ordinal depth: a patch's fused
feature (sampled at a lane point on each of the 4 levels, combined across levels) must be most
similar to the rank prompt of its own position along the lane ("This patch appears to be very
distant" for the top patch, ..., "... very close" for the bottom one). The model shares its
modules with the stage-2 net it is built from, so what it learns is exactly what stage 2 loads.

Switches (paper first): ``prompt_order`` "paper" (patch 0, the farthest, <-> "very distant") or
"reversed" (the authors' code); ``freeze_dino`` False (paper: DINO trains) or True (authors);
``patch_feature`` "paper" (bilinear samples, unit per level, averaged) or "authors" (one cell per
level, the levels concatenated and every k-th channel kept, down to the text dimension).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from hybriddepth.constants import RANK_WORDS
from hybriddepth.errors import ConfigError, check_choice
from hybriddepth.models.hybrid import HybridDepthNet, HybridEncoder
from hybriddepth.models.towers import TextTower

# No full stop, as the paper writes it and the authors' "paper-v1" template builds it.
PROMPT_TEMPLATE = "This patch appears to be {}"
PROMPT_ORDERS = ("paper", "reversed")
PATCH_FEATURES = ("paper", "authors")
_AUTHORS_NORM_EPS = 1e-6  # their patch features are divided by (norm + 1e-6)


def rank_prompts(words: Sequence[str] = RANK_WORDS, order: str = "paper") -> list[str]:
    """The N rank prompts, prompt i meant for patch i (patch 0 the farthest).

    ``order="reversed"`` pairs patch 0 with the last word ("very close"), as the authors' code.
    """
    check_choice("prompt_order", order, PROMPT_ORDERS)
    if len(words) < 2:
        raise ConfigError(f"rank_words {list(words)}: at least 2 rank words are needed")
    words = list(words) if order == "paper" else list(reversed(words))
    return [PROMPT_TEMPLATE.format(word) for word in words]


def sample_patch_features(
    levels: Sequence[Tensor], points: Tensor, lane_image: Tensor, image_size: tuple[int, int]
) -> Tensor:
    """Fused features at lane points: bilinear on each level, L2-normalised, averaged over the
    levels and L2-normalised again.

    Args:
        levels: feature maps (B, D, h_k, w_k), each covering the whole input image.
        points: (L, N, 2) (x, y) in input pixels (pixel centres at integers).
        lane_image: (L,) index into the batch of each lane's image.
        image_size: the input (height, width).

    Returns:
        (L, N, D) unit-norm patch features.
    """
    height, width = image_size
    lanes, n = points.shape[:2]
    scale = points.new_tensor([2.0 / width, 2.0 / height])
    grid = (points + 0.5) * scale - 1  # align_corners=False coordinates in [-1, 1]
    combined = 0
    for level in levels:
        feats = level.new_zeros(lanes, n, level.shape[1])
        for b in lane_image.unique().tolist():
            mine = lane_image == b
            sampled = F.grid_sample(
                level[b : b + 1],
                grid[mine].reshape(1, -1, 1, 2).to(level.dtype),
                mode="bilinear",
                align_corners=False,
            )  # (1, D, L_b * N, 1)
            feats[mine] = sampled[0, :, :, 0].T.reshape(-1, n, level.shape[1])
        combined = combined + F.normalize(feats, dim=-1)
    return F.normalize(combined, dim=-1)


def sample_patch_features_authors(
    levels: Sequence[Tensor],
    points: Tensor,
    lane_image: Tensor,
    image_size: tuple[int, int],
    dim: int,
) -> Tensor:
    """The authors' patch features: on each level the one cell holding the point (``int(p /
    stride)``, clamped to the grid), the levels' features concatenated (4 x C channels), every
    k-th channel kept by a nearest resize to ``dim`` channels (k = 4 for 4 levels of C = dim), and
    the result divided by its norm + 1e-6.

    Args:
        levels: feature maps (B, C_k, h_k, w_k), each covering the whole input image.
        points: (L, N, 2) (x, y) in input pixels; the authors' coordinates are the labels' times
            the resize ratio (``point_scaling="authors"`` in the dataset).
        lane_image: (L,) index into the batch of each lane's image.
        image_size: the input (height, width).
        dim: the text embedding dimension D.

    Returns:
        (L, N, D) patch features of norm just below 1.
    """
    height, width = image_size
    per_level = []
    for level in levels:
        grid_h, grid_w = level.shape[-2:]
        cols = (points[..., 0].double() / (width / grid_w)).long().clamp(0, grid_w - 1)
        rows = (points[..., 1].double() / (height / grid_h)).long().clamp(0, grid_h - 1)
        cells = level[lane_image[:, None], :, rows, cols]  # (L, N, C_k)
        per_level.append(cells)
    feats = torch.cat(per_level, dim=-1)
    lanes, n, channels = feats.shape
    feats = F.interpolate(feats.reshape(1, lanes * n, channels), size=dim, mode="nearest")
    feats = feats.reshape(lanes, n, dim)
    return feats / (feats.norm(dim=-1, keepdim=True) + _AUTHORS_NORM_EPS)


class CoarseDepthSensing(nn.Module):
    """A Hybrid-depth encoder and its frozen text tower, for lane-patch ranking.

    ``forward(images, points, lane_image)`` gives the (L, N, D) patch features;
    ``text_features()`` the (N, D) rank prompt features (both unit-norm).
    """

    def __init__(
        self,
        encoder: HybridEncoder,
        text: TextTower,
        rank_words: Sequence[str] = RANK_WORDS,
        prompt_order: str = "paper",
        freeze_dino: bool = False,
        patch_feature: str = "paper",
    ):
        super().__init__()
        check_choice("model.patch_feature", patch_feature, PATCH_FEATURES)
        self.encoder, self.text, self.patch_feature = encoder, text, patch_feature
        self.prompts = rank_prompts(rank_words, prompt_order)
        self.register_buffer("prompt_tokens", text.tokenize(self.prompts), persistent=False)
        if freeze_dino:
            if encoder.dino is None:
                raise ConfigError("freeze_dino=true, but the net has no DINO tower (use_dino)")
            encoder.dino.set_trainable("none")

    @classmethod
    def from_depth_net(cls, net: nn.Module, **kwargs) -> CoarseDepthSensing:
        """Shares the encoder and text tower of a Hybrid-depth net (registry name hybrid_*)."""
        if not isinstance(net, HybridDepthNet):
            raise ConfigError(
                f"the coarse stage trains a Hybrid-depth net's towers; {type(net).__name__} has "
                "none (model.depth_net must be hybrid_rn50_vitb14, hybrid_tiny, ...)"
            )
        return cls(net.encoder, net.prompts.text, **kwargs)

    @property
    def num_patches(self) -> int:
        return len(self.prompts)

    def text_features(self) -> Tensor:
        """(N, D) unit-norm features of the rank prompts (the text tower is frozen)."""
        with torch.no_grad():
            return F.normalize(self.text.encode_tokens(self.prompt_tokens), dim=-1)

    def forward(self, images: Tensor, points: Tensor, lane_image: Tensor) -> Tensor:
        levels, size = self.encoder(images), images.shape[-2:]
        if self.patch_feature == "authors":
            dim = self.text.embed_dim
            return sample_patch_features_authors(levels, points, lane_image, size, dim)
        return sample_patch_features(levels, points, lane_image, size)


READOUTS = ("similarity", "prompt")


def predicted_farness(
    patch_feats: Tensor, text_feats: Tensor, logit_scale: float, readout: str = "similarity"
) -> Tensor:
    """(L, N) how far each patch looks (larger = farther), read from its prompt similarities.

    ``"similarity"``: minus the mean cosine to the rank prompts. L_c asks each prompt to be more
    similar to its own patch than to every farther one, so what it trains, summed over the
    prompts, is that nearer patches are more similar to the prompts. ``"prompt"``: minus the
    expected prompt index under the softmax over the prompts (prompt i is meant for the i-th
    farthest patch), which needs each patch to match its own prompt best: L_c allows that but
    does not enforce it (a loss constraining each prompt's column of the similarity matrix
    leaves the rows free).
    """
    similarity = patch_feats @ text_feats.T
    if readout == "similarity":
        return -similarity.mean(dim=-1)
    check_choice("readout", readout, READOUTS)
    probs = (logit_scale * similarity).softmax(dim=-1)
    ranks = torch.arange(probs.shape[-1], device=probs.device, dtype=probs.dtype)
    return -(probs * ranks).sum(dim=-1)
