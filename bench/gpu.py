"""The GPU benchmark in one call (at most 8 minutes on one GPU), written as JSON as it goes.

1. Inference images/s of monodepth2_r18 and hybrid_rn50_vitb14 (the predictor's forms: the
   hybrid with its prompts folded) at 640x192, batch 1 and 8, in fp32 / bf16 / fp16 autocast,
   eager and ``torch.compile``d; with the peak memory of each case.
2. A training step (time, peak memory) of monodepth2_r18, monodepth2_hybrid and
   manydepth_hybrid (their presets at 640x192, batch 4) under bf16-mixed.
3. The data loader's samples/s (KITTI-sized JPEG world, 0 / 4 / 8 workers) beside what the
   training step consumes, so one sees whether loading keeps the GPU busy.

Compilation costs most of the time, so the compiled cases run last (one compilation per net and
precision, the batch dimension dynamic) and the whole is held to ``--budget-s``: a case that
would start after it is written as skipped, with the reason. Random weights throughout (speed
does not depend on them). Results are saved after each part, so a cut-off call keeps them.

Usage: python bench/gpu.py [--device cuda] [--budget-s 450] [--out bench/results/gpu.json]
       python bench/gpu.py --quick --device cpu   (tiny nets and sizes: checks the script runs)
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from data_loading import _loader_rate, _world
from train_step import measure_step, world_batch

from hybriddepth.data.kitti import KittiRawDataset
from hybriddepth.models import create_depth_net

FULL = {
    "nets": ("monodepth2_r18", "hybrid_rn50_vitb14"),
    "train": ("monodepth2_r18", "monodepth2_hybrid", "manydepth_hybrid"),
    "size": (192, 640),
    "train_batch": 4,
    "workers": (0, 4, 8),
}
QUICK = {
    "nets": ("monodepth2_tiny", "hybrid_tiny"),
    "train": ("tiny", "hybrid_tiny"),
    "size": (64, 192),
    "train_batch": 2,
    "workers": (0, 1),
}
PRECISIONS = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}


class Budget:
    """The seconds left of the call's budget."""

    def __init__(self, seconds: float):
        self.end = time.monotonic() + seconds

    def left(self) -> float:
        return self.end - time.monotonic()


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def inference_case(net, images, dtype, device, repeats: int) -> dict:
    """Images/s (median of ``repeats`` timed batches after two warm-ups) and peak memory."""
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    start = time.perf_counter()
    with (
        torch.inference_mode(),
        torch.autocast(device.type, dtype=dtype, enabled=dtype is not None),
    ):
        for _ in range(2):  # the first call of a compiled net compiles it
            net(images)
        sync(device)
        warm = time.perf_counter() - start
        times = []
        for _ in range(repeats):
            began = time.perf_counter()
            net(images)
            sync(device)
            times.append(time.perf_counter() - began)
    seconds = sorted(times)[len(times) // 2]
    return {
        "images_per_s": round(len(images) / seconds, 2),
        "seconds_per_batch": round(seconds, 5),
        "warm_up_s": round(warm, 1),
        "peak_memory_gib": round(torch.cuda.max_memory_allocated(device) / 2**30, 3)
        if device.type == "cuda"
        else None,
    }


def inference(
    setup: dict, device: torch.device, budget: Budget, repeats: int, compiled: bool
) -> list[dict]:
    """Every net x precision x batch, eager or compiled (one compilation per net and precision:
    the batch dimension is marked dynamic)."""
    rows = []
    height, width = setup["size"]
    for name in setup["nets"]:
        torch.manual_seed(0)
        net = create_depth_net(name)
        net = (net.for_inference() if hasattr(net, "for_inference") else net).eval().to(device)
        for precision, dtype in PRECISIONS.items():
            runner = torch.compile(net) if compiled else net  # afresh: autocast is traced in
            for batch in (1, 8):
                row = {"net": name, "precision": precision, "batch": batch, "compile": compiled}
                if precision == "fp16" and device.type == "cpu":
                    rows.append({**row, "skipped": "fp16 autocast is for GPUs"})
                    continue
                if budget.left() < 30:
                    rows.append({**row, "skipped": "time budget spent"})
                    continue
                images = torch.rand(batch, 3, height, width, device=device)
                if compiled:
                    torch._dynamo.mark_dynamic(images, 0)
                rows.append({**row, **inference_case(runner, images, dtype, device, repeats)})
                print(json.dumps(rows[-1]), flush=True)
        del net
        if device.type == "cuda":
            torch.cuda.empty_cache()
    return rows


def training(setup: dict, device: torch.device, budget: Budget, steps: int) -> list[dict]:
    height, width = setup["size"]
    batch = world_batch(setup["train_batch"], height, width)
    precision = "bf16-mixed" if device.type == "cuda" else "32-true"
    rows = []
    for preset in setup["train"]:
        if budget.left() < 45:
            rows.append({"preset": preset, "skipped": "time budget spent"})
            continue
        # random weights, nothing downloaded, no stage-1 file: speed does not depend on them
        overrides = [f"data.height={height}", f"data.width={width}", "model.init_from=null"]
        overrides += ["model.depth_args={}", "model.pose_args={}", "model.teacher_args={}"]
        rows.append(measure_step(preset, overrides, batch, device, steps, precision))
        print(json.dumps(rows[-1]), flush=True)
        if device.type == "cuda":
            torch.cuda.empty_cache()
    return rows


def loading(setup: dict, budget: Budget, train_rows: list[dict], root: Path) -> dict:
    """Samples/s the data loader gives with each worker count, and what each measured training
    step consumes (its batch over its step time)."""
    height, width = setup["size"]
    kitti, entries = _world(root, "jpg")
    dataset = KittiRawDataset(kitti, entries, height, width, is_train=True)
    rates = {}
    for workers in setup["workers"]:
        if budget.left() < 20:
            rates[str(workers)] = "skipped: time budget spent"
            continue
        rates[str(workers)] = round(_loader_rate(dataset, 8, workers, 6), 1)
    consumed = {
        row["preset"]: round(row["batch"] / row["step_seconds_median"], 1)
        for row in train_rows
        if "step_seconds_median" in row
    }
    return {"samples_per_s_by_workers": rates, "training_consumes_samples_per_s": consumed}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--budget-s", type=float, default=450)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="tiny nets and sizes (a smoke run)")
    parser.add_argument("--out", default="bench/results/gpu.json")
    args = parser.parse_args()
    device = torch.device(args.device)
    setup = QUICK if args.quick else FULL
    budget = Budget(args.budget_s)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "machine": platform.machine(),
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "torch": torch.__version__,
        "quick": args.quick,
        "size": list(setup["size"]),
    }

    def save() -> None:
        out.write_text(json.dumps(result, indent=2) + "\n")

    import tempfile

    result["inference"] = inference(setup, device, budget, args.repeats, compiled=False)
    save()
    result["training"] = training(setup, device, budget, args.steps)
    save()
    with tempfile.TemporaryDirectory() as tmp:
        result["loading"] = loading(setup, budget, result["training"], Path(tmp))
    save()
    # compiling takes the longest: last, so that the budget cuts only these
    result["inference"] += inference(setup, device, budget, args.repeats, compiled=True)
    result["seconds"] = round(args.budget_s - budget.left(), 1)
    save()
    print(f"{result['seconds']} s -> {out}")


if __name__ == "__main__":
    main()
