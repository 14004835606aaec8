"""CenterPoint's head as BEVDet-R50 configures it: per task a class heatmap and the box
regression (offset 2, height 1, log size 3, sin/cos yaw 2, velocity 2) at every BEV cell; targets
with Gaussian peaks, the Gaussian focal loss and a weighted L1; decoding by top-k and rotated
("scale") NMS in the bird's-eye view.

Boxes are rows (x, y, z, w, l, h, yaw, vx, vy) in the ego frame: centre (m), width across and
length along the heading, height, yaw of the heading from +x towards +y, velocity (m/s).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from hybriddepth.bev.lss import BEVGrid

BOX_DIMS = 9  # x, y, z, w, l, h, yaw, vx, vy
HEADS = {"reg": 2, "height": 1, "dim": 3, "rot": 2, "vel": 2}  # the regression maps, in order
# BEVDet's code weights: velocity at 0.2, the rest 1
CODE_WEIGHTS = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)
NUSCENES_CLASSES = (
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "barrier",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
)
# BEVDet-R50's scale-NMS: each class's footprints scaled by this for the IoU
NMS_RESCALE = dict(
    zip(NUSCENES_CLASSES, (1.0, 0.7, 0.7, 0.4, 0.55, 1.1, 1.0, 1.0, 1.5, 3.5), strict=True)
)


@dataclass(frozen=True)
class HeadConfig:
    """The head's settings (BEVDet-R50's ``pts_bbox_head``; tasks group the classes)."""

    tasks: tuple[tuple[str, ...], ...] = (NUSCENES_CLASSES,)  # BEVDet-R50's: one task of all
    min_overlap: float = 0.1  # of the Gaussian's radius
    min_radius: int = 2
    max_objects: int = 500  # per sample
    loss_bbox_weight: float = 0.25
    score_threshold: float = 0.1
    top_k: int = 500  # candidates decoded per task
    post_max: int = 500  # boxes kept per sample after NMS (the devkit takes at most 500)
    nms_threshold: float = 0.2  # BEV IoU
    nms_rescale: dict[str, float] = field(default_factory=lambda: dict(NMS_RESCALE))
    post_center_range: tuple[float, ...] = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)

    @property
    def classes(self) -> list[str]:
        return [c for task in self.tasks for c in task]


def gaussian_radius(length: float, width: float, min_overlap: float) -> float:
    """CornerNet's radius: the smallest of the three corner-shift cases keeping IoU >=
    ``min_overlap`` for a box of ``length`` x ``width`` cells."""
    b1 = length + width
    c1 = width * length * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + math.sqrt(b1**2 - 4 * c1)) / 2
    b2 = 2 * (length + width)
    c2 = (1 - min_overlap) * width * length
    r2 = (b2 + math.sqrt(b2**2 - 16 * c2)) / 2
    a3 = 4 * min_overlap
    b3 = -2 * min_overlap * (length + width)
    c3 = (min_overlap - 1) * width * length
    r3 = (b3 + math.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return min(r1, r2, r3)


def draw_gaussian(heatmap: Tensor, centre: tuple[int, int], radius: int) -> None:
    """Max of ``heatmap`` (H, W) and a Gaussian of sigma (2 radius + 1) / 6 peaking at 1 at the
    integer cell ``centre`` (x, y), within radius, in place."""
    diameter = 2 * radius + 1
    sigma = diameter / 6
    offsets = torch.arange(-radius, radius + 1, dtype=heatmap.dtype, device=heatmap.device)
    gaussian = torch.exp(-(offsets[None] ** 2 + offsets[:, None] ** 2) / (2 * sigma**2))
    gaussian[gaussian < torch.finfo(gaussian.dtype).eps * gaussian.max()] = 0
    x, y = centre
    height, width = heatmap.shape
    left, right = min(x, radius), min(width - x, radius + 1)
    top, bottom = min(y, radius), min(height - y, radius + 1)
    window = heatmap[y - top : y + bottom, x - left : x + right]
    patch = gaussian[radius - top : radius + bottom, radius - left : radius + right]
    torch.maximum(window, patch, out=window)


class SeparateHead(nn.Module):
    """One task's maps: each a 3x3 conv + BN + ReLU then a 3x3 conv to its channels."""

    def __init__(self, channels: int, num_classes: int, head_channels: int = 64):
        super().__init__()
        outputs = {**HEADS, "heatmap": num_classes}
        self.heads = nn.ModuleDict(
            {
                name: nn.Sequential(
                    nn.Conv2d(channels, head_channels, 3, padding=1, bias=False),
                    nn.BatchNorm2d(head_channels),
                    nn.ReLU(inplace=True),
                    nn.Conv2d(head_channels, out, 3, padding=1),
                )
                for name, out in outputs.items()
            }
        )
        self.heads["heatmap"][-1].bias.data.fill_(-2.19)  # CenterPoint's prior of 0.1

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        return {name: head(x) for name, head in self.heads.items()}


