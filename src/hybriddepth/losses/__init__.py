"""The losses: Monodepth2's and ManyDepth's self-supervised ones for the fine stage
(``photometric``), the ordinal ranking hinges of the coarse stage (``ranking``), the frame
interpolator's (``vfi``) and Mono-ViFI's depth consistency (``consistency``)."""

from hybriddepth.losses.consistency import log_depth_consistency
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
from hybriddepth.losses.vfi import census_loss, charbonnier, geometry_loss, psnr, vfi_loss

__all__ = [
    "ManyDepthLoss",
    "Monodepth2Loss",
    "census_loss",
    "charbonnier",
    "distance_weighted_cosine_loss",
    "edge_aware_smoothness",
    "geometry_loss",
    "intramodal_rank_loss",
    "language_rank_loss",
    "log_depth_consistency",
    "manydepth_loss",
    "min_reprojection",
    "monodepth2_loss",
    "photometric_error",
    "psnr",
    "ssim",
    "vfi_loss",
]
