"""Stage-1 metrics: how well predicted patch ranks follow the true depth order along lanes.

Per lane of N patches, with a predicted "farness" score per patch (larger = farther) and the
reference depth (the true depth where the labels give it, else the patch order, patch 0 the
farthest):

- ordinal accuracy: the fraction of patch pairs with different reference depths whose scores
  are in the same order (a tie in the scores counts as wrong), pooled over all lanes;
- Spearman correlation of the scores with the reference depth, per lane (average ranks for
  ties), averaged over the lanes where both vary.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class OrdinalStats:
    """Sums over lanes, so that batches (and devices) add up before the ratios are taken."""

    correct_pairs: float = 0.0
    pairs: float = 0.0
    spearman_sum: float = 0.0
    spearman_lanes: float = 0.0

    def __add__(self, other: OrdinalStats) -> OrdinalStats:
        return OrdinalStats(
            *(a + b for a, b in zip(self.as_tuple(), other.as_tuple(), strict=True))
        )

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.correct_pairs, self.pairs, self.spearman_sum, self.spearman_lanes)

    def metrics(self) -> dict[str, float]:
        """``ordinal_accuracy`` and ``spearman`` (NaN when there is nothing to measure)."""
        return {
            "ordinal_accuracy": self.correct_pairs / self.pairs if self.pairs else float("nan"),
            "spearman": (
                self.spearman_sum / self.spearman_lanes if self.spearman_lanes else float("nan")
            ),
        }


def reference_depths(depths: np.ndarray) -> np.ndarray:
    """(L, N) depths, with each lane that has any NaN replaced by its patch order (N-1 .. 0)."""
    depths = np.asarray(depths, dtype=np.float64)
    order = np.arange(depths.shape[1] - 1, -1, -1, dtype=np.float64)
    unknown = ~np.isfinite(depths).all(axis=1)
    return np.where(unknown[:, None], order[None, :], depths)


def ordinal_stats(farness: np.ndarray, depths: np.ndarray) -> OrdinalStats:
    """Stats of predicted ``farness`` (L, N) against ``depths`` (L, N), NaN rows meaning unknown."""
    farness = np.asarray(farness, dtype=np.float64)
    depth = reference_depths(depths)
    true_order = np.sign(depth[:, :, None] - depth[:, None, :])  # [l, a, b]: +1 if a farther
    predicted = np.sign(farness[:, :, None] - farness[:, None, :])
    upper = np.triu(np.ones(depth.shape[1:] * 2, dtype=bool), k=1)
    counted = (true_order != 0) & upper
    stats = OrdinalStats(
        correct_pairs=float(((predicted == true_order) & counted).sum()),
        pairs=float(counted.sum()),
    )
    for f, d in zip(farness, depth, strict=True):
        rho = _spearman(f, d)
        if np.isfinite(rho):
            stats.spearman_sum += rho
            stats.spearman_lanes += 1
    return stats


def _average_ranks(x: np.ndarray) -> np.ndarray:
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(len(x))
    for value in np.unique(x):  # ties share the mean of their ranks
        tied = x == value
        ranks[tied] = ranks[tied].mean()
    return ranks


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = _average_ranks(a), _average_ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    denominator = np.sqrt((ra**2).sum() * (rb**2).sum())
    return float((ra * rb).sum() / denominator) if denominator > 0 else float("nan")
