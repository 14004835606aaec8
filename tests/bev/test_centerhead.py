"""CenterPoint's targets, losses and decoding (BEVDet's head) against independent computations."""

from __future__ import annotations

import math

import pytest
import torch

from hybriddepth.bev.centerhead import (
    CenterHead,
    HeadConfig,
    decode,
    draw_gaussian,
    encode_targets,
    footprints,
    gaussian_focal_loss,
    gaussian_radius,
    head_loss,
    quad_intersection_area,
    rotated_nms,
)
from hybriddepth.bev.lss import BEVGrid

GRID = BEVGrid(x=(-16.0, 16.0, 0.8), y=(-12.0, 12.0, 0.8), z=(-5.0, 3.0, 8.0))  # 40 x 30
CONFIG = HeadConfig(tasks=(("car",), ("pedestrian",)))
BOXES = torch.tensor(
    [  # x, y, z, w, l, h, yaw, vx, vy
        [3.3, -2.1, 0.8, 1.8, 4.5, 1.6, 0.4, 5.0, 2.0],
        [-9.7, 6.5, 0.7, 1.7, 4.1, 1.5, -2.6, 0.0, 0.0],
        [12.1, 9.9, 0.9, 0.6, 0.5, 1.8, 1.3, 1.1, -0.3],
    ]
)
LABELS = ["car", "car", "pedestrian"]


def test_the_radius_is_the_smallest_root_of_cornernets_three_quadratics():
    length, width, overlap = 5.6, 2.25, 0.1
    roots = []
    for a, b, c in (
        (1, length + width, width * length * (1 - overlap) / (1 + overlap)),
        (4, 2 * (length + width), (1 - overlap) * width * length),
        (4 * overlap, -2 * overlap * (length + width), (overlap - 1) * width * length),
    ):
        roots.append((b + math.sqrt(b * b - 4 * a * c)) / 2)  # as their code writes it
    assert gaussian_radius(length, width, overlap) == pytest.approx(min(roots))


def test_the_gaussian_peaks_at_the_cell_and_is_cut_at_the_map_s_edges():
    heat = torch.zeros(6, 7)
    draw_gaussian(heat, (0, 5), 2)  # bottom-left corner
    sigma = 5 / 6
    for dy in range(-2, 1):
        for dx in range(0, 3):
            expected = math.exp(-(dx * dx + dy * dy) / (2 * sigma * sigma))
            assert heat[5 + dy, dx].item() == pytest.approx(expected, rel=1e-6)
    assert heat[5, 0] == 1 and heat[:3].sum() == 0 and heat[:, 3:].sum() == 0
    draw_gaussian(heat, (1, 5), 1)  # the max of the two, not the sum
    assert heat.max() == 1 and heat[5, 1] == 1


def test_targets_hold_each_box_at_its_cell_with_its_codes():
    car, pedestrian = encode_targets([BOXES], [LABELS], GRID, CONFIG)
    assert car.heatmap.shape == (1, 1, 30, 40) and car.mask.sum() == 2
    x, y = (3.3 + 16) / 0.8, (-2.1 + 12) / 0.8
    ix, iy = math.floor(x), math.floor(y)
    assert car.index[0, 0] == iy * 40 + ix and car.heatmap[0, 0, iy, ix] == 1
    expected = [x - ix, y - iy, 0.8, math.log(1.8), math.log(4.5), math.log(1.6)]
    expected += [math.sin(0.4), math.cos(0.4), 5.0, 2.0]
    torch.testing.assert_close(car.boxes[0, 0], torch.tensor(expected))
    assert pedestrian.mask.sum() == 1 and pedestrian.heatmap[0][0].eq(1).sum() == 1


