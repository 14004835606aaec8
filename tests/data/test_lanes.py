"""Tests of the lane-patch rows, the lane-patch dataset of stage 1 and its collate function."""

from __future__ import annotations

import math
import random
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from hybriddepth.data.lanes import LanePatchDataset, collate_lane_patches, patch_rows
from hybriddepth.data.tusimple import write_tusimple_labels
from hybriddepth.errors import ConfigError, DataError

# Images 64 x 32 resized to 32 x 16: x -> (x + 0.5) / 2 - 0.5 = x / 2 - 0.25, and the same for y.
ORIG_W, ORIG_H = 64, 32
OUT_W, OUT_H = 32, 16
ROWS = [1 + 3 * k for k in range(10)]  # 1, 4, ..., 28
ABSENT = -2

# Lane A: visible on all 10 rows; patch rows for n = 10, N = 7 are [0, 2, 4, 6, 7, 8, 9].
LANE_A = [20 + 2 * k for k in range(10)]
DEPTHS_A = [50 - 4 * k for k in range(10)]
# Lane B: absent on rows 0, 5 and 9, so exactly 7 visible rows: every one is a patch.
LANE_B = [ABSENT if k in (0, 5, 9) else 60 - 3 * k for k in range(10)]
DEPTHS_B = [0 if k in (0, 5, 9) else 30 - 2 * k for k in range(10)]
# Lane C: 6 visible rows, too few for 7 patches.
LANE_C = [ABSENT] * 4 + [5 + k for k in range(6)]
DEPTHS_C = [0] * 4 + [10 - k for k in range(6)]

# Resized (x, y) of the patches of lanes A and B, top to bottom.
POINTS_A = [
    [9.75, 0.25],
    [11.75, 3.25],
    [13.75, 6.25],
    [15.75, 9.25],
    [16.75, 10.75],
    [17.75, 12.25],
    [18.75, 13.75],
]
PATCH_DEPTHS_A = [50, 42, 34, 26, 22, 18, 14]
POINTS_B = [
    [28.25, 1.75],
    [26.75, 3.25],
    [25.25, 4.75],
    [23.75, 6.25],
    [20.75, 9.25],
    [19.25, 10.75],
    [17.75, 12.25],
]
PATCH_DEPTHS_B = [28, 26, 24, 22, 18, 16, 14]


def _save_image(root: Path, name: str, seed: int = 0) -> np.ndarray:
    pixels = np.random.default_rng(seed).integers(0, 256, (ORIG_H, ORIG_W, 3), dtype=np.uint8)
    Image.fromarray(pixels).save(root / name)
    return pixels


def _label(raw_file: str, lanes: list[list[float]], depths: list[list[float]] | None) -> dict:
    label = {"raw_file": raw_file, "h_samples": ROWS, "lanes": lanes}
    if depths is not None:
        label["depths"] = depths
    return label


def _labels(with_depths: bool = True) -> list[dict]:
    """a.png: lanes A, C and B (C unusable); b.png: lane C only (left out); c.png: lane A."""

    def depths(*lanes):
        return list(lanes) if with_depths else None

    return [
        _label("a.png", [LANE_A, LANE_C, LANE_B], depths(DEPTHS_A, DEPTHS_C, DEPTHS_B)),
        _label("b.png", [LANE_C], depths(DEPTHS_C)),
        _label("c.png", [LANE_A], depths(DEPTHS_A)),
    ]


def _dataset(root: Path, labels: list[dict] | None = None, **kwargs) -> LanePatchDataset:
    labels = _labels() if labels is None else labels
    for seed, label in enumerate(labels):
        if not (root / label["raw_file"]).exists():
            _save_image(root, label["raw_file"], seed)
    write_tusimple_labels(root / "labels.json", labels)
    return LanePatchDataset(root, "labels.json", height=OUT_H, width=OUT_W, **kwargs)


# --- patch_rows ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("num_rows", "expected"),
    [
        (7, [0, 1, 2, 3, 4, 5, 6]),
        (14, [0, 2, 4, 6, 8, 10, 12]),
        (10, [0, 2, 4, 6, 7, 8, 9]),  # runs [0, 1] [2, 3] [4, 5] [6] [7] [8] [9]
        (20, [1, 4, 7, 10, 13, 16, 18]),  # six runs of 3, then [18, 19]
    ],
)
def test_patch_rows_take_the_middle_of_each_run(num_rows, expected):
    rows = patch_rows(num_rows, 7)
    assert rows.tolist() == expected
    assert np.issubdtype(rows.dtype, np.integer)


