"""Evaluation: depth metrics, the KITTI Eigen protocol presets and pose ATE, computed as Monodepth2
computes them."""

from hybriddepth.eval.evaluate import (
    evaluate_checkpoint,
    evaluate_pose_checkpoint,
    evaluation_dataset,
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
    EvalProtocol,
    EvalResult,
    eval_mask,
    evaluate_depth_maps,
    garg_crop,
    get_protocol,
    prepare_prediction,
)

__all__ = [
    "GARG_CROP_FRACTIONS",
    "METRIC_NAMES",
    "PROTOCOLS",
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
    "evaluation_dataset",
    "format_metrics_table",
    "garg_crop",
    "get_protocol",
    "load_evaluated_network",
    "predict_disparities",
    "prepare_prediction",
    "trajectory_xyz",
]
