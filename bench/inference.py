"""Inference speed and peak memory of the depth nets at 640x192, written as JSON.

For monodepth2_r18 and hybrid_rn50_vitb14 (random weights: speed does not depend on them), at
batch 1 and 8:

- ``eager``: PyTorch, the net as ``DepthPredictor`` runs it (Hybrid-depth in its inference form,
  the prompt embeddings folded into ALIGN);
- ``text_per_forward`` (Hybrid-depth only): the training-form net with the text encoder run on
  every forward, as the authors' code does;
- ``onnxruntime``: the exported ONNX graph (``hybrid-depth export --onnx``), CPU provider.

Each case runs in a fresh process, so its peak memory is its own: ``peak_rss_mib`` (the process's
peak resident memory) and ``model_rss_mib`` (the peak minus the resident memory before the net
was built); on CUDA also ``peak_cuda_mib``. Latency is the median over ``--repeats`` timed
batches after one warm-up.

Usage: python bench/inference.py [--device cpu|cuda] [--precision fp32|bf16] [--channels-last]
       [--batches 1 8] [--repeats 3] [--out bench/results/inference.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MODELS = ("monodepth2_r18", "hybrid_rn50_vitb14")
HEIGHT, WIDTH = 192, 640


def rss_mib() -> float:
    with open("/proc/self/status") as f:
        line = next(line for line in f if line.startswith("VmRSS"))
    return int(line.split()[1]) / 1024


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def machine_name(device) -> str:
    """The machine a figure was measured on: architecture, torch's threads, the GPU if used."""
    import torch

    gpu = f", {torch.cuda.get_device_name(device)}" if device.type == "cuda" else ""
    return f"{platform.machine()}, {torch.get_num_threads()} threads{gpu}"


def synchroniser(device):
    """What waits for ``device``'s queued work before a clock is read (nothing on a CPU)."""
    import torch

    return torch.cuda.synchronize if device.type == "cuda" else (lambda: None)


def median_seconds(fn, repeats: int, sync) -> float:
    fn()
    sync()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - start)
    return sorted(times)[len(times) // 2]


def run_case(args: argparse.Namespace) -> dict:
    """One (model, variant, batch) in this process."""
    import torch

    from hybriddepth.models import create_depth_net

    torch.manual_seed(0)
    device = torch.device(args.device)
    sync = synchroniser(device)
    before = rss_mib()
    net = create_depth_net(args.model).eval()  # (ONNX: built and dropped, for the same baseline)
    if args.variant != "text_per_forward" and hasattr(net, "for_inference"):
        net = net.for_inference().eval()
    images = torch.rand(args.batch, 3, HEIGHT, WIDTH)
    result = {"model": args.model, "variant": args.variant, "batch": args.batch}
    if args.variant == "onnxruntime":
        import onnxruntime as ort

        del net  # the graph holds its own weights
        session = ort.InferenceSession(args.onnx, providers=["CPUExecutionProvider"])
        feed = {"images": images.numpy()}
        seconds = median_seconds(lambda: session.run(None, feed), args.repeats, sync)
    else:
        net = net.to(device)
        images = images.to(device)
        if args.channels_last:
            net, images = (
                net.to(memory_format=torch.channels_last),
                images.contiguous(memory_format=torch.channels_last),
            )
        if args.variant == "text_per_forward":
            prompts = net.prompts

            def forward():
                prompts._cache_key = None  # forget g: the text encoder runs again
                return net(images)
        else:

            def forward():
                return net(images)

        dtype = torch.bfloat16 if args.precision == "bf16" else None
        with torch.inference_mode(), torch.autocast(device.type, dtype, enabled=dtype is not None):
            seconds = median_seconds(forward, args.repeats, sync)
        if device.type == "cuda":
            result["peak_cuda_mib"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
    result.update(
        seconds_per_batch=round(seconds, 4),
        images_per_second=round(args.batch / seconds, 2),
        peak_rss_mib=round(peak_rss_mib(), 1),
        model_rss_mib=round(peak_rss_mib() - before, 1),
    )
    return result


def export_case(model: str, path: str) -> None:
    """Exports a net as ``hybrid-depth export --onnx`` does, in its own process."""
    import torch

    from hybriddepth.inference.bundle import export_onnx
    from hybriddepth.models import create_depth_net

    torch.manual_seed(0)
    net = create_depth_net(model).eval()
    if hasattr(net, "for_inference"):
        net = net.for_inference()
    export_onnx(net, HEIGHT, WIDTH, path)


def variants(model: str, device: str) -> list[str]:
    names = ["eager"]
    if model.startswith("hybrid_"):
        names.append("text_per_forward")
    if device == "cpu":
        names.append("onnxruntime")
    return names


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    parser.add_argument("--channels-last", action="store_true")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--models", nargs="+", default=list(MODELS))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default="bench/results/inference.json")
    parser.add_argument(
        "--case", nargs=3, metavar=("MODEL", "VARIANT", "BATCH"), help=argparse.SUPPRESS
    )
    parser.add_argument("--onnx", help=argparse.SUPPRESS)  # the exported graph of a case
    parser.add_argument("--export", nargs=2, metavar=("MODEL", "PATH"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.case:
        args.model, args.variant, args.batch = args.case[0], args.case[1], int(args.case[2])
        print(json.dumps(run_case(args)))
        return
    if args.export:
        export_case(*args.export)
        return
    import torch

    cases, exports = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for model in args.models:
            for variant in variants(model, args.device):
                command = [sys.executable, __file__, "--device", args.device]
                command += ["--precision", args.precision, "--repeats", str(args.repeats)]
                command += ["--channels-last"] if args.channels_last else []
                if variant == "onnxruntime":
                    onnx = str(Path(tmp) / f"{model}.onnx")
                    start = time.perf_counter()
                    subprocess.run([*command, "--export", model, onnx], check=True)
                    exports[model] = round(time.perf_counter() - start, 1)
                    command += ["--onnx", onnx]
                for batch in args.batches:
                    case = [*command, "--case", model, variant, str(batch)]
                    done = subprocess.run(case, capture_output=True, text=True, check=True)
                    cases.append(json.loads(done.stdout.strip().splitlines()[-1]))
                    print(json.dumps(cases[-1]), flush=True)
    eager = {
        (c["model"], c["batch"]): c["seconds_per_batch"] for c in cases if c["variant"] == "eager"
    }
    for case in cases:
        case["over_eager"] = round(
            case["seconds_per_batch"] / eager[case["model"], case["batch"]], 3
        )
    device = (
        torch.cuda.get_device_name()
        if args.device.startswith("cuda")
        else f"{platform.machine()} CPU"
    )
    result = {
        "machine": f"{device}, {torch.get_num_threads()} threads",
        "input": f"{WIDTH}x{HEIGHT}",
        "precision": args.precision,
        "channels_last": args.channels_last,
        "cases": cases,
        "onnx_export_seconds": exports,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
