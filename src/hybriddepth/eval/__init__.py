"""Evaluation: depth metrics, the KITTI Eigen protocol presets and pose ATE, computed as Monodepth2
computes them."""

from hybriddepth.eval.evaluate import (
    evaluate_checkpoint,
    evaluate_pose_checkpoint,
    load_evaluated_network,
    predict_disparities,
)
from hybriddepth.eval.metrics import (
    METRIC_NAMES,
    DepthMetricAccumulator,
    compute_depth_errors,
    format_metrics_table,
)
from hybriddepth.eval.pose import compute_ate, evaluate_pose_snippets, trajectory_xyz
from hybriddepth.eval.protocol import (
    GARG_CROP_FRACTIONS,
    PROTOCOLS,
    STEREO_SCALE_FACTOR,
    EvalProtocol,
    EvalResult,
    eval_mask,
    evaluate_depth_maps,
    garg_crop,
    get_protocol,
    post_process_disparity,
    prepare_prediction,
)

__all__ = [
    "GARG_CROP_FRACTIONS",
    "METRIC_NAMES",
    "PROTOCOLS",
    "STEREO_SCALE_FACTOR",
    "DepthMetricAccumulator",
    "EvalProtocol",
    "EvalResult",
    "compute_ate",
    "compute_depth_errors",
    "eval_mask",
    "evaluate_checkpoint",
    "evaluate_depth_maps",
    "evaluate_pose_checkpoint",
    "evaluate_pose_snippets",
    "format_metrics_table",
    "garg_crop",
    "get_protocol",
    "load_evaluated_network",
    "post_process_disparity",
    "predict_disparities",
    "prepare_prediction",
    "trajectory_xyz",
]
