"""Training-step time and peak memory of a full-size network (default monodepth2_r18, 640x192).

Usage: python bench/train_step.py [--net monodepth2_r18] [--batch 4] [--steps 5] [--device cpu]
       [--out bench/results/train_step.json]
One step = depth + pose forward, Monodepth2 loss (frames 0, -1, +1; 4 scales), backward, Adam.
Batches come from a procedural world at 640x192. Peak memory is the process's peak resident set on
CPU and torch's peak allocation on CUDA.
"""

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import default_collate

from hybriddepth.config import config_to_dict, load_config
from hybriddepth.data.kitti import KittiRawDataset, read_split_file
from hybriddepth.data.synthetic import generate_world, resolve_config
from inference import machine_name  # bench/, beside this script


def world_batch(batch: int, height: int, width: int, frame_ids=(0, -1, 1)) -> dict:
    """``batch`` training samples of a small procedural world at ``height`` x ``width``."""
    with tempfile.TemporaryDirectory() as tmp:
        generate_world(tmp, resolve_config("small", drives=3, frames=4), progress=False)
        entries = read_split_file(Path(tmp) / "splits/synthetic/train_files.txt")
        dataset = KittiRawDataset(
            Path(tmp) / "kitti", entries, height, width, frame_ids=frame_ids, is_train=True
        )
        samples = [dataset[i % len(dataset)] for i in range(batch)]
    return default_collate(samples)


def measure_step(
    preset: str,
    overrides: list[str],
    batch: dict,
    device: torch.device,
    steps: int,
    precision: str = "32-true",
) -> dict:
    """Median step time and peak memory of ``preset``'s task (its loss: Monodepth2's or
    ManyDepth's) on ``batch``; ``precision`` "bf16-mixed" / "16-mixed" autocasts the forward."""
    from hybriddepth.train.run import task_class

    config = load_config(preset, overrides)
    task = task_class(config.model.depth_net)(config_to_dict(config)).to(device)
    batch = {
        k: ({s: v.to(device) for s, v in x.items()} if isinstance(x, dict) else x.to(device))
        for k, x in batch.items()
    }
    optimizer = torch.optim.Adam([p for p in task.parameters() if p.requires_grad], lr=1e-4)
    dtype = {"bf16-mixed": torch.bfloat16, "16-mixed": torch.float16}.get(precision)
    scaler = torch.amp.GradScaler(device.type, enabled=precision == "16-mixed")
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)

    def step() -> None:
        with torch.autocast(device.type, dtype=dtype, enabled=dtype is not None):
            losses, _ = task.compute_losses(batch)
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(losses["loss"]).backward()
        scaler.step(optimizer)
        scaler.update()

    step()  # warm-up
    times = []
    for _ in range(steps):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        step()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - start)
    peak = (
        torch.cuda.max_memory_allocated(device)
        if device.type == "cuda"
        else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    )
    return {
        "preset": preset,
        "depth_net": config.model.depth_net,
        "precision": precision,
        "batch": len(batch["index"]),
        "step_seconds_median": round(sorted(times)[len(times) // 2], 4),
        "step_seconds_all": [round(t, 4) for t in times],
        "peak_memory_gib": round(peak / 2**30, 3),
        "peak_memory_kind": "cuda max_memory_allocated"
        if device.type == "cuda"
        else "process peak RSS",
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--net", default="monodepth2_r18")
    parser.add_argument("--pose-net", default="posenet_r18")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--height", type=int, default=192)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--out", default="bench/results/train_step.json")
    args = parser.parse_args()

    device = torch.device(args.device)
    overrides = [
        f"model.depth_net={args.net}",
        f"model.pose_net={args.pose_net}",
        "model.depth_args={}",
        "model.pose_args={}",
        f"data.height={args.height}",
        f"data.width={args.width}",
    ]
    batch = world_batch(args.batch, args.height, args.width)
    result = {
        "machine": machine_name(device),
        "net": args.net,
        "pose_net": args.pose_net,
        "size": [args.width, args.height],
        "device": args.device,
        **measure_step("monodepth2_r18", overrides, batch, device, args.steps),
    }
    print(json.dumps(result, indent=2))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
