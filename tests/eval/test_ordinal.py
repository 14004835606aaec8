"""Tests of the stage-1 metrics: ordinal accuracy and Spearman correlation along lanes."""

import math

import numpy as np
import pytest

from hybriddepth.eval.ordinal import OrdinalStats, ordinal_stats, reference_depths

NAN = float("nan")
DEPTHS = [[40.0, 30.0, 20.0, 10.0]]  # one lane, farthest patch first


def test_perfect_order_scores_one():
    stats = ordinal_stats(DEPTHS, DEPTHS)

    assert stats.as_tuple() == (6.0, 6.0, 1.0, 1.0)
    assert stats.metrics() == {"ordinal_accuracy": 1.0, "spearman": pytest.approx(1.0)}


def test_reversed_order_scores_zero_and_minus_one():
    metrics = ordinal_stats([[1.0, 2.0, 3.0, 4.0]], DEPTHS).metrics()

    assert metrics["ordinal_accuracy"] == 0.0
    assert metrics["spearman"] == pytest.approx(-1.0)


def test_one_adjacent_swap():
    # One of the 6 pairs is wrong; rank differences (1, -1, 0, 0): rho = 1 - 6 * 2 / (4 * 15).
    metrics = ordinal_stats([[3.0, 4.0, 2.0, 1.0]], DEPTHS).metrics()

    assert metrics["ordinal_accuracy"] == pytest.approx(5 / 6)
    assert metrics["spearman"] == pytest.approx(0.8)


def test_scores_only_matter_through_their_order():
    metrics = ordinal_stats([[100.0, -3.0, -3.5, -70.0]], DEPTHS).metrics()
    assert metrics == {"ordinal_accuracy": 1.0, "spearman": pytest.approx(1.0)}


def test_pairs_of_equal_true_depth_are_not_counted():
    depths = [[3.0, 3.0, 1.0]]

    either = [ordinal_stats([[1.0, 2.0, 0.0]], depths), ordinal_stats([[2.0, 1.0, 0.0]], depths)]
    one_wrong = ordinal_stats([[0.0, 2.0, 1.0]], depths)  # (0, 2) wrong, (1, 2) right

    for stats in either:
        assert (stats.correct_pairs, stats.pairs) == (2.0, 2.0)
    assert (one_wrong.correct_pairs, one_wrong.pairs) == (1.0, 2.0)
    assert one_wrong.metrics()["ordinal_accuracy"] == 0.5


def test_a_tie_in_the_scores_counts_as_wrong():
    stats = ordinal_stats([[1.0, 1.0, 0.0]], [[3.0, 2.0, 1.0]])

    assert (stats.correct_pairs, stats.pairs) == (2.0, 3.0)


def test_spearman_uses_average_ranks_for_ties():
    # Score ranks (2.5, 2.5, 1, 0) against (3, 2, 1, 0): centred (1, 1, -.5, -1.5) and
    # (1.5, .5, -.5, -1.5); rho = 4.5 / sqrt(4.5 * 5) = sqrt(0.9).
    metrics = ordinal_stats([[2.0, 2.0, 1.0, 0.0]], DEPTHS).metrics()

    assert metrics["spearman"] == pytest.approx(math.sqrt(0.9))
    assert metrics["ordinal_accuracy"] == pytest.approx(5 / 6)


def test_reference_depths_replace_lanes_with_any_nan_by_the_patch_order():
    depths = np.array([[1.0, 2.0, 3.0], [NAN, 5.0, 6.0], [NAN, NAN, NAN]])

    reference = reference_depths(depths)

    np.testing.assert_array_equal(reference, [[1, 2, 3], [2, 1, 0], [2, 1, 0]])


def test_lanes_without_depths_are_measured_against_the_patch_order():
    # The finite depths of the second lane increase, but its NaN makes it use the patch order.
    depths = [[NAN] * 4, [1.0, 5.0, NAN, 10.0]]

    farthest_first = ordinal_stats([[3.0, 2.0, 1.0, 0.0]] * 2, depths).metrics()
    nearest_first = ordinal_stats([[0.0, 1.0, 2.0, 3.0]] * 2, depths).metrics()

    assert farthest_first == {"ordinal_accuracy": 1.0, "spearman": pytest.approx(1.0)}
    assert nearest_first["ordinal_accuracy"] == 0.0
    assert nearest_first["spearman"] == pytest.approx(-1.0)


def test_stats_of_batches_add_up_to_the_stats_of_their_concatenation():
    farness = np.array([[3.0, 4.0, 2.0, 1.0], [1.0, 2.0, 3.0, 4.0], [5.0, 5.0, 0.0, 1.0]])
    depths = np.array([[4.0, 3.0, 2.0, 1.0], [4.0, 3.0, 2.0, 1.0], [NAN, 1.0, 1.0, 1.0]])

    summed = ordinal_stats(farness[:1], depths[:1]) + ordinal_stats(farness[1:], depths[1:])
    whole = ordinal_stats(farness, depths)

    assert isinstance(summed, OrdinalStats)
    assert summed.as_tuple() == pytest.approx(whole.as_tuple())
    first_two = ordinal_stats(farness[:1], depths[:1]) + ordinal_stats(farness[1:2], depths[1:2])
    # 5 + 0 of 12 pairs right; Spearman (0.8 - 1) / 2.
    assert first_two.metrics()["ordinal_accuracy"] == pytest.approx(5 / 12)
    assert first_two.metrics()["spearman"] == pytest.approx(-0.1)


def test_constant_scores_have_no_spearman_and_are_left_out_of_its_average():
    stats = ordinal_stats([[4.0, 3.0, 2.0, 1.0], [0.5, 0.5, 0.5, 0.5]], DEPTHS * 2)

    assert stats.spearman_lanes == 1.0
    metrics = stats.metrics()
    assert metrics["spearman"] == pytest.approx(1.0)
    assert metrics["ordinal_accuracy"] == pytest.approx(6 / 12)  # every tie is wrong


def test_nothing_to_measure_gives_nan():
    constant_depth = ordinal_stats([[1.0, 2.0, 3.0]], [[5.0, 5.0, 5.0]])

    assert constant_depth.as_tuple() == (0.0, 0.0, 0.0, 0.0)
    for metrics in (constant_depth.metrics(), OrdinalStats().metrics()):
        assert math.isnan(metrics["ordinal_accuracy"]) and math.isnan(metrics["spearman"])
