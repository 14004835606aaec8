"""Where the time of a Hybrid-depth forward goes, part by part, written as JSON.

The net in its inference form (what ``DepthPredictor`` and the export run: prompts folded into
ALIGN) at 640x192, batch 1, random weights, no autograd. Each part is timed by forward hooks on
its module, every repeat; a part's time is its minimum over the repeats (the least disturbed
run). The parts: the CLIP and DINOv2 towers ("trunks"), the fusion projections, ALIGN (what the
encoder and decoder leave of the whole), and the decoder's reassembly, each fusion block and
each disparity head. ``ratio`` is the whole forward over the two trunks' own forward: the cost
of everything Hybrid-depth adds to its backbones.

Usage: python bench/hybrid_profile.py [--net hybrid_rn50_vitb14] [--height 192 --width 640]
       [--repeats 5] [--threads 0 (torch's default)] [--out bench/results/hybrid_profile.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections import defaultdict
from pathlib import Path

import torch
from torch import nn

from hybriddepth.models import create_depth_net


def parts(net: nn.Module) -> dict[str, nn.Module]:
    """The modules timed, by name: towers, fusion, decoder stages (those the net has)."""
    encoder, decoder = net.encoder, net.decoder
    named = {"encoder": encoder, "decoder": decoder}
    if encoder.clip is not None:
        named["trunk/clip"] = encoder.clip
    if encoder.dino is not None:
        named["trunk/dino"] = encoder.dino
    for k, proj in enumerate(encoder.proj or encoder.clip_proj):
        named[f"fusion/proj{k}"] = proj
    for name, child in decoder.named_children():
        if isinstance(child, nn.ModuleList):
            for k, module in enumerate(child):
                named[f"decoder/{name}{k}"] = module
        else:
            named[f"decoder/{name}"] = child
    return named


def profile(net: nn.Module, images: torch.Tensor, repeats: int) -> dict[str, float]:
    """Seconds per part (minimum over ``repeats`` forwards after one warm-up), with ``total``,
    ``trunks``, ``align`` and ``fusion/interpolate`` (the encoder's time outside its towers and
    projections) derived."""
    timed = parts(net)
    runs: list[dict[str, float]] = []
    current: dict[str, float] = defaultdict(float)
    starts: dict[str, float] = {}
    handles = []
    for name, module in timed.items():

        def before(module, args, name=name):
            starts[name] = time.perf_counter()

        def after(module, args, output, name=name):
            current[name] += time.perf_counter() - starts[name]

        handles += [module.register_forward_pre_hook(before), module.register_forward_hook(after)]
    try:
        with torch.inference_mode():
            for repeat in range(repeats + 1):
                current.clear()
                start = time.perf_counter()
                net(images)
                current["total"] = time.perf_counter() - start
                if repeat:  # the first is the warm-up
                    runs.append(dict(current))
    finally:
        for handle in handles:
            handle.remove()
    best = {name: min(run.get(name, 0.0) for run in runs) for name in runs[0]}
    best["trunks"] = best.get("trunk/clip", 0.0) + best.get("trunk/dino", 0.0)
    fusion = sum(v for k, v in best.items() if k.startswith("fusion/proj"))
    best["fusion/interpolate_concat"] = max(best["encoder"] - best["trunks"] - fusion, 0.0)
    best["align"] = max(best["total"] - best["encoder"] - best["decoder"], 0.0)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--net", default="hybrid_rn50_vitb14")
    parser.add_argument("--height", type=int, default=192)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: its default)")
    parser.add_argument("--out", default="bench/results/hybrid_profile.json")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    net = create_depth_net(args.net).for_inference().eval()
    images = torch.rand(1, 3, args.height, args.width)
    seconds = profile(net, images, args.repeats)
    result = {
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "cpus": torch.get_num_threads(),
        "torch": torch.__version__,
        "net": args.net,
        "size": f"{args.width}x{args.height}",
        "repeats": args.repeats,
        "seconds": {k: round(v, 4) for k, v in sorted(seconds.items())},
        "ratio_to_trunks": round(seconds["total"] / seconds["trunks"], 3),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    width = max(map(len, seconds))
    for name, value in sorted(seconds.items()):
        share = value / seconds["total"]
        print(f"{name:{width}}  {value * 1000:8.1f} ms  {share:6.1%}")
    print(f"whole forward / trunks: {result['ratio_to_trunks']:.2f}x  -> {out}")


if __name__ == "__main__":
    main()
