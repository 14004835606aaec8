"""Photometric augmentation shared by the datasets: Monodepth2's colour jitter.

The hue step is ours: torchvision's tensor ``adjust_hue`` to the bit (the same HSV arithmetic),
about 3x faster on CPU (2.8-2.9x for a sample's whole jitter, ``bench/data_loading.py``). Its
HSV -> RGB picks each channel from (v, q, p, t) by the hue's sector with a gather, where
torchvision sums the six sectors' candidates times a one-hot mask, and its RGB -> HSV selects
the hue's branch where torchvision adds the three branches masked. It is most of the jitter's
cost, paid per scale of every augmented sample in the data loader.
"""

from __future__ import annotations

import functools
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
        """Jitters (..., 3, H, W) float images in [0, 1]; the result is contiguous, as the
        un-jittered frames are (whatever layout the input had)."""
        adjust = (TF.adjust_brightness, TF.adjust_contrast, TF.adjust_saturation, adjust_hue)
        for op in self.order:
            images = adjust[op](images, self.factors[op])
        return images.contiguous()


# per RGB channel, its value in each of the six hue sectors, as an index into (v, q, p, t)
_SECTOR_CHANNELS = ((0, 1, 2, 2, 3, 0), (3, 0, 0, 1, 2, 2), (2, 2, 3, 0, 0, 1))


@functools.cache
def _sector_table(device: torch.device) -> torch.Tensor:
    return torch.tensor(_SECTOR_CHANNELS, device=device)  # one copy per device, not per call


def adjust_hue(images: torch.Tensor, hue_factor: float) -> torch.Tensor:
    """``torchvision.transforms.functional.adjust_hue`` of (..., 3, H, W) floating-point images
    in [0, 1] (see the module): the hue rotated by ``hue_factor`` turns, in [-0.5, 0.5].
    Computed in float32 and returned in the images' dtype, as torchvision does."""
    if not -0.5 <= hue_factor <= 0.5:
        raise ValueError(f"hue_factor {hue_factor} is not in [-0.5, 0.5]")
    if not images.is_floating_point():
        raise TypeError(f"adjust_hue takes floating-point images in [0, 1], not {images.dtype}")
    h, s, v = _rgb_to_hsv(images.to(torch.float32))
    return _hsv_to_rgb((h + hue_factor) % 1.0, s, v).to(images.dtype)


def _rgb_to_hsv(images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    r, g, b = images.unbind(dim=-3)
    maxc, minc = images.amax(dim=-3), images.amin(dim=-3)
    grey = maxc == minc  # hue and saturation 0; the divisors below are then replaced by 1
    chroma = maxc - minc
    s = chroma / torch.where(grey, 1.0, maxc)
    divisor = torch.where(grey, 1.0, chroma)
    rc, gc, bc = ((maxc - c) / divisor for c in (r, g, b))
    h = torch.where(maxc == r, bc - gc, torch.where(maxc == g, 2.0 + rc - bc, 4.0 + gc - rc))
    return torch.fmod(h / 6.0 + 1.0, 1.0), s, maxc


def _hsv_to_rgb(h: torch.Tensor, s: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    sector = torch.floor(h * 6.0)
    f = h * 6.0 - sector
    p = torch.clamp(v * (1.0 - s), 0.0, 1.0)
    q = torch.clamp(v * (1.0 - s * f), 0.0, 1.0)
    t = torch.clamp(v * (1.0 - s * (1.0 - f)), 0.0, 1.0)
    index = _sector_table(h.device)[:, sector.to(torch.int64) % 6].movedim(0, -3)  # (..., 3, H, W)
    return torch.gather(torch.stack((v, q, p, t), dim=-3), -3, index)
