"""KITTI raw and odometry: calibration and LiDAR (``calib``), split lists, poses and the raw
layout (``splits``), the datasets (``datasets``) and the ground-truth export (``ground_truth``).

Layouts, as the KITTI archives unpack::

    raw       <root>/<date>/calib_cam_to_cam.txt, <root>/<date>/calib_velo_to_cam.txt
              <root>/<date>/<date>_drive_<n>_sync/image_02|03/data/%010d.png|jpg
              <root>/<date>/<date>_drive_<n>_sync/velodyne_points/data/%010d.bin
              <root>/<date>/<date>_drive_<n>_sync/proj_depth/groundtruth/image_02|03/%010d.png
    odometry  <root>/sequences/%02d/image_2|3/%06d.png|jpg, <root>/sequences/%02d/calib.txt
              <root>/poses/%02d.txt

A split file names one frame per line as ``folder frame side``: ``folder`` is
``<date>/<date>_drive_<n>_sync`` (raw) or the sequence number (odometry); side ``l`` is the left
colour camera (image_02 / image_2), ``r`` the right one (image_03 / image_3).
"""

import importlib

from hybriddepth.data.kitti.calib import generate_depth_map, load_velodyne_points, read_calib_file
from hybriddepth.data.kitti.ground_truth import (
    export_ground_truth,
    load_ground_truth,
    load_ground_truth_lines,
)
from hybriddepth.data.kitti.splits import (
    SplitEntry,
    list_standard_splits,
    raw_annotated_path,
    raw_date,
    raw_velodyne_path,
    read_poses_file,
    read_split_file,
    resolve_split,
    standard_split_path,
)

__all__ = [
    "DEFAULT_INTRINSICS",
    "STEREO_BASELINE",
    "KittiOdomDataset",
    "KittiRawDataset",
    "SplitEntry",
    "export_ground_truth",
    "generate_depth_map",
    "list_standard_splits",
    "load_ground_truth",
    "load_ground_truth_lines",
    "load_velodyne_points",
    "pixel_intrinsics",
    "raw_annotated_path",
    "raw_date",
    "raw_velodyne_path",
    "read_calib_file",
    "read_poses_file",
    "read_split_file",
    "resolve_split",
    "standard_split_path",
]

# The datasets need torch; the rest (split lists, calibration, the ground-truth export) does not,
# so ``hybrid-depth export-gt`` and ``synth`` start without importing it.
_DATASETS = {
    "DEFAULT_INTRINSICS",
    "STEREO_BASELINE",
    "KittiOdomDataset",
    "KittiRawDataset",
    "pixel_intrinsics",
}


def __getattr__(name: str):
    if name in _DATASETS:
        return getattr(importlib.import_module("hybriddepth.data.kitti.datasets"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
