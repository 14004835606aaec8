"""Tests of the TuSimple label reader/writer, dataset and collate function."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from hybriddepth.data.tusimple import (
    TuSimpleDataset,
    TuSimpleLabel,
    collate_lanes,
    read_tusimple_labels,
    write_tusimple_labels,
)
from hybriddepth.errors import ConfigError, DataError

# Odd sizes put the image centre on a pixel centre: (20, 10) here, (9.5, 4.5) after resizing.
ORIG_W, ORIG_H = 41, 21
OUT_W, OUT_H = 20, 10
ROWS = [2, 6, 10, 14, 18]


def _label(raw_file: str, lanes: list[list[float]], **extra) -> dict:
    return {"raw_file": raw_file, "h_samples": ROWS, "lanes": lanes, **extra}


def _save_image(root: Path, raw_file: str, size: tuple[int, int] = (ORIG_W, ORIG_H)) -> None:
    path = root / raw_file
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    pixels = rng.integers(0, 256, size=(size[1], size[0], 3), dtype=np.uint8)
    Image.fromarray(pixels).save(path)


def _dataset(root: Path, labels: list[dict], **kwargs) -> TuSimpleDataset:
    for label in labels:
        _save_image(root, label["raw_file"])
    write_tusimple_labels(root / "labels.json", labels)
    return TuSimpleDataset(root, "labels.json", height=OUT_H, width=OUT_W, **kwargs)


def test_write_then_read_round_trip(tmp_path: Path) -> None:
    labels = [
        _label("clips/a/1.jpg", [[1, 2, 3, 4, 5], [-2, -2, 7.5, 8, 9]], run_time=12),
        _label("clips/b/2.jpg", []),
    ]
    path = tmp_path / "labels.json"
    write_tusimple_labels(path, labels)

    read = read_tusimple_labels(path)

    assert len(path.read_text().splitlines()) == 2
    assert [label.raw_file for label in read] == ["clips/a/1.jpg", "clips/b/2.jpg"]
    assert read[0].h_samples == tuple(ROWS)
    assert read[0].lanes == ((1, 2, 3, 4, 5), (-2, -2, 7.5, 8, 9))
    assert read[1].lanes == ()
    assert (read[1].source, read[1].line) == (str(path), 2)


def test_write_accepts_numpy_values(tmp_path: Path) -> None:
    label = {
        "raw_file": "x.jpg",
        "h_samples": np.array(ROWS, dtype=np.int64),
        "lanes": [np.arange(5, dtype=np.float32)],
    }
    write_tusimple_labels(tmp_path / "labels.json", [label])

    assert read_tusimple_labels(tmp_path / "labels.json")[0].lanes == ((0, 1, 2, 3, 4),)


def test_blank_lines_are_skipped_and_line_numbers_kept(tmp_path: Path) -> None:
    path = tmp_path / "labels.json"
    path.write_text("\n" + json.dumps(_label("a.jpg", [])) + "\n   \n")

    (label,) = read_tusimple_labels(path)

    assert label.line == 2
    assert label.where == f"{path}:2"


def test_lane_points_drops_absent_rows_and_orders_top_to_bottom() -> None:
    label = TuSimpleLabel(
        raw_file="a.jpg",
        h_samples=(30, 10, 20, 40),
        lanes=((3.0, -2.0, 2.0, -5.0),),
        source="labels.json",
        line=1,
    )

    points = label.lane_points(0)

    assert points.dtype == np.float32
    np.testing.assert_array_equal(points, [[2.0, 20.0], [3.0, 30.0]])


def test_sample_image_shape_dtype_and_range(tmp_path: Path) -> None:
    dataset = _dataset(tmp_path, [_label("clips/a.jpg", [[1, 2, 3, 4, 5]])])

    sample = dataset[0]

    assert len(dataset) == 1
    assert sample["image"].shape == (3, OUT_H, OUT_W)
    assert sample["image"].dtype == torch.float32
    assert 0.0 <= sample["image"].min() and sample["image"].max() <= 1.0
    assert sample["image"].max() > 0.5
    assert (sample["raw_file"], sample["index"]) == ("clips/a.jpg", 0)


def test_lane_points_are_scaled_to_resized_pixel_centres(tmp_path: Path) -> None:
    centre_x, centre_y = (ORIG_W - 1) // 2, (ORIG_H - 1) // 2
    dataset = _dataset(tmp_path, [_label("a.png", [[0, -2, centre_x, -2, ORIG_W - 1]])])

    (lane,) = dataset[0]["lanes"]

    scale_x, scale_y = OUT_W / ORIG_W, OUT_H / ORIG_H
    expected = [
        [0.5 * scale_x - 0.5, (ROWS[0] + 0.5) * scale_y - 0.5],
        [(OUT_W - 1) / 2, (OUT_H - 1) / 2],
        [OUT_W - 0.5 - 0.5 * scale_x, (ROWS[4] + 0.5) * scale_y - 0.5],
    ]
    assert lane.dtype == torch.float32
    assert ROWS[2] == centre_y
    torch.testing.assert_close(lane, torch.tensor(expected))


def test_scaling_convention_matches_pil_resize(tmp_path: Path) -> None:
    # A one-pixel bright column must land, after resizing, where its lane point is mapped.
    column = 13
    pixels = np.zeros((ORIG_H, ORIG_W, 3), dtype=np.uint8)
    pixels[:, column] = 255
    Image.fromarray(pixels).save(tmp_path / "stripe.png")
    write_tusimple_labels(tmp_path / "labels.json", [_label("stripe.png", [[column] * 5])])
    dataset = TuSimpleDataset(tmp_path, "labels.json", height=OUT_H, width=OUT_W)

    sample = dataset[0]

    profile = sample["image"][0].mean(dim=0)
    centroid = (profile * torch.arange(OUT_W)).sum() / profile.sum()
    assert sample["lanes"][0][:, 0] == pytest.approx(centroid.item(), abs=0.05)


def test_lanes_with_too_few_points_are_dropped(tmp_path: Path) -> None:
    lanes = [[1, 2, 3, 4, 5], [-2, -2, -2, 6, 7], [-2, -2, 8, -2, -2], [-2] * 5]
    labels = [_label("a.jpg", lanes)]

    assert len(_dataset(tmp_path, labels)[0]["lanes"]) == 2
    assert len(_dataset(tmp_path, labels, min_points=3)[0]["lanes"]) == 1


def test_label_files_may_be_a_list_of_relative_and_absolute_paths(tmp_path: Path) -> None:
    for name in ("a.jpg", "b.jpg"):
        _save_image(tmp_path, name)
    write_tusimple_labels(tmp_path / "one.json", [_label("a.jpg", [])])
    write_tusimple_labels(tmp_path / "two.json", [_label("b.jpg", [])])

    dataset = TuSimpleDataset(tmp_path, ["one.json", tmp_path / "two.json"], OUT_H, OUT_W)

    assert [label.raw_file for label in dataset.labels] == ["a.jpg", "b.jpg"]


def test_collate_lanes_keeps_ragged_lanes_per_sample(tmp_path: Path) -> None:
    dataset = _dataset(
        tmp_path,
        [_label("a.jpg", [[1, 2, 3, 4, 5]]), _label("b.jpg", [[1, 2, 3, 4, 5], [5, 6, 7, -2, -2]])],
    )

    batch = collate_lanes([dataset[0], dataset[1]])

    assert batch["image"].shape == (2, 3, OUT_H, OUT_W)
    assert [len(lanes) for lanes in batch["lanes"]] == [1, 2]
    assert [lane.shape for lane in batch["lanes"][1]] == [(5, 2), (3, 2)]
    assert batch["raw_file"] == ["a.jpg", "b.jpg"]
    assert batch["index"].tolist() == [0, 1]


def test_invalid_json_line_names_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(_label("a.jpg", [])) + "\n{not json\n")

    with pytest.raises(DataError, match=r"bad\.json:2: not valid JSON"):
        read_tusimple_labels(path)


def test_lane_length_mismatch_names_lane_and_both_lengths(tmp_path: Path) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(_label("a.jpg", [[1, 2, 3, 4, 5], [1, 2, 3]])) + "\n")

    with pytest.raises(DataError, match=r"bad\.json:1: lane 1 has 3 x values but h_samples has 5"):
        read_tusimple_labels(path)


def test_missing_key_is_named(tmp_path: Path) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"raw_file": "a.jpg", "lanes": []}) + "\n")

    with pytest.raises(DataError, match=r"bad\.json:1: missing key 'h_samples'"):
        read_tusimple_labels(path)


def test_non_numeric_x_is_rejected(tmp_path: Path) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(_label("a.jpg", [[1, 2, "3", 4, 5]])) + "\n")

    with pytest.raises(DataError, match=r"bad\.json:1: lane 0, x\[2\] is '3'"):
        read_tusimple_labels(path)


def test_missing_images_are_all_reported(tmp_path: Path) -> None:
    labels = [_label(f"clips/{i}.jpg", []) for i in range(25)]
    _save_image(tmp_path, "clips/0.jpg")
    write_tusimple_labels(tmp_path / "labels.json", labels)

    with pytest.raises(DataError, match=r"24 of 25 image files") as info:
        TuSimpleDataset(tmp_path, "labels.json", OUT_H, OUT_W)

    message = str(info.value)
    assert re.search(r"labels\.json:2: .*clips/1\.jpg", message)
    assert "clips/0.jpg" not in message
    assert "and 4 more" in message


def test_corrupt_image_fails_at_getitem_naming_the_file(tmp_path: Path) -> None:
    dataset = _dataset(tmp_path, [_label("clips/broken.jpg", [])])
    path = tmp_path / "clips/broken.jpg"
    path.write_bytes(path.read_bytes()[:40])

    with pytest.raises(DataError, match=r"broken\.jpg"):
        dataset[0]


# --- the authors' point scaling -----------------------------------------------------------------


def test_authors_point_scaling_multiplies_both_coordinates_by_the_height_ratio(
    tmp_path: Path,
) -> None:
    """The authors resize TuSimple's 1280 x 720 to 392 x 224 (datasets/dataloader.py:138,
    utils/utils.py:379-387) and read a lane point (x, y) at (x, y) * 224 / 720, the height ratio
    on both axes (dataloader.py:224, DepthCLIP_dino.py:769-770): no half-pixel shift, and x not
    by the width ratio 392 / 1280."""
    rows = [160, 250, 400, 719]
    lanes = [[0, 640.5, 1000, 1279], [-2, 301, 45, 90]]
    _save_image(tmp_path, "clips/a.jpg", size=(1280, 720))
    write_tusimple_labels(
        tmp_path / "labels.json", [{"raw_file": "clips/a.jpg", "h_samples": rows, "lanes": lanes}]
    )

    authors = TuSimpleDataset(tmp_path, "labels.json", 224, 392, point_scaling="authors")[0]
    centres = TuSimpleDataset(tmp_path, "labels.json", 224, 392)[0]

    ratio = 224 / 720
    assert authors["image"].shape == (3, 224, 392)
    for lane, got in zip(lanes, authors["lanes"], strict=True):
        expected = [[x * ratio, y * ratio] for x, y in zip(lane, rows, strict=True) if x >= 0]
        torch.testing.assert_close(got, torch.tensor(expected), rtol=1e-7, atol=0)
    # the default follows pixel centres, each axis by its own ratio
    x, y = lanes[0][1], rows[1]
    expected = [(x + 0.5) * 392 / 1280 - 0.5, (y + 0.5) * ratio - 0.5]
    torch.testing.assert_close(centres["lanes"][0][1], torch.tensor(expected), rtol=1e-7, atol=0)
    assert not torch.allclose(centres["lanes"][0], authors["lanes"][0], atol=0.1)


def test_unknown_point_scaling_is_a_config_error(tmp_path: Path) -> None:
    """Only "centres" (ours) and "authors" exist; another name stops the dataset."""
    with pytest.raises(ConfigError, match="point_scaling='corners'"):
        _dataset(tmp_path, [_label("a.jpg", [])], point_scaling="corners")