def test_random_patch_rows_stay_in_their_runs_and_cover_them():
    runs = [[0, 1], [2, 3], [4, 5], [6], [7], [8], [9]]
    rng = random.Random(0)
    picked = [set() for _ in runs]
    for _ in range(200):
        rows = patch_rows(10, 7, rng)
        assert (np.diff(rows) > 0).all()
        for patch, (row, run) in enumerate(zip(rows.tolist(), runs, strict=True)):
            assert row in run
            picked[patch].add(row)
    assert [sorted(rows) for rows in picked] == runs


def test_random_patch_rows_follow_the_generator():
    first = [patch_rows(30, 7, random.Random(5)).tolist() for _ in range(2)]
    assert first[0] == first[1]


def test_patch_rows_need_as_many_rows_as_patches():
    with pytest.raises(ValueError, match="6 rows cannot hold 7 patches"):
        patch_rows(6, 7)


@pytest.mark.parametrize(
    ("num_rows", "expected"),
    [
        (7, [0, 1, 2, 3, 4, 5, 6]),  # interval 6 // 6 = 1
        (8, [0, 1, 2, 3, 4, 5, 6]),  # 7 // 6 = 1: the last row is never taken
        (13, [0, 2, 4, 6, 8, 10, 12]),  # 12 // 6 = 2
        (56, [0, 9, 18, 27, 36, 45, 54]),  # 55 // 6 = 9
    ],
)
def test_authors_patch_rows_are_multiples_of_their_interval(num_rows, expected):
    """The authors' rows (modules/DepthCLIP_dino.py:743-757): interval = (n - 1) // (7 - 1),
    patch j on visible row j * interval from the top, whatever the generator."""
    assert [j * ((num_rows - 1) // 6) for j in range(7)] == expected
    assert patch_rows(num_rows, 7, rule="authors").tolist() == expected
    for seed in range(5):
        assert patch_rows(num_rows, 7, random.Random(seed), rule="authors").tolist() == expected


# --- LanePatchDataset ---------------------------------------------------------------------------


def test_short_lanes_and_images_without_usable_lanes_are_left_out(tmp_path: Path) -> None:
    dataset = _dataset(tmp_path)

    assert len(dataset) == 2  # b.png has only the 6-row lane
    assert dataset.num_lanes == 3
    assert dataset[0]["points"].shape == (2, 7, 2)  # lanes A and B of a.png; C skipped
    assert dataset[1]["points"].shape == (1, 7, 2)
    assert [dataset[i]["index"] for i in range(2)] == [0, 1]


def test_no_usable_lane_anywhere_raises_naming_the_root(tmp_path: Path) -> None:
    labels = [_label("a.png", [LANE_C], None), _label("b.png", [LANE_B], None)]

    with pytest.raises(DataError, match="none of the 2 labelled images") as info:
        _dataset(tmp_path, labels, num_patches=8)

    assert str(tmp_path) in str(info.value)


def test_fewer_than_two_patches_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="num_patches=1"):
        _dataset(tmp_path, num_patches=1)


def test_points_and_depths_are_resized_and_ordered_top_to_bottom(tmp_path: Path) -> None:
    dataset = _dataset(tmp_path)

    sample = dataset[0]

    assert sample["points"].dtype == torch.float32 and sample["depths"].dtype == torch.float32
    torch.testing.assert_close(
        sample["points"], torch.tensor([POINTS_A, POINTS_B]), rtol=0, atol=1e-6
    )
    torch.testing.assert_close(
        sample["depths"], torch.tensor([PATCH_DEPTHS_A, PATCH_DEPTHS_B], dtype=torch.float32)
    )
    assert (sample["points"][..., 1].diff(dim=1) > 0).all()  # patch 0 is the top one
    assert dataset.has_depth


def test_rows_listed_bottom_up_give_the_same_patches(tmp_path: Path) -> None:
    label = {
        "raw_file": "a.png",
        "h_samples": ROWS[::-1],
        "lanes": [LANE_A[::-1], LANE_B[::-1]],
        "depths": [DEPTHS_A[::-1], DEPTHS_B[::-1]],
    }
    sample = _dataset(tmp_path, [label])[0]

    torch.testing.assert_close(
        sample["points"], torch.tensor([POINTS_A, POINTS_B]), rtol=0, atol=1e-6
    )
    torch.testing.assert_close(
        sample["depths"], torch.tensor([PATCH_DEPTHS_A, PATCH_DEPTHS_B], dtype=torch.float32)
    )


def test_labels_without_depths_give_nan_depths(tmp_path: Path) -> None:
    dataset = _dataset(tmp_path, _labels(with_depths=False))

    sample = dataset[0]

    assert sample["depths"].shape == (2, 7)
    assert torch.isnan(sample["depths"]).all()
    assert not dataset.has_depth
    torch.testing.assert_close(
        sample["points"], torch.tensor([POINTS_A, POINTS_B]), rtol=0, atol=1e-6
    )


def test_eval_views_are_the_image_and_a_fixed_jitter(tmp_path: Path) -> None:
    dataset = _dataset(tmp_path)
    resized = Image.open(tmp_path / "c.png").resize((OUT_W, OUT_H), Image.Resampling.BILINEAR)
    expected = torch.from_numpy(np.asarray(resized, dtype=np.float32) / 255).permute(2, 0, 1)

    first, again = dataset[1], dataset[1]

    views = first["views"]
    assert views.shape == (2, 3, OUT_H, OUT_W) and views.dtype == torch.float32
    assert torch.equal(views[0], expected)
    assert not torch.allclose(views[1], views[0], atol=1e-3)
    assert 0 <= views[1].min() and views[1].max() <= 1
    for key in ("views", "points", "depths"):
        assert torch.equal(first[key], again[key]), key


def test_training_flip_mirrors_the_image_and_the_points(tmp_path: Path) -> None:
    # A grey image, dark on the left and bright on the right: the colour jitter (brightness,
    # contrast, saturation, hue) keeps grey pixels grey and their order, so the sides tell a flip.
    pixels = np.full((ORIG_H, ORIG_W, 3), 50, dtype=np.uint8)
    pixels[:, ORIG_W // 2 :] = 200
    Image.fromarray(pixels).save(tmp_path / "a.png")
    labels = [_label("a.png", [LANE_B], [DEPTHS_B])]  # 7 rows: the patch rows are fixed

    for flip_prob, flipped in ((1.0, True), (0.0, False)):
        sample = _dataset(tmp_path, labels, is_train=True, flip_prob=flip_prob)[0]
        left = sample["views"][..., : OUT_W // 2].mean(dim=(1, 2, 3))
        right = sample["views"][..., OUT_W // 2 :].mean(dim=(1, 2, 3))
        assert ((left > right) if flipped else (left < right)).all()
        expected = torch.tensor(POINTS_B)
        if flipped:
            expected[:, 0] = OUT_W - 1 - expected[:, 0]
        torch.testing.assert_close(sample["points"][0], expected, rtol=0, atol=1e-6)
        torch.testing.assert_close(
            sample["depths"][0], torch.tensor(PATCH_DEPTHS_B, dtype=torch.float32)
        )


def test_training_views_are_two_different_jitters(tmp_path: Path) -> None:
    dataset = _dataset(tmp_path, is_train=True, flip_prob=0.0)

    views = dataset[1]["views"]

    assert views.shape == (2, 3, OUT_H, OUT_W)
    assert not torch.allclose(views[0], views[1], atol=1e-3)
    assert 0 <= views.min() and views.max() <= 1


def test_training_rows_are_random_within_their_runs(tmp_path: Path) -> None:
    dataset = _dataset(tmp_path, is_train=True, flip_prob=0.0)
    runs = [[0, 1], [2, 3], [4, 5], [6], [7], [8], [9]]  # lane A: 10 visible rows
    allowed = [{ROWS[k] / 2 - 0.25 for k in run} for run in runs]
    seen = [set() for _ in runs]

    for _ in range(40):
        ys = dataset[1]["points"][0, :, 1].tolist()
        for patch, y in enumerate(ys):
            assert any(math.isclose(y, a, abs_tol=1e-6) for a in allowed[patch]), (patch, y)
            seen[patch].add(round(y, 4))

    assert [len(s) for s in seen] == [len(run) for run in runs]


def test_authors_rows_are_fixed_when_training_too(tmp_path: Path) -> None:
    """rows="authors": lane A's 10 visible rows give rows 0..6 (interval 9 // 6 = 1) on every
    draw, training included (the authors have no random rows: DepthCLIP_dino.py:746-755)."""
    dataset = _dataset(tmp_path, is_train=True, flip_prob=0.0, rows="authors")
    expected = torch.tensor([[LANE_A[k] / 2 - 0.25, ROWS[k] / 2 - 0.25] for k in range(7)])

    for _ in range(20):
        sample = dataset[1]  # c.png: lane A
        torch.testing.assert_close(sample["points"][0], expected, rtol=0, atol=1e-6)
        torch.testing.assert_close(
            sample["depths"][0], torch.tensor(DEPTHS_A[:7], dtype=torch.float32)
        )


def test_authors_rows_and_scaling_of_a_13_row_lane(tmp_path: Path) -> None:
    """13 visible rows: rows 0, 2, ..., 12 (12 // 6 = 2); with point_scaling="authors" the
    points are the labels times the height ratio 16 / 32 (datasets/dataloader.py:224,
    DepthCLIP_dino.py:769-770), no half-pixel shift."""
    h_samples = [1 + 2 * k for k in range(13)]
    lane = [5 + 4 * k for k in range(13)]
    label = {"raw_file": "a.png", "h_samples": h_samples, "lanes": [lane]}
    dataset = _dataset(
        tmp_path, [label], is_train=True, flip_prob=0.0, rows="authors", point_scaling="authors"
    )
    expected = torch.tensor([[lane[k] * 0.5, h_samples[k] * 0.5] for k in range(0, 13, 2)])

    for _ in range(5):
        torch.testing.assert_close(dataset[0]["points"][0], expected, rtol=0, atol=1e-6)


def test_unknown_patch_rows_rule_is_a_config_error(tmp_path: Path) -> None:
    """Only "runs" (ours) and "authors" exist; another name stops the dataset, naming the key."""
    with pytest.raises(ConfigError, match=r"data\.patch_rows='middle'"):
        _dataset(tmp_path, rows="middle")


@pytest.mark.parametrize("point_scaling", ["authors", "centres"])
def test_training_flip_mirrors_points_about_the_convention_s_axis(
    tmp_path: Path, point_scaling: str
) -> None:
    """A horizontal flip maps the authors' corner-based x to W - x (the cell int(x / 14) to its
    mirror), pixel centres to W - 1 - x; the authors themselves never flip (utils/utils.py:
    401-402)."""
    labels = [_label("a.png", [LANE_B], [DEPTHS_B])]  # 7 rows: the patch rows are fixed
    plain = _dataset(tmp_path, labels, is_train=True, flip_prob=0.0, point_scaling=point_scaling)
    flipped = _dataset(tmp_path, labels, is_train=True, flip_prob=1.0, point_scaling=point_scaling)
    visible = [k for k in range(10) if LANE_B[k] != ABSENT]
    if point_scaling == "authors":
        points = [[LANE_B[k] * 0.5, ROWS[k] * 0.5] for k in visible]
        mirrored = [[OUT_W - x, y] for x, y in points]
    else:
        points = POINTS_B
        mirrored = [[OUT_W - 1 - x, y] for x, y in points]

    torch.testing.assert_close(plain[0]["points"][0], torch.tensor(points), rtol=0, atol=1e-6)
    torch.testing.assert_close(flipped[0]["points"][0], torch.tensor(mirrored), rtol=0, atol=1e-6)


# --- collate_lane_patches -----------------------------------------------------------------------


def test_collate_concatenates_lanes_and_maps_them_to_their_images(tmp_path: Path) -> None:
    dataset = _dataset(tmp_path)

    batch = collate_lane_patches([dataset[1], dataset[0]])

    assert batch["views"].shape == (2, 2, 3, OUT_H, OUT_W)
    assert batch["points"].shape == (3, 7, 2)
    assert batch["depths"].shape == (3, 7)
    assert batch["lane_image"].dtype == torch.int64
    assert batch["lane_image"].tolist() == [0, 1, 1]
    assert batch["index"].tolist() == [1, 0]
    torch.testing.assert_close(
        batch["points"], torch.tensor([POINTS_A, POINTS_A, POINTS_B]), rtol=0, atol=1e-6
    )
    torch.testing.assert_close(
        batch["depths"],
        torch.tensor([PATCH_DEPTHS_A, PATCH_DEPTHS_A, PATCH_DEPTHS_B], dtype=torch.float32),
    )
    assert torch.equal(batch["views"][1], dataset[0]["views"])