class CenterHead(nn.Module):
    """The shared 3x3 conv (to 64) and a ``SeparateHead`` per task."""

    def __init__(self, in_channels: int, config: HeadConfig, shared_channels: int = 64):
        super().__init__()
        self.config = config
        self.shared = nn.Sequential(
            nn.Conv2d(in_channels, shared_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(shared_channels),
            nn.ReLU(inplace=True),
        )
        self.tasks = nn.ModuleList(
            SeparateHead(shared_channels, len(task)) for task in config.tasks
        )

    def forward(self, bev: Tensor) -> list[dict[str, Tensor]]:
        x = self.shared(bev)
        return [task(x) for task in self.tasks]


@dataclass
class Targets:
    """One task's targets for a batch: heatmaps (B, K, H, W), box codes (B, M, 10), flat cell
    indices (B, M) and which of the M slots hold a box (B, M)."""

    heatmap: Tensor
    boxes: Tensor
    index: Tensor
    mask: Tensor


def encode_targets(
    boxes: Sequence[Tensor], labels: Sequence[Sequence[str]], grid: BEVGrid, config: HeadConfig
) -> list[Targets]:
    """Per task, the targets of a batch's boxes ((n, 9) each) and class names (see module)."""
    nx, ny, _ = grid.size
    out = []
    for task in config.tasks:
        heatmaps = torch.zeros(len(boxes), len(task), ny, nx)
        codes = torch.zeros(len(boxes), config.max_objects, 10)
        index = torch.zeros(len(boxes), config.max_objects, dtype=torch.long)
        mask = torch.zeros(len(boxes), config.max_objects, dtype=torch.bool)
        for b, (sample, names) in enumerate(zip(boxes, labels, strict=True)):
            slot = 0
            for box, name in zip(sample.tolist(), names, strict=True):
                if name not in task or slot == config.max_objects:
                    continue
                x, y, z, w, length, h, yaw, vx, vy = box
                cx, cy = (x - grid.x[0]) / grid.x[2], (y - grid.y[0]) / grid.y[2]
                ix, iy = math.floor(cx), math.floor(cy)
                if not (0 <= ix < nx and 0 <= iy < ny) or w <= 0 or length <= 0:
                    continue
                radius = gaussian_radius(length / grid.y[2], w / grid.x[2], config.min_overlap)
                draw_gaussian(
                    heatmaps[b, task.index(name)], (ix, iy), max(config.min_radius, int(radius))
                )
                sizes = [math.log(w), math.log(length), math.log(h)]
                code = [cx - ix, cy - iy, z, *sizes, math.sin(yaw), math.cos(yaw), vx, vy]
                codes[b, slot] = torch.tensor(code)
                index[b, slot], mask[b, slot] = iy * nx + ix, True
                slot += 1
        out.append(Targets(heatmaps, codes, index, mask))
    return out


def gaussian_focal_loss(
    logits: Tensor, target: Tensor, alpha: float = 2.0, gamma: float = 4.0
) -> Tensor:
    """CenterNet's focal loss summed over cells: positives where ``target`` is 1, negatives
    down-weighted by (1 - target)^gamma near the peaks."""
    pred = logits.float().sigmoid().clamp(1e-4, 1 - 1e-4)  # in fp32: 1 - 1e-4 is 1 in half
    positive = target.eq(1).float()
    pos_loss = -torch.log(pred) * (1 - pred).pow(alpha) * positive
    neg_loss = -torch.log(1 - pred) * pred.pow(alpha) * (1 - target).pow(gamma) * (1 - positive)
    return pos_loss.sum() + neg_loss.sum()


def _codes(maps: dict[str, Tensor]) -> Tensor:
    """(B, 10, H, W) regression maps in the box code's order."""
    return torch.cat([maps[name] for name in HEADS], 1)


def head_loss(
    outputs: list[dict[str, Tensor]], targets: list[Targets], config: HeadConfig
) -> dict[str, Tensor]:
    """Per task the heatmap focal loss over its peak count (at least 1) and the weighted L1 of
    the boxes over their count, as mmdet3d's CenterHead."""
    losses = {}
    weights = torch.tensor(CODE_WEIGHTS)
    for t, (maps, target) in enumerate(zip(outputs, targets, strict=True)):
        peaks = target.heatmap.eq(1).sum().clamp(min=1).float()
        count = target.mask.sum().float()
        heatmap = target.heatmap.to(maps["heatmap"].device)
        losses[f"task{t}.heatmap"] = gaussian_focal_loss(maps["heatmap"], heatmap) / peaks
        codes = _codes(maps).float().flatten(2).transpose(1, 2)  # (B, H*W, 10)
        predicted = codes.gather(1, target.index.to(codes.device)[..., None].expand(-1, -1, 10))
        mask = target.mask.to(codes.device)[..., None].float()
        error = (predicted - target.boxes.to(codes)).abs() * weights.to(codes) * mask
        losses[f"task{t}.bbox"] = config.loss_bbox_weight * error.sum() / (count + 1e-4)
    return losses


def decode(outputs: list[dict[str, Tensor]], grid: BEVGrid, config: HeadConfig) -> list[dict]:
    """Per sample, the boxes (n, 9), scores (n,) and class names after top-k, the score and
    range filters and rotated NMS per class (sizes rescaled by ``nms_rescale`` for the IoU),
    the ``post_max`` best, best first."""
    batch = outputs[0]["heatmap"].shape[0]
    found: list[dict] = [{"boxes": [], "scores": [], "labels": []} for _ in range(batch)]
    device = outputs[0]["heatmap"].device
    low, high = torch.tensor(config.post_center_range, device=device).view(2, 3)
    for task, maps in zip(config.tasks, outputs, strict=True):
        heat = maps["heatmap"].sigmoid()
        _, classes, height, width = heat.shape
        codes = _codes(maps)
        scores, flat = heat.flatten(1).topk(min(config.top_k, heat[0].numel()))
        cls, cell = flat // (height * width), flat % (height * width)
        ys, xs = (cell // width).float(), (cell % width).float()
        for b in range(batch):
            c = codes[b].flatten(1)[:, cell[b]].T  # (k, 10)
            x = (xs[b] + c[:, 0]) * grid.x[2] + grid.x[0]
            y = (ys[b] + c[:, 1]) * grid.y[2] + grid.y[0]
            yaw = torch.atan2(c[:, 6], c[:, 7])
            boxes = torch.stack([x, y, c[:, 2], *c[:, 3:6].exp().T, yaw, c[:, 8], c[:, 9]], 1)
            keep = (
                (scores[b] > config.score_threshold)
                & (boxes[:, :3] >= low).all(1)
                & (boxes[:, :3] <= high).all(1)
            )
            for k in range(classes):
                chosen = keep & (cls[b] == k)
                name = task[k]
                rescale = config.nms_rescale.get(name, 1.0)
                kept = rotated_nms(boxes[chosen], scores[b][chosen], config.nms_threshold, rescale)
                found[b]["boxes"].append(boxes[chosen][kept])
                found[b]["scores"].append(scores[b][chosen][kept])
                found[b]["labels"] += [name] * len(kept)
    return [_best(f, config.post_max) for f in found]


def _best(found: dict, limit: int) -> dict:
    """One sample's boxes of every task and class, the ``limit`` best by score."""
    if not found["boxes"]:
        return {"boxes": torch.zeros(0, BOX_DIMS), "scores": torch.zeros(0), "labels": []}
    boxes, scores = torch.cat(found["boxes"]), torch.cat(found["scores"])
    order = scores.argsort(descending=True)[:limit]
    labels = [found["labels"][i] for i in order.tolist()]
    return {"boxes": boxes[order], "scores": scores[order], "labels": labels}


_NMS_CHUNK = 16384  # box pairs intersected at once (about 10 MB of float64 each)


def footprints(boxes: Tensor, scale: float = 1.0) -> Tensor:
    """The (n, 4, 2) corners, counter-clockwise, of boxes' bird's-eye footprints (x, y, w, l,
    yaw), sizes times ``scale``."""
    along = boxes.new_tensor([1.0, -1.0, -1.0, 1.0]) * boxes[:, 4:5] * (scale / 2)
    across = boxes.new_tensor([1.0, 1.0, -1.0, -1.0]) * boxes[:, 3:4] * (scale / 2)
    c, s = boxes[:, 6:7].cos(), boxes[:, 6:7].sin()
    return torch.stack(
        [boxes[:, 0:1] + c * along - s * across, boxes[:, 1:2] + s * along + c * across], -1
    )


def _cross(a: Tensor, b: Tensor) -> Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _inside(points: Tensor, polygons: Tensor, eps: float = 1e-9) -> Tensor:
    """Whether each of (P, k, 2) points lies in (or on) its (P, 4, 2) counter-clockwise quad."""
    edges = polygons.roll(-1, 1) - polygons  # (P, 4, 2)
    offsets = points[:, :, None] - polygons[:, None]  # (P, k, 4, 2)
    return (_cross(edges[:, None], offsets) >= -eps).all(-1)


def _area(polygons: Tensor) -> Tensor:
    """Shoelace areas of (..., k, 2) polygons with their vertices in order."""
    return _cross(polygons, polygons.roll(-1, -2)).sum(-1).abs() / 2


def quad_intersection_area(a: Tensor, b: Tensor) -> Tensor:
    """Areas of the intersections of (P, 4, 2) convex quads ``a`` and ``b`` (corners
    counter-clockwise, as ``footprints`` gives them) pair by pair: the polygon of a's corners in
    b, b's in a and the edges' crossings, in angular order."""
    p, r = a[:, :, None], (a.roll(-1, 1) - a)[:, :, None]  # edge i of a: p + t r
    q, e = b[:, None], (b.roll(-1, 1) - b)[:, None]  # edge j of b: q + u e
    denominator = _cross(r, e)  # (P, 4, 4)
    parallel = denominator.abs() < 1e-12
    denominator = torch.where(parallel, torch.ones_like(denominator), denominator)
    t, u = _cross(q - p, e) / denominator, _cross(q - p, r) / denominator
    crossing = ~parallel & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    crossings = (p + t[..., None] * r).flatten(1, 2)  # (P, 16, 2)
    points = torch.cat([a, b, crossings], 1)  # (P, 24, 2)
    valid = torch.cat([_inside(a, b), _inside(b, a), crossing.flatten(1)], 1)
    count = valid.sum(1, keepdim=True)
    centre = (points * valid[..., None]).sum(1) / count.clamp(min=1)
    offsets = points - centre[:, None]
    angle = torch.atan2(offsets[..., 1], offsets[..., 0]).masked_fill(~valid, math.inf)
    order = angle.argsort(1)
    ordered = points.gather(1, order[..., None].expand(-1, -1, 2))
    kept = valid.gather(1, order)
    ordered = torch.where(kept[..., None], ordered, ordered[:, :1])  # the rest: repeats, area 0
    shared = torch.where(count[:, 0] >= 3, _area(ordered), torch.zeros_like(ordered[:, 0, 0]))
    return shared.minimum(_area(a)).minimum(_area(b))  # quads under the eps cover nothing


def rotated_nms(boxes: Tensor, scores: Tensor, threshold: float, scale: float = 1.0) -> Tensor:
    """Indices kept by greedy NMS on the BEV IoU of the footprints (sizes times ``scale``),
    highest score first. The IoU is computed, in float64, for the pairs whose circumscribed
    circles meet (``_NMS_CHUNK`` pairs at a time), the greedy pass then runs on the overlaps."""
    order = scores.argsort(descending=True)
    ranked = boxes[order].double()
    corners = footprints(ranked, scale)
    areas = _area(corners)
    radius = ranked[:, 3:5].norm(dim=1) * (scale / 2)
    reach = torch.cdist(ranked[:, :2], ranked[:, :2]) <= radius[:, None] + radius[None] + 1e-9
    first, second = torch.triu(reach, diagonal=1).nonzero(as_tuple=True)  # ranked first < second
    overlapping = []
    for start in range(0, len(first), _NMS_CHUNK):
        i, j = first[start : start + _NMS_CHUNK], second[start : start + _NMS_CHUNK]
        shared = quad_intersection_area(corners[i], corners[j])
        overlapping.append((shared / (areas[i] + areas[j] - shared).clamp(min=1e-12)) > threshold)
    over = torch.cat(overlapping) if overlapping else torch.zeros(0, dtype=torch.bool)
    suppressors = [[] for _ in range(len(order))]  # of each box, the better boxes it overlaps
    for i, j in zip(first[over].tolist(), second[over].tolist(), strict=True):
        suppressors[j].append(i)
    kept = [False] * len(order)
    for rank, better in enumerate(suppressors):
        kept[rank] = not any(kept[i] for i in better)
    return order[torch.tensor(kept, dtype=torch.bool)].cpu()
