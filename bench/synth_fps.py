"""Rendering speed of the procedural world per preset: frames per second, written as JSON.

Usage: python bench/synth_fps.py [--presets tiny small kitti] [--frames 4] [--out bench/results/synth_fps.json]
Counts one frame as everything written for it (image, depth PNG, LiDAR scan, TuSimple label), mono.
"""

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import torch

from hybriddepth.data.synthetic import generate_world, resolve_config


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--presets", nargs="+", default=["tiny", "small", "kitti"])
    parser.add_argument("--frames", type=int, default=4, help="frames per drive (3 drives)")
    parser.add_argument("--out", default="bench/results/synth_fps.json")
    args = parser.parse_args()
    results = {
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "cpus": torch.get_num_threads(),
        "presets": {},
    }
    for preset in args.presets:
        config = resolve_config(preset, drives=3, frames=args.frames)
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            generate_world(tmp, config, progress=False)
            seconds = time.perf_counter() - start
        n = config.drives * config.frames
        results["presets"][preset] = {
            "size": [config.width, config.height],
            "lidar_azimuths": config.lidar_azimuths,
            "frames": n,
            "seconds": round(seconds, 2),
            "frames_per_second": round(n / seconds, 2),
        }
        print(preset, results["presets"][preset], flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
