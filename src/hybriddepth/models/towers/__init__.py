"""The feature towers of Hybrid-depth: CLIP RN50 (image, and a frozen text encoder; ``clip``) and
DINOv2 (``dino``); weight files are read by ``hybriddepth.models.weights``.

Image towers take [0, 1] RGB images (B, 3, H, W), apply their own normalisation and return four
NCHW feature maps. Weights are chosen the same way everywhere: ``None`` builds a randomly
initialised network; a tag (``"openai"``, ``"lvd142m"``) asks open_clip / timm for published
weights, which needs internet or a filled Hugging Face cache (set ``HF_HUB_OFFLINE=1`` on machines
without internet so that this fails at once instead of retrying); a path loads a local
``.safetensors`` file or a ``.pt``/``.pth``/``.bin`` state dict, read without unpickling code,
after checking that every key and shape fits.
"""

from hybriddepth.models.towers.clip import TEXT_TRAINABLE, ClipVisualTower, TextTower, create_clip
from hybriddepth.models.towers.dino import DINO_TRAINABLE, DinoTower
from hybriddepth.models.towers.normalisation import NORMALISATIONS

__all__ = [
    "DINO_TRAINABLE",
    "NORMALISATIONS",
    "TEXT_TRAINABLE",
    "ClipVisualTower",
    "DinoTower",
    "TextTower",
    "create_clip",
]
