"""BEV detection speed: BEVDet-R50 and BEVDet w/ Hybrid-depth at 6x256x704 against the tiny nets
at 6x64x176, per sample, and ``bev_pool`` at BEVDet-R50's size, in one run, written as JSON.

- ``inference_ms``: one sample (six cameras) to the head's maps, no gradients;
- ``train_step_ms``: one sample's CenterPoint losses (random boxes), backward and AdamW;
- ``bev_pool_ms``: summing the 6 x 59 x 16 x 44 frustum points' 64 features onto 128x128;
- ``nms_ms``: the rotated NMS of 500 candidates spread over the grid or clustered within 5 m,
  against greedy NMS on shapely's polygon IoU (the devkit's geometry library), same boxes.

Random weights (``pretrained`` off); median of ``--repeats`` after a warm-up.

Usage: python bench/bev.py [--device cpu|cuda] [--repeats 3] [--nets bevdet_r50_tiny,...]
    [--out bench/results/bev.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from hybriddepth.bev.centerhead import encode_targets, footprints, head_loss, rotated_nms
from hybriddepth.bev.lss import BEVGrid, bev_pool
from hybriddepth.bev.model import create_bev_net
from hybriddepth.data.synthetic import nuscenes as N
from inference import machine_name, median_seconds, synchroniser  # bench/, beside this script

NETS = ("bevdet_r50_tiny", "bevdet_hybrid_tiny", "bevdet_r50", "bevdet_hybrid")
OPTIONS = {"bevdet_r50": {"pretrained": False}}


def _sample(net, device):
    height, width = net.config.image_size
    cameras = list(N.CAMERAS)
    geometry = {
        "intrinsics": torch.stack(
            [torch.from_numpy(N.camera_intrinsics(c, width, height)) for c in cameras]
        )[None],
        "camera_to_ego": torch.stack([torch.from_numpy(N.sensor_to_ego(c)) for c in cameras])[None],
        "post_rotation": torch.eye(3).expand(1, 6, 3, 3),
        "post_translation": torch.zeros(1, 6, 3),
    }
    geometry = {k: v.float().to(device) for k, v in geometry.items()}
    boxes = torch.tensor([[8.0, 2.0, 0.8, 1.8, 4.5, 1.6, 0.3, 3.0, 0.0]] * 3)
    boxes[1, :2], boxes[2, :2] = torch.tensor([-12.0, 5.0]), torch.tensor([20.0, -9.0])
    return torch.rand(1, 6, 3, height, width, device=device), geometry, [boxes], [["car"] * 3]


def measure(name: str, device: torch.device, repeats: int, sync) -> dict:
    torch.manual_seed(0)
    net = create_bev_net(name, **OPTIONS.get(name, {})).to(device)
    images, geometry, boxes, labels = _sample(net, device)
    net.eval()
    with torch.no_grad():
        inference = median_seconds(lambda: net(images, geometry), repeats, sync)
    net.train()
    optimizer = torch.optim.AdamW(net.parameters(), lr=2e-4, weight_decay=1e-7)
    targets = encode_targets(boxes, labels, net.config.grid, net.config.head)

    def step() -> None:
        loss = sum(head_loss(net(images, geometry), targets, net.config.head).values())
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    return {
        "input": f"6x{images.shape[-2]}x{images.shape[-1]}",
        "parameters_m": round(sum(p.numel() for p in net.parameters()) / 1e6, 2),
        "inference_ms": round(1000 * inference, 1),
        "train_step_ms": round(1000 * median_seconds(step, repeats, sync), 1),
    }


def measure_bev_pool(device: torch.device, repeats: int, sync) -> float:
    grid = BEVGrid()
    points = torch.rand(1, 6, 59, 16, 44, 3, device=device) * 110 - 55
    points[..., 2] = points[..., 2] / 110 * 8 - 1
    features = torch.rand(1, 6, 59, 16, 44, 64, device=device)
    return round(1000 * median_seconds(lambda: bev_pool(features, points, grid), repeats, sync), 1)


def shapely_nms(boxes: torch.Tensor, scores: torch.Tensor, threshold: float) -> list[int]:
    from shapely.geometry import Polygon

    polygons = [Polygon(corners.tolist()) for corners in footprints(boxes.double())]
    kept: list[int] = []
    for i in scores.argsort(descending=True).tolist():
        p = polygons[i]
        if all(
            p.intersection(polygons[j]).area / p.union(polygons[j]).area <= threshold for j in kept
        ):
            kept.append(i)
    return kept


def measure_nms(repeats: int) -> dict:
    out = {}
    for layout, spread in (("spread", 100.0), ("clustered", 5.0)):
        g = torch.Generator().manual_seed(0)
        boxes = torch.zeros(500, 9)
        boxes[:, :2] = (torch.rand(500, 2, generator=g) - 0.5) * spread
        boxes[:, 3:5] = torch.rand(500, 2, generator=g) * torch.tensor([2.0, 4.0]) + 0.3
        boxes[:, 6] = (torch.rand(500, generator=g) - 0.5) * 6.3
        scores = torch.rand(500, generator=g)
        assert rotated_nms(boxes, scores, 0.2).tolist() == shapely_nms(boxes, scores, 0.2)
        ours = median_seconds(
            lambda b=boxes, s=scores: rotated_nms(b, s, 0.2), repeats, lambda: None
        )
        shapely = median_seconds(
            lambda b=boxes, s=scores: shapely_nms(b, s, 0.2), repeats, lambda: None
        )
        out[layout] = {
            "ours_ms": round(1000 * ours, 1),
            "shapely_ms": round(1000 * shapely, 1),
            "speed_up": round(shapely / ours, 1),
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--nets", default=",".join(NETS))
    parser.add_argument("--out", default="bench/results/bev.json")
    args = parser.parse_args()
    device = torch.device(args.device)
    sync = synchroniser(device)
    result = {
        "machine": machine_name(device),
        "per": "sample (six cameras)",
        "nets": {n: measure(n, device, args.repeats, sync) for n in args.nets.split(",")},
        "bev_pool_ms": measure_bev_pool(device, args.repeats, sync),
        "nms_ms": measure_nms(args.repeats),
    }
    nets = result["nets"]
    if {"bevdet_r50", "bevdet_hybrid"} <= set(nets):
        result["hybrid_vs_r50_inference"] = round(
            nets["bevdet_hybrid"]["inference_ms"] / nets["bevdet_r50"]["inference_ms"], 2
        )
    print(json.dumps(result, indent=2))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
