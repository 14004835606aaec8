"""Pose evaluation as in Monodepth2: absolute trajectory error (ATE) on short snippets.

Poses are 4x4 rigid transforms. A relative pose ``T[i]`` is frame ``i + 1``'s camera-to-camera
transform into frame ``i`` (it maps points from camera ``i + 1`` coordinates into camera ``i``
coordinates), i.e. ``inv(G[i]) @ G[i + 1]`` for camera-to-world poses ``G``.
"""

from __future__ import annotations

from itertools import accumulate

import numpy as np

from hybriddepth.errors import DataError


def _check_shape(array: np.ndarray, expected: tuple[int | None, ...], what: str) -> None:
    """Raises DataError unless ``array`` has the ``expected`` shape (None matches any size)."""
    if array.ndim != len(expected) or any(
        size is not None and size != found
        for size, found in zip(expected, array.shape, strict=True)
    ):
        wanted = ", ".join("N" if size is None else str(size) for size in expected)
        raise DataError(f"{what} must have shape ({wanted}); found {array.shape}")


def compute_ate(gt_xyz: np.ndarray, pred_xyz: np.ndarray) -> float:
    """Returns the ATE of a predicted trajectory after aligning its first point and scale to GT.

    Both trajectories are moved so that their first point is the origin; the predicted one is then
    scaled by the least-squares factor ``sum(gt * pred) / sum(pred^2)``. The error is Monodepth2's
    ``sqrt(sum((scale * pred - gt)^2)) / N`` (the division by N outside the square root), which
    equals Monodepth2's value whenever the GT starts at the origin, as snippets do.

    Args:
        gt_xyz: (N, 3) ground-truth camera positions, metres.
        pred_xyz: (N, 3) predicted camera positions, any scale.

    Returns:
        The error in metres.
    """
    gt_xyz, pred_xyz = np.asarray(gt_xyz, np.float64), np.asarray(pred_xyz, np.float64)
    _check_shape(gt_xyz, (None, 3), "gt_xyz")
    _check_shape(pred_xyz, (len(gt_xyz), 3), "pred_xyz")
    if len(gt_xyz) == 0:
        raise DataError("gt_xyz and pred_xyz must hold at least one position; found none")
    gt = gt_xyz - gt_xyz[0]
    pred = pred_xyz - pred_xyz[0]
    norm = np.sum(pred**2)
    scale = np.sum(gt * pred) / norm if norm > 0 else 0.0
    return float(np.sqrt(np.sum((scale * pred - gt) ** 2)) / len(gt))


def trajectory_xyz(relative_poses: np.ndarray) -> np.ndarray:
    """Chains relative poses into camera positions, starting from the identity.

    Args:
        relative_poses: (K, 4, 4) relative poses ``T[i]`` (frame i + 1 into frame i).

    Returns:
        (K + 1, 3) positions of the cameras in the first camera's frame; the first is the origin.
    """
    relative_poses = np.asarray(relative_poses, np.float64)
    _check_shape(relative_poses, (None, 4, 4), "relative_poses")
    cam_to_world = accumulate(relative_poses, np.matmul, initial=np.eye(4))
    return np.array([pose[:3, 3] for pose in cam_to_world])


def evaluate_pose_snippets(
    pred_relative: np.ndarray, gt_global: np.ndarray, snippet_length: int = 5
) -> dict[str, float]:
    """Evaluates relative poses by ATE on every snippet of ``snippet_length`` consecutive frames.

    Each window of ``snippet_length - 1`` consecutive relative poses is chained into a trajectory
    for prediction and GT, and ``compute_ate`` compares them. Only full windows count (Monodepth2
    also scores the shorter windows at the end of a sequence).

    Args:
        pred_relative: (N - 1, 4, 4) predicted relative poses, frame i + 1 into frame i.
        gt_global: (N, 4, 4) ground-truth camera-to-world poses (KITTI odometry ``poses/XX.txt``).
        snippet_length: frames per snippet (5 in Monodepth2).

    Returns:
        ``{"mean": ..., "std": ..., "count": ...}``: the mean and standard deviation of the snippet
        ATEs in metres, and the number of snippets, N - snippet_length + 1.
    """
    pred_relative = np.asarray(pred_relative, np.float64)
    gt_global = np.asarray(gt_global, np.float64)
    if snippet_length < 2:
        raise DataError(f"snippet_length must be at least 2 frames; got {snippet_length}")
    _check_shape(gt_global, (None, 4, 4), "gt_global")
    num_frames = len(gt_global)
    if num_frames < snippet_length:
        raise DataError(
            f"need at least snippet_length = {snippet_length} GT poses; found {num_frames}"
        )
    _check_shape(pred_relative, (num_frames - 1, 4, 4), f"pred_relative (N - 1 = {num_frames - 1})")
    gt_relative = np.linalg.inv(gt_global[:-1]) @ gt_global[1:]
    steps = snippet_length - 1
    ates = [
        compute_ate(
            trajectory_xyz(gt_relative[start : start + steps]),
            trajectory_xyz(pred_relative[start : start + steps]),
        )
        for start in range(num_frames - snippet_length + 1)
    ]
    return {"mean": float(np.mean(ates)), "std": float(np.std(ates)), "count": len(ates)}
