"""The demo on the procedural world: generate it, export its ground truth, check it, show it.

Everything a user needs to see that the data path works end to end: the world in KITTI and
TuSimple formats, the Eigen-style LiDAR ground truth written by the real export, the agreement
of that LiDAR ground truth with the renderer's exact depth, and a preview picture.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hybriddepth.data import kitti, tusimple
from hybriddepth.data.io import read_rgb, read_uint16_png
from hybriddepth.data.synthetic import generate_world, resolve_config
from hybriddepth.viz import save_world_preview


def lidar_agreement(data_path: Path, entries: list[kitti.SplitEntry]) -> dict[str, float]:
    """Relative difference between LiDAR ground truth and the rendered depth at the LiDAR pixels.

    The reference projection puts a point at pixel round(uv) - 1 (a one-based convention carried
    over from KITTI's MATLAB tools), so LiDAR pixel (r, c) is compared with rendered pixel
    (r + 1, c + 1). Camera z (``vel_depth=False``) is compared, since the renderer's depth is z.
    """
    rel = []
    for entry in entries:
        drive = data_path / entry.folder
        lidar = kitti.generate_depth_map(
            data_path / entry.folder.split("/")[0],
            drive / f"velodyne_points/data/{entry.frame:010d}.bin",
        )
        rendered = (
            read_uint16_png(drive / f"proj_depth/groundtruth/image_02/{entry.frame:010d}.png")
            / 256.0
        )
        v, u = np.nonzero(lidar[:-1, :-1] > 0)
        truth = rendered[v + 1, u + 1]
        ok = truth > 0
        rel.append(np.abs(lidar[v, u][ok] - truth[ok]) / truth[ok])
    rel_all = np.concatenate(rel)
    return {
        "median_rel_diff": float(np.median(rel_all)),
        "within_1pct": float(np.mean(rel_all < 0.01)),
        "within_5pct": float(np.mean(rel_all < 0.05)),
    }


def run_demo(out: str | Path, preset: str = "small", seed: int = 0) -> dict:
    """Runs the demo into ``out`` and returns its summary (also written to ``out/summary.json``)."""
    out = Path(out)
    world = out / "world"
    print(f"[1/4] generating the procedural world ({preset}, seed {seed}) in {world}")
    manifest = generate_world(world, resolve_config(preset, seed=seed))
    data_path = world / "kitti"
    split = world / "splits/synthetic/test_files.txt"

    print(f"[2/4] exporting Eigen-style LiDAR ground truth of {split}")
    gt_path = kitti.export_ground_truth(data_path, split, out / "gt_depths.npz", source="lidar")
    gt = kitti.load_ground_truth(gt_path)
    coverage = float(np.mean([np.mean(d > 0) for d in gt]))

    print("[3/4] checking LiDAR ground truth against the renderer's exact depth")
    entries = kitti.read_split_file(split)
    agreement = lidar_agreement(data_path, entries)

    print("[4/4] writing the preview")
    labels = tusimple.read_tusimple_labels(world / "tusimple/test_label.json")
    first = entries[0]
    drive = data_path / first.folder
    image = np.asarray(read_rgb(drive / f"image_02/data/{first.frame:010d}.png"))
    depth = (
        read_uint16_png(drive / f"proj_depth/groundtruth/image_02/{first.frame:010d}.png") / 256.0
    )
    lidar = kitti.generate_depth_map(
        data_path / first.folder.split("/")[0],
        drive / f"velodyne_points/data/{first.frame:010d}.bin",
    )
    lanes = [labels[0].lane_points(i) for i in range(len(labels[0].lanes))]
    preview = save_world_preview(
        out / "preview.png", image, depth, lidar, lanes, title=f"{first.folder} frame {first.frame}"
    )

    config = manifest["config"]
    summary = {
        "world": str(world),
        "image_size": [config["width"], config["height"]],
        "drives": {d["name"]: d["role"] for d in manifest["drives"]},
        "frames_per_drive": config["frames"],
        "split_lines": manifest["split_lines"],
        "render_frames_per_second": manifest["frames_per_second"],
        "lidar_points_per_scan": round(
            float(np.mean([d["lidar_points_per_scan"] for d in manifest["drives"]]))
        ),
        "ground_truth": str(gt_path),
        "ground_truth_images": len(gt),
        "ground_truth_pixel_coverage": round(coverage, 4),
        "lidar_vs_render": {k: round(v, 4) for k, v in agreement.items()},
        "tusimple_test_labels": manifest["tusimple_labels"]["test"],
        "preview": str(preview),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    return summary
