"""Photometric augmentation shared by the datasets: Monodepth2's colour jitter."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torchvision.transforms.functional as TF
from torchvision.transforms import ColorJitter

JITTER_RANGE = (0.8, 1.2)  # brightness, contrast and saturation factors
HUE_RANGE = (-0.1, 0.1)


@dataclass(frozen=True)
class ColorAugmentation:
    """One draw of the colour jitter, applied identically to every image it is called on."""

    order: tuple[int, ...]
    factors: tuple[float, float, float, float]  # brightness, contrast, saturation, hue

    @classmethod
    def sample(cls, seed: int | None = None) -> ColorAugmentation:
        """A random draw from torch's RNG (which a DataLoader seeds per worker, so runs repeat);
        with ``seed``, a draw fixed by it that leaves the global RNG untouched."""
        if seed is not None:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                return cls.sample()
        order, *factors = ColorJitter.get_params(
            JITTER_RANGE, JITTER_RANGE, JITTER_RANGE, HUE_RANGE
        )
        return cls(tuple(order.tolist()), tuple(factors))

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        """Jitters (..., 3, H, W) float images in [0, 1]; the result is contiguous (the hue
        adjustment leaves it channels-last, as the un-jittered frames are not)."""
        adjust = (TF.adjust_brightness, TF.adjust_contrast, TF.adjust_saturation, TF.adjust_hue)
        for op in self.order:
            images = adjust[op](images, self.factors[op])
        return images.contiguous()