def _perfect_outputs(targets):
    """Maps that say exactly the targets: a logit of +-12 for peaks and the rest, the codes
    at the boxes' cells."""
    outputs = []
    for t in targets:
        b, _, h, w = t.heatmap.shape
        maps = {"heatmap": torch.where(t.heatmap == 1, 12.0, -12.0)}
        codes = torch.zeros(b, h * w, 10)
        codes.scatter_(1, t.index[..., None].expand(-1, -1, 10), t.boxes * t.mask[..., None])
        codes = codes.transpose(1, 2).reshape(b, 10, h, w)
        for name, (lo, hi) in {
            "reg": (0, 2),
            "height": (2, 3),
            "dim": (3, 6),
            "rot": (6, 8),
            "vel": (8, 10),
        }.items():
            maps[name] = codes[:, lo:hi]
        outputs.append(maps)
    return outputs


def test_encoding_then_decoding_gives_the_boxes_back():
    targets = encode_targets([BOXES, BOXES[:1]], [LABELS, LABELS[:1]], GRID, CONFIG)
    found = decode(_perfect_outputs(targets), GRID, CONFIG)
    assert found[0]["labels"] == ["car", "car", "pedestrian"] and found[1]["labels"] == ["car"]
    order = found[0]["boxes"][:, 0].argsort(descending=True)
    expected = BOXES[[2, 0, 1]]
    torch.testing.assert_close(found[0]["boxes"][order], expected, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(found[1]["boxes"], BOXES[:1], rtol=1e-5, atol=1e-5)
    assert (found[0]["scores"] > 0.99).all()


def test_the_focal_loss_is_centernets_by_hand():
    logits = torch.tensor([[2.0, -1.0], [0.5, -3.0]])
    target = torch.tensor([[1.0, 0.3], [0.0, 1.0]])
    p = torch.sigmoid(logits).tolist()
    expected = -math.log(p[0][0]) * (1 - p[0][0]) ** 2 - math.log(p[1][1]) * (1 - p[1][1]) ** 2
    expected += (
        -math.log(1 - p[0][1]) * p[0][1] ** 2 * 0.7**4 - math.log(1 - p[1][0]) * p[1][0] ** 2
    )
    assert gaussian_focal_loss(logits, target).item() == pytest.approx(expected, rel=1e-5)


def test_the_box_loss_is_the_weighted_l1_at_the_boxes_cells_over_their_count():
    targets = encode_targets([BOXES], [LABELS], GRID, CONFIG)
    outputs = _perfect_outputs(targets)
    losses = head_loss(outputs, targets, CONFIG)
    assert losses["task0.bbox"].item() == pytest.approx(0.0, abs=1e-7)
    outputs[0]["vel"] = outputs[0]["vel"] + 1.0  # off by 1 m/s in both velocity channels
    outputs[0]["height"] = outputs[0]["height"] - 0.5
    losses = head_loss(outputs, targets, CONFIG)
    per_box = 0.2 * 1.0 * 2 + 0.5  # velocity weighted 0.2
    assert losses["task0.bbox"].item() == pytest.approx(0.25 * 2 * per_box / (2 + 1e-4), rel=1e-5)


def test_rotated_nms_drops_overlaps_above_the_threshold_only():
    boxes = torch.tensor(
        [
            [0.0, 0.0, 0, 2.0, 4.0, 1.5, 0.0, 0, 0],
            [0.3, 0.0, 0, 2.0, 4.0, 1.5, 0.1, 0, 0],  # IoU ~0.8 with the first
            [0.0, 0.0, 0, 2.0, 4.0, 1.5, math.pi / 2, 0, 0],  # crossed: IoU 4 / 12 = 0.33
            [8.0, 0.0, 0, 2.0, 4.0, 1.5, 0.0, 0, 0],
        ]
    )
    scores = torch.tensor([0.9, 0.95, 0.5, 0.2])
    assert rotated_nms(boxes, scores, 0.2).tolist() == [1, 3]
    assert rotated_nms(boxes, scores, 0.5).tolist() == [1, 2, 3]
    # scaled down to a tenth, the shifted box no longer overlaps the first one enough (0.14)
    assert rotated_nms(boxes, scores, 0.2, scale=0.1).tolist() == [1, 0, 3]


def _polygons(boxes: torch.Tensor, scale: float = 1.0) -> list:
    """Shapely's footprints, from the corners written out by hand."""
    from shapely.geometry import Polygon

    out = []
    for x, y, _, w, length, _, yaw, *_ in boxes.double().tolist():
        c, s = math.cos(yaw), math.sin(yaw)
        half = [
            (a * length * scale / 2, b * w * scale / 2)
            for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))
        ]
        out.append(Polygon([(x + c * a - s * b, y + s * a + c * b) for a, b in half]))
    return out


