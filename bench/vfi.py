"""Frame-interpolation speed: IFRNet-S and IFRNet-L per frame pair, and their training step,
at 640x192 (Mono-ViFI's size), written as JSON; with a Monodepth2-R18 training step at the same
size and batch for scale, all in one run.

- ``interpolate_ms``: the frame between a pair (batch 1, no gradients), median of ``--repeats``;
- ``flows_ms``: the flows and mask alone (what Mono-ViFI's fusion runs);
- ``train_step_ms``: one step of ``hybrid-depth train-vfi`` (VFI loss, backward, AdamW) on
  ``--batch`` random triplets cropped to 576x160, as Mono-ViFI trains;
- ``monodepth2_r18_step_ms``: one Monodepth2-R18 step (frames 0, -1, +1) at 640x192 and batch
  ``--batch`` (bench/train_step.py's), the reference the others are read against;
- ``monovifi_r18_step_ms``: one Mono-ViFI step of ``monovifi_r18`` (IFRNet-L's virtual frames,
  the fused depth, the affine views: 9 photometric terms) on the same batch.

Usage: python bench/vfi.py [--device cpu|cuda] [--batch 2] [--repeats 3] [--out bench/results/vfi.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import torch

from hybriddepth.checkpoint import VFI_FILE, NetworkCard, save_network
from hybriddepth.losses import vfi_loss
from hybriddepth.models import create_vfi_net
from inference import machine_name, median_seconds, synchroniser  # bench/, beside this script

HEIGHT, WIDTH, CROP = 192, 640, (160, 576)


def median_ms(fn, repeats: int, sync) -> float:
    return 1000 * median_seconds(fn, repeats, sync)


def measure(name: str, device: torch.device, batch: int, repeats: int, sync) -> dict:
    torch.manual_seed(0)
    net = create_vfi_net(name).to(device)
    pair = [torch.rand(1, 3, HEIGHT, WIDTH, device=device) for _ in range(2)]
    net.eval()
    with torch.no_grad():
        interpolate = median_ms(lambda: net(*pair), repeats, sync)
        flows = median_ms(lambda: net.flows(*pair), repeats, sync)
    net.train()
    frames = torch.rand(batch, 3, 3, *CROP, device=device)
    optimizer = torch.optim.AdamW(net.parameters(), lr=1e-4, weight_decay=1e-2)

    def step() -> None:
        before, middle, after = frames.unbind(1)
        out = net(before, after, 0.5)
        target = net.target_features(middle, out.mean)
        loss = vfi_loss(out.merged, middle, out.features, target)["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    return {
        "parameters_m": round(sum(p.numel() for p in net.parameters()) / 1e6, 2),
        "interpolate_ms": round(interpolate, 1),
        "flows_ms": round(flows, 1),
        "train_step_ms": round(median_ms(step, repeats, sync), 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default="bench/results/vfi.json")
    args = parser.parse_args()
    device = torch.device(args.device)
    sync = synchroniser(device)
    result = {
        "machine": machine_name(device),
        "size": f"{WIDTH}x{HEIGHT}",
        "batch": args.batch,
        "nets": {
            n: measure(n, device, args.batch, args.repeats, sync) for n in ("ifrnet_s", "ifrnet_l")
        },
    }
    from train_step import measure_step, world_batch  # bench/, beside this script

    batch = world_batch(args.batch, HEIGHT, WIDTH)
    random_weights = ["model.depth_args={pretrained: false}", "model.pose_args={pretrained: false}"]
    reference = measure_step("monodepth2_r18", random_weights, batch, device, args.repeats)
    result["monodepth2_r18_step_ms"] = round(1000 * reference["step_seconds_median"], 1)
    for row in result["nets"].values():
        row["train_step_vs_monodepth2_step"] = round(
            row["train_step_ms"] / result["monodepth2_r18_step_ms"], 2
        )
    with tempfile.TemporaryDirectory() as tmp:
        vfi = Path(tmp) / VFI_FILE
        save_network(
            vfi, create_vfi_net("ifrnet_l"), NetworkCard("vfi", "ifrnet_l", {}, HEIGHT, WIDTH)
        )
        monovifi = measure_step(
            "monovifi_r18", [*random_weights, f"vifi.vfi_from={vfi}"], batch, device, args.repeats
        )
    result["monovifi_r18_step_ms"] = round(1000 * monovifi["step_seconds_median"], 1)
    result["monovifi_step_vs_monodepth2_step"] = round(
        result["monovifi_r18_step_ms"] / result["monodepth2_r18_step_ms"], 2
    )
    print(json.dumps(result, indent=2))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
