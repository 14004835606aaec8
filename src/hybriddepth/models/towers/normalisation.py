"""What the towers subtract from and divide their [0, 1] input by."""

from __future__ import annotations

import torch
from open_clip.constants import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    OPENAI_DATASET_MEAN,
    OPENAI_DATASET_STD,
)

from hybriddepth.errors import check_choice

# pretraining), ImageNet's (DINOv2's pretraining; the authors' stage 1 gives them to CLIP too), or
# nothing (the authors' stage 2 feeds the towers raw [0, 1] images).
NORMALISATIONS = {
    "clip": (OPENAI_DATASET_MEAN, OPENAI_DATASET_STD),
    "imagenet": (IMAGENET_MEAN, IMAGENET_STD),
    "none": ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0)),
}


class InputNormalisation:
    """Towers normalise [0, 1] inputs with ``mean`` / ``std`` buffers of their own (not saved:
    they follow the tower's ``normalisation`` option)."""

    def _register_normalisation(self, mode: str, option: str) -> None:
        check_choice(option, mode, sorted(NORMALISATIONS))
        mean, std = NORMALISATIONS[mode]
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)
