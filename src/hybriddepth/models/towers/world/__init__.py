"""The world-pretrained towers shipped with the package, and the ``world`` tag that loads them.

``hybrid-depth pretrain-towers {clip,dino,resnet}`` pretrains, on stills of the procedural world,
the towers of the demo's nets: the tiny CLIP of ``hybrid_tiny`` (image and text tower,
contrastive on captions), its tiny DINOv2-style ViT (self-distillation) and Monodepth2's
ResNet-18 (multi-label classes present, as ImageNet labels images). Each result is shipped here
as ``<tower>.safetensors`` (float16) beside its card ``<tower>.json``: the command, seeds, stills,
steps, probe scores and code revision that made it. They are a miniature of CLIP's, DINOv2's and
ImageNet's pretraining on a toy world, not those models: they let the offline demo and tests
compare pretrained towers with random ones.

``clip_weights: world``, ``dino_weights: world`` and ``pretrained: world`` name these files; a net
whose tower has other shapes refuses the tag with both shapes.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from typing import Any

from hybriddepth.constants import TOWERS
from hybriddepth.errors import ConfigError

WORLD = "world"  # the tag
# What each file holds, as the refusal of a net of other shapes says it.
ARCHITECTURES = {
    "clip": "hybrid_tiny's CLIP (a ModifiedResNet of one block per stage, 32-256 channels, and a "
    "2-layer 32-wide text transformer, 64-d embeddings)",
    "dino": "hybrid_tiny's ViT (4 blocks, 32 wide, 2 heads, patches of 14)",
    "resnet": "timm's resnet18 (Monodepth2's ResNet-18 trunk)",
}


def folder() -> Path:
    return Path(str(resources.files(__name__)))


def world_file(tower: str) -> Path:
    """The shipped weights of ``tower`` ("clip", "dino" or "resnet")."""
    if tower not in TOWERS:
        raise ValueError(f"no world-pretrained tower {tower!r}; there are {TOWERS}")
    path = folder() / f"{tower}.safetensors"
    if not path.is_file():
        raise ConfigError(
            f"the world-pretrained {tower} tower ({path}) is missing from this installation; "
            f"rebuild it with `hybrid-depth pretrain-towers {tower} --out runs/towers_{tower}` "
            f"and copy its tower.safetensors and card.json there (`make towers` does both)"
        )
    return path


def world_card(tower: str) -> dict[str, Any]:
    """The card of the shipped ``tower``: how it was made and what its probes scored."""
    return json.loads(world_file(tower).with_suffix(".json").read_text(encoding="utf-8"))


def resolve(weights: Any, tower: str) -> Any:
    """``weights`` with the ``world`` tag replaced by the path of the shipped ``tower`` file."""
    return world_file(tower) if weights == WORLD else weights


def refusal_hint(tower: str) -> str:
    """What a load of the ``world`` tag into a net of other shapes adds to its refusal."""
    return (
        f"the world-pretrained {tower} tower is {ARCHITECTURES[tower]}; this net's {tower} tower "
        f"has other shapes: use the tag with a net built like it, or no weights"
    )
