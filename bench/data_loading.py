"""Data-loading throughput against what a training step consumes, at the full-size presets.

Usage: python bench/data_loading.py [--workers 0 1 2] [--batch 12] [--batches 6] [--ext jpg]
       [--train-step bench/results/train_step.json] [--out bench/results/data_loading.json]

A procedural world at KITTI's size (1242x375) stands in for KITTI raw; its frames are re-encoded
as JPEG (KITTI raw as Monodepth2 trains on it) or kept as PNG. Each sample is what training
loads: frames 0, -1, +1 decoded, flipped and colour-jittered at random, resized to a 4-level
pyramid at 640x192. Reported per worker count: samples / s of the DataLoader, and per stage (one
process) the share of decoding, resizing and jitter. With a ``bench/train_step.py`` result for
the same batch size it also reports how many samples / s a training step consumes and whether
loading keeps up. ``jitter_torchvision_hue`` is the same jitter (the same draws) with
torchvision's hue step in place of ours, for comparison. Numbers are one run on one machine:
compare rows of the same run.
"""

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path
from unittest import mock

import torch
import torchvision.transforms.functional as TF
from PIL import Image
from torch.utils.data import DataLoader, RandomSampler

from hybriddepth.data import transforms
from hybriddepth.data.io import read_rgb
from hybriddepth.data.kitti import KittiRawDataset, read_split_file
from hybriddepth.data.synthetic import generate_world, resolve_config
from hybriddepth.data.transforms import ColorAugmentation


def _world(directory: Path, ext: str) -> tuple[Path, list]:
    generate_world(directory, resolve_config("kitti", drives=3, frames=12), progress=False)
    if ext == "jpg":  # KITTI raw as distributed for Monodepth2: JPEG
        for png in directory.glob("kitti/*/*/image_0[23]/data/*.png"):
            Image.open(png).convert("RGB").save(png.with_suffix(".jpg"), quality=92)
            png.unlink()
    entries = read_split_file(directory / "splits/synthetic/train_files.txt")
    return directory / "kitti", entries


def _loader_rate(dataset, batch: int, workers: int, batches: int) -> float:
    """Samples / s over ``batches`` batches after the first (worker start-up is not throughput),
    drawn with replacement so that a small world gives as many batches as asked."""
    sampler = RandomSampler(dataset, replacement=True, num_samples=batch * (batches + 1))
    iterator = iter(DataLoader(dataset, batch_size=batch, sampler=sampler, num_workers=workers))
    next(iterator)
    start = time.perf_counter()
    seen = sum(len(next(iterator)["index"]) for _ in range(batches))
    return seen / (time.perf_counter() - start)


def _stages(dataset: KittiRawDataset, count: int) -> dict[str, float]:
    """Seconds per sample of decoding, the pyramid resize and the jitter (one process)."""
    paths = [p for s in dataset._samples[:count] for p in s.images]
    start = time.perf_counter()
    images = [read_rgb(p) for p in paths]
    decode = time.perf_counter() - start
    start = time.perf_counter()
    pyramids = [dataset._pyramid(images[i : i + 3]) for i in range(0, len(images), 3)]
    resize = time.perf_counter() - start
    jitters = [ColorAugmentation.sample(seed=i) for i in range(len(pyramids))]
    color = {}
    for name, hue in (("jitter", transforms.adjust_hue), ("jitter_torchvision_hue", TF.adjust_hue)):
        with mock.patch.object(transforms, "adjust_hue", hue):  # the step the jitter calls
            start = time.perf_counter()
            for pyramid, jitter in zip(pyramids, jitters, strict=True):
                for scale in pyramid.values():
                    jitter(scale)
            color[name] = time.perf_counter() - start
    return {"decode": decode / count, "resize": resize / count} | {
        name: seconds / count for name, seconds in color.items()
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--batch", type=int, default=12)
    parser.add_argument("--batches", type=int, default=6)
    parser.add_argument("--ext", choices=("jpg", "png"), default="jpg")
    parser.add_argument("--train-step", default="bench/results/train_step.json")  # its --out
    parser.add_argument("--out", default="bench/results/data_loading.json")
    args = parser.parse_args()
    torch.set_num_threads(1)  # as in a loader worker

    with tempfile.TemporaryDirectory() as tmp:
        root, entries = _world(Path(tmp), args.ext)
        dataset = KittiRawDataset(root, entries, 192, 640, frame_ids=(0, -1, 1), is_train=True)
        stages = _stages(dataset, min(8, len(dataset)))
        rates = {w: _loader_rate(dataset, args.batch, w, args.batches) for w in args.workers}

    result = {
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.processor() or ''}",
        "images": f"1242x375 {args.ext}, frames 0/-1/+1 -> 640x192, 4 scales, jitter, flips",
        "batch": args.batch,
        "seconds_per_sample_one_process": {k: round(v, 4) for k, v in stages.items()},
        "samples_per_second": {str(w): round(r, 1) for w, r in rates.items()},
    }
    step_file = Path(args.train_step)
    if step_file.is_file():
        step = json.loads(step_file.read_text())
        consumed = step["batch"] / step["step_seconds_median"]
        result["training_step"] = {
            "source": str(step_file),
            "device": step.get("device"),
            "samples_per_second": round(consumed, 1),
            "loading_keeps_up": {str(w): r >= consumed for w, r in rates.items()},
        }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
