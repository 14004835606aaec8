"""The pictures: robust colour ranges, black where nothing is known, colour bars in the panels."""

from __future__ import annotations

import numpy as np
import pytest

from hybriddepth.viz import colorize_depth, colorize_disparity, predictions_figure, robust_range


def test_the_range_is_the_5th_to_95th_percentile_of_the_finite_values() -> None:
    values = np.concatenate([np.arange(101.0), [1e9, -1e9, np.nan, np.inf]])
    lo, hi = robust_range(values)
    expected = np.percentile(np.concatenate([np.arange(101.0), [1e9, -1e9]]), [5, 95])
    assert (lo, hi) == pytest.approx(tuple(expected))
    assert robust_range(np.array([np.nan, np.inf])) == (0.0, 1.0)
    lo, hi = robust_range(np.full(5, 2.0))
    assert lo == 2.0 and hi > lo  # a flat map still has a range to divide by


@pytest.mark.parametrize("speck", [50.0, 0.0], ids=["bright", "dark"])
def test_a_few_extreme_pixels_do_not_wash_out_the_disparity(speck: float) -> None:
    disp = np.tile(np.linspace(0.5, 0.6, 64), (32, 1))
    spoiled = disp.copy()
    spoiled[0, :3] = speck  # three specks far outside the rest
    colours = colorize_disparity(spoiled).astype(float)
    reference = colorize_disparity(disp).astype(float)
    # the gradient keeps its spread of colours, and the same colours as without the specks
    assert colours[1:].std() > 0.9 * reference[1:].std()
    assert np.abs(colours[1:] - reference[1:]).mean() < 8


def test_pixels_with_no_value_are_black() -> None:
    disp = np.tile(np.linspace(0.01, 0.1, 16), (8, 1))
    disp[2, 3], disp[4, 5] = np.nan, np.inf
    colours = colorize_disparity(disp)
    assert colours[2, 3].tolist() == [0, 0, 0] and colours[4, 5].tolist() == [0, 0, 0]
    depth = np.tile(np.linspace(2, 60, 16), (8, 1))
    depth[1, 1], depth[2, 2] = 0.0, np.nan
    colours = colorize_depth(depth)
    assert colours[1, 1].tolist() == [0, 0, 0] and colours[2, 2].tolist() == [0, 0, 0]
    assert colours[0, 0].sum() > colours[0, -1].sum()  # near is bright


def test_the_demo_panels_carry_colour_bars_in_their_units() -> None:
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (24, 64, 3), dtype=np.uint8) for _ in range(2)]
    depths = [np.tile(np.linspace(3, 60, 64), (24, 1)) for _ in range(2)]
    disps = {name: [1 / d for d in depths] for name in ("a", "b")}
    fig = predictions_figure(images, disps, depths, ["one", "two"])
    try:
        labels = [ax.get_ylabel() for ax in fig.axes if ax.get_ylabel()]
        # per row: a bar per model in disparity, one in metres for the truth
        assert labels.count("disparity (relative)") == 4 and labels.count("true depth (m)") == 2
        fig.canvas.draw()
        bar = next(ax for ax in fig.axes if ax.get_ylabel() == "true depth (m)")
        ticks = [t.get_text() for t in bar.get_yticklabels() if t.get_text()]
        metres = [float(t) for t in ticks]
        assert metres and all(3 <= m <= 60 for m in metres)
    finally:
        plt.close(fig)
