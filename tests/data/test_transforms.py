"""The colour jitter's hue step: torchvision's tensor ``adjust_hue`` to the bit, over the classes
of pixel where its branches part (grey, ties for the largest channel, each hue sector, the
wrap-around), of factor, of layout and of batch shape."""

from __future__ import annotations

import colorsys
import itertools

import pytest
import torch
import torchvision.transforms.functional as TF

from hybriddepth.data.transforms import ColorAugmentation, adjust_hue


def _pixels() -> torch.Tensor:
    """(3, 1, N) pixels in [0, 1]: every colour of a 0..1 grid in eighths (greys, black, white,
    primaries, ties between two channels for the largest, every hue sector), then random ones."""
    grid = torch.tensor(list(itertools.product(torch.linspace(0, 1, 9).tolist(), repeat=3)))
    random = torch.rand(4096, 3, generator=torch.Generator().manual_seed(0))
    return torch.cat([grid, random]).T.reshape(3, 1, -1).contiguous()


FACTORS = [-0.5, -0.1, -1e-7, 0.0, 1e-7, 0.04, 1 / 6, 0.1, 0.5]


@pytest.mark.parametrize("factor", FACTORS)
def test_the_hue_equals_torchvision_s_bit_for_bit(factor: float) -> None:
    pixels = _pixels()
    expected = TF.adjust_hue(pixels, factor)
    assert torch.equal(adjust_hue(pixels, factor), expected)


def test_the_cases_the_pixels_cover_are_there() -> None:
    """The pixels hold what the branches test: greys, each channel largest alone, two-way ties,
    every hue sector (by the standard library's HSV)."""
    r, g, b = _pixels().reshape(3, -1)
    assert ((r == g) & (g == b)).any()
    for top, *rest in ((r, g, b), (g, r, b), (b, r, g)):
        assert ((top > rest[0]) & (top > rest[1])).any()
    for x, y, z in ((r, g, b), (g, b, r), (r, b, g)):
        assert ((x == y) & (x > z)).any()
    sectors = {int(colorsys.rgb_to_hsv(*pixel)[0] * 6) for pixel in zip(*(r, g, b), strict=True)}
    assert sectors == set(range(6))


@pytest.mark.parametrize(
    "shape", [(3, 5, 7), (2, 3, 5, 7), (4, 2, 3, 5, 7)], ids=["image", "frames", "batch"]
)
@pytest.mark.parametrize("layout", ["contiguous", "channels_last", "sliced"])
def test_every_shape_and_memory_layout_gives_torchvision_s_result(shape, layout) -> None:
    images = torch.rand(shape, generator=torch.Generator().manual_seed(1))
    if layout == "channels_last":
        images = images.movedim(-3, -1).contiguous().movedim(-1, -3)
    elif layout == "sliced":
        images = torch.rand(
            (*shape[:-1], 2 * shape[-1]), generator=torch.Generator().manual_seed(4)
        )
        images = images[..., ::2]
    assert not images.is_contiguous() or layout == "contiguous"
    found = adjust_hue(images, 0.07)
    assert found.shape == images.shape
    assert torch.equal(found, TF.adjust_hue(images, 0.07))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float16, torch.bfloat16])
def test_other_float_dtypes_are_computed_in_float32_and_returned_as_they_came(dtype) -> None:
    """As torchvision: to float32, adjusted, back to the images' dtype."""
    images = torch.rand(3, 6, 6, generator=torch.Generator().manual_seed(2)).to(dtype)
    found = adjust_hue(images, -0.03)
    assert found.dtype == dtype
    assert torch.equal(found, TF.adjust_hue(images, -0.03))


@pytest.mark.parametrize("dtype", [torch.uint8, torch.int64, torch.bool])
def test_integer_images_are_refused(dtype) -> None:
    with pytest.raises(TypeError, match="floating-point images"):
        adjust_hue(torch.ones(3, 2, 2, dtype=dtype), 0.1)


@pytest.mark.parametrize("factor", [-0.51, 0.5000001, float("nan"), float("inf")])
def test_a_factor_outside_half_a_turn_is_refused(factor: float) -> None:
    with pytest.raises(ValueError, match="hue_factor"):
        adjust_hue(torch.rand(3, 2, 2), factor)


def test_the_jitter_is_torchvision_s_chain_in_its_drawn_order() -> None:
    images = torch.rand(2, 3, 8, 12, generator=torch.Generator().manual_seed(3))
    for seed in range(6):
        jitter = ColorAugmentation.sample(seed=seed)
        expected = images
        ops = (TF.adjust_brightness, TF.adjust_contrast, TF.adjust_saturation, TF.adjust_hue)
        for op in jitter.order:
            expected = ops[op](expected, jitter.factors[op])
        assert torch.equal(jitter(images), expected)
        assert jitter(images).is_contiguous()