def _random_boxes(n: int, spread: float, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    boxes = torch.zeros(n, 9, dtype=torch.float64)
    boxes[:, :2] = (torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5) * spread
    boxes[:, 3:5] = torch.rand(n, 2, generator=g, dtype=torch.float64) * 4 + 0.05
    boxes[:, 6] = (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * 4 * math.pi
    return boxes


# Pairs by layout: the same box, one inside the other, disjoint, edges touching, corners
# touching, crossed, rotated copies, slivers, a corner through an edge.
LAYOUTS = {
    "same": ([0, 0, 0, 2, 4, 1, 0.3], [0, 0, 0, 2, 4, 1, 0.3]),
    "inside": ([1, 1, 0, 4, 6, 1, 0.2], [1.2, 0.9, 0, 1, 2, 1, 1.1]),
    "apart": ([0, 0, 0, 2, 4, 1, 0.0], [9, 0, 0, 2, 4, 1, 0.0]),
    "edges touch": ([0, 0, 0, 2, 4, 1, 0.0], [4, 0, 0, 2, 4, 1, 0.0]),
    "corners touch": ([0, 0, 0, 2, 4, 1, 0.0], [4, 2, 0, 2, 4, 1, 0.0]),
    "crossed": ([0, 0, 0, 2, 4, 1, 0.0], [0, 0, 0, 2, 4, 1, math.pi / 2]),
    "turned half": ([0, 0, 0, 2, 4, 1, 0.4], [0, 0, 0, 2, 4, 1, 0.4 + math.pi]),
    "sliver": ([0, 0, 0, 0.01, 5, 1, 0.7], [0.5, 0.2, 0, 3, 3, 1, -0.2]),
    "corner in an edge": ([0, 0, 0, 2, 2, 1, 0.0], [2.0, 0, 0, 2, 2, 1, math.pi / 4]),
    "a point in a box": ([0, 0, 0, 0, 0, 1, 0.0], [0.3, 0.1, 0, 2, 4, 1, 0.5]),
    "a speck in a box": ([0, 0, 0, 1e-10, 1e-10, 1, 0.0], [0.3, 0.1, 0, 2, 4, 1, 0.5]),
}


@pytest.mark.parametrize("layout", LAYOUTS)
def test_footprint_intersections_are_shapely_s_in_every_layout(layout):
    a, b = (torch.tensor([[*v, 0, 0]], dtype=torch.float64) for v in LAYOUTS[layout])
    (pa,), (pb,) = _polygons(a), _polygons(b)
    found = quad_intersection_area(footprints(a), footprints(b))
    assert found.item() == pytest.approx(pa.intersection(pb).area, abs=1e-9)


@pytest.mark.parametrize("spread", [3.0, 12.0])
def test_footprint_intersections_of_random_pairs_are_shapely_s(spread):
    a, b = _random_boxes(400, spread, 1), _random_boxes(400, spread, 2)
    found = quad_intersection_area(footprints(a), footprints(b))
    expected = [p.intersection(q).area for p, q in zip(_polygons(a), _polygons(b), strict=True)]
    assert (torch.tensor(expected) > 0).sum() > 20  # overlapping pairs among them
    torch.testing.assert_close(
        found, torch.tensor(expected, dtype=torch.float64), rtol=0, atol=1e-9
    )


@pytest.mark.parametrize("spread, scale", [(8.0, 1.0), (40.0, 1.0), (40.0, 1.5), (20.0, 0.4)])
def test_rotated_nms_keeps_what_greedy_nms_on_shapely_s_iou_keeps(spread, scale):
    boxes = _random_boxes(150, spread, 3).float()
    scores = torch.rand(150, generator=torch.Generator().manual_seed(4))
    polygons = _polygons(boxes, scale)
    kept: list[int] = []
    for i in scores.argsort(descending=True).tolist():
        p = polygons[i]
        if all(p.intersection(polygons[j]).area / p.union(polygons[j]).area <= 0.2 for j in kept):
            kept.append(i)
    assert 5 < len(kept) < 150
    assert rotated_nms(boxes, scores, 0.2, scale).tolist() == kept


def test_rotated_nms_of_no_boxes_keeps_none():
    assert rotated_nms(torch.zeros(0, 9), torch.zeros(0), 0.2).tolist() == []


def test_the_head_gives_each_task_its_maps_at_the_bev_size():
    head = CenterHead(256, CONFIG)
    outputs = head(torch.randn(2, 256, 30, 40))
    assert [o["heatmap"].shape[1] for o in outputs] == [1, 1]
    assert {k: v.shape[1] for k, v in outputs[0].items()} == {
        "reg": 2, "height": 1, "dim": 3, "rot": 2, "vel": 2, "heatmap": 1
    }  # fmt: skip


def test_the_heatmap_loss_is_over_the_peaks_and_the_box_loss_over_the_boxes():
    """Two cars in one cell make one peak (mmdet3d's normaliser) but two boxes."""
    twins = torch.tensor(
        [[3.3, -2.1, 0.8, 1.8, 4.5, 1.6, 0.4, 0, 0], [3.4, -2.0, 0.8, 1.8, 4.5, 1.6, 0.4, 0, 0]]
    )
    targets = encode_targets([twins], [["car", "car"]], GRID, CONFIG)
    assert targets[0].mask.sum() == 2 and targets[0].heatmap.eq(1).sum() == 1
    outputs = _perfect_outputs(targets)
    outputs[0]["heatmap"] = torch.zeros_like(outputs[0]["heatmap"])
    losses = head_loss(outputs, targets, CONFIG)
    expected = gaussian_focal_loss(outputs[0]["heatmap"], targets[0].heatmap).item()
    assert losses["task0.heatmap"].item() == pytest.approx(expected, rel=1e-6)


def test_the_focal_loss_stays_finite_in_half_precision():
    logits = torch.tensor([[12.0, -12.0]], dtype=torch.bfloat16)
    loss = gaussian_focal_loss(logits, torch.tensor([[1.0, 0.0]]))
    assert torch.isfinite(loss)


def test_decoding_keeps_the_best_post_max_boxes_of_a_sample():
    many = torch.zeros(30, 9)
    many[:, 0] = torch.linspace(-14, 14, 30)  # 30 cars 0.97 m apart along x, none overlapping
    many[:, 3:6] = torch.tensor([0.5, 0.5, 1.5])
    targets = encode_targets([many], [["car"] * 30], GRID, CONFIG)
    outputs = _perfect_outputs(targets)
    outputs[0]["heatmap"] = torch.where(
        targets[0].heatmap == 1, torch.linspace(1, 5, 40).expand(30, 40), -12.0
    )
    config = HeadConfig(tasks=CONFIG.tasks, post_max=7)
    found = decode(outputs, GRID, config)[0]
    assert len(found["labels"]) == 7
    assert (found["scores"][:-1] >= found["scores"][1:]).all()  # best first
    assert found["boxes"][:, 0].min() > 6.0  # the highest logits lie at the largest x
