"""The losses: Monodepth2's and ManyDepth's self-supervised ones for the fine stage
(``photometric``), and the ordinal ranking hinges of the coarse stage (``ranking``)."""

from hybriddepth.losses.photometric import (
    ManyDepthLoss,
    Monodepth2Loss,
    edge_aware_smoothness,
    manydepth_loss,
    min_reprojection,
    monodepth2_loss,
    photometric_error,
    ssim,
)
from hybriddepth.losses.ranking import (
    distance_weighted_cosine_loss,
    intramodal_rank_loss,
    language_rank_loss,
)

__all__ = [
    "ManyDepthLoss",
    "Monodepth2Loss",
    "distance_weighted_cosine_loss",
    "edge_aware_smoothness",
    "intramodal_rank_loss",
    "language_rank_loss",
    "manydepth_loss",
    "min_reprojection",
    "monodepth2_loss",
    "photometric_error",
    "ssim",
]
