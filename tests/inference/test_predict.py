"""Depth from your own images: ``DepthPredictor`` on every input type and size, the refusals of
wrong inputs and checkpoints, intrinsics, point clouds, the saved encodings and ``predict``."""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from hybriddepth.checkpoint import DEPTH_FILE, NetworkCard, save_network, save_stage1
from hybriddepth.cli import main
from hybriddepth.errors import ConfigError, DataError
from hybriddepth.geometry import post_process_disparity
from hybriddepth.inference import (
    DepthPredictor,
    DepthResult,
    depth_to_points,
    export_bundle,
    read_intrinsics,
    read_ply,
    save_result,
    to_tensor,
    write_ply,
)
from hybriddepth.inference.inputs import resolve_inputs
from hybriddepth.inference.outputs import (
    MIN_PNG16_LEVELS,
    PNG16_SCALE,
    encode_png16,
    png16_levels,
)
from hybriddepth.inference.predict import predict_files
from hybriddepth.models import create_depth_net, create_pose_net, list_depth_nets

REAL = Path(__file__).parents[1] / "fixtures" / "real"
KITTI_LIKE = REAL / "kitti_like_test_image.jpg"
SOURCE = REAL / "sequence_source.jpg"
TARGET = REAL / "sequence_target.jpg"
INTRINSICS = REAL / "sequence_intrinsics.json"
# (H, W) of the real images, written out rather than read with the code under test.
REAL_SIZES = {KITTI_LIKE: (235, 638), SOURCE: (307, 892), TARGET: (315, 895)}
HEIGHT, WIDTH, MIN_DEPTH, MAX_DEPTH = 64, 192, 0.1, 100.0
TINY_NETS = ("monodepth2_tiny", "hybrid_tiny")


@pytest.fixture(scope="module")
def run_dirs(tmp_path_factory: pytest.TempPathFactory, write_depth_net) -> dict[str, Path]:
    """Run-like directories holding a random-weight depth_net.safetensors, by model."""
    root = tmp_path_factory.mktemp("runs")
    dirs = {name: root / name for name in TINY_NETS}
    for name, directory in dirs.items():
        write_depth_net(directory / DEPTH_FILE, name)
    dirs["metric"] = root / "metric"
    write_depth_net(dirs["metric"] / DEPTH_FILE, "monodepth2_tiny", scale="metric")
    return dirs


@pytest.fixture(scope="module")
def mono_file(run_dirs: dict[str, Path]) -> Path:
    return run_dirs["monodepth2_tiny"] / DEPTH_FILE


@pytest.fixture(scope="module")
def predictor(mono_file: Path) -> DepthPredictor:
    return DepthPredictor.from_checkpoint(mono_file, device="cpu")


def _rgb(path: Path) -> Image.Image:
    with Image.open(path) as image:
        return image.convert("RGB")


def _expected_depth(disparity: np.ndarray, factor: float = 1.0) -> np.ndarray:
    disp = disparity.astype(np.float64)
    return factor / (1 / MAX_DEPTH + (1 / MIN_DEPTH - 1 / MAX_DEPTH) * disp)


def _random_image(height: int, width: int, seed: int) -> Image.Image:
    rng = np.random.default_rng(seed)
    return Image.fromarray(rng.integers(0, 256, (height, width, 3), dtype=np.uint8))


# --- loading -------------------------------------------------------------------------------


@pytest.mark.parametrize("name", TINY_NETS)
def test_file_run_directory_and_bundle_give_identical_disparities(
    run_dirs: dict[str, Path], tmp_path: Path, name: str
) -> None:
    file = run_dirs[name] / DEPTH_FILE
    export_bundle(file, tmp_path / "bundle")
    image = _rgb(KITTI_LIKE)

    predictors = [
        DepthPredictor.from_checkpoint(source, device="cpu")
        for source in (file, run_dirs[name], tmp_path / "bundle")
    ]
    results = [p.infer(image) for p in predictors]

    for p in predictors:
        assert (p.name, p.height, p.width, p.scale) == (name, HEIGHT, WIDTH, "relative")
    assert results[0].disparity.std() > 1e-4  # a constant map would make the comparison moot
    np.testing.assert_array_equal(results[1].disparity, results[0].disparity)
    np.testing.assert_allclose(results[2].disparity, results[0].disparity, atol=1e-6, rtol=0)


@pytest.mark.parametrize("name", TINY_NETS)
def test_every_tiny_depth_net_loads_and_infers(run_dirs: dict[str, Path], name: str) -> None:
    assert name in list_depth_nets()
    predictor = DepthPredictor.from_checkpoint(run_dirs[name], device="cpu")

    result = predictor.infer(_random_image(50, 70, seed=1))

    assert result.disparity.shape == result.depth.shape == (50, 70)
    assert np.isfinite(result.depth).all()
    assert ((result.disparity > 0) & (result.disparity < 1)).all()


# --- infer: sizes, depth, batches, input types ---------------------------------------------


@pytest.mark.parametrize("path", list(REAL_SIZES), ids=lambda p: p.stem)
@pytest.mark.parametrize(
    ("which", "scale", "factor"), [("monodepth2_tiny", "relative", 1.0), ("metric", "metric", 5.4)]
)
def test_infer_on_real_images_keeps_their_size_and_maps_disparity_to_depth(
    run_dirs: dict[str, Path], path: Path, which: str, scale: str, factor: float
) -> None:
    predictor = DepthPredictor.from_checkpoint(run_dirs[which], device="cpu")

    result = predictor.infer(_rgb(path))

    size = REAL_SIZES[path]
    assert isinstance(result, DepthResult)
    assert result.input_size == size
    assert result.disparity.shape == result.depth.shape == size
    assert result.disparity.dtype == result.depth.dtype == np.float32
    assert ((result.disparity > 0) & (result.disparity < 1)).all()
    assert result.scale == scale and predictor.scale == scale
    np.testing.assert_allclose(
        result.depth, _expected_depth(result.disparity, factor), rtol=1e-5, atol=0
    )


def test_a_list_of_sizes_gives_a_result_per_image_equal_to_single_inference(
    predictor: DepthPredictor,
) -> None:
    images = [_rgb(KITTI_LIKE), _rgb(SOURCE), _rgb(TARGET)]

    singles = [predictor.infer(image) for image in images]
    together = predictor.infer(images)
    in_pairs = predictor.infer(images, batch_size=2)

    assert isinstance(together, list) and len(together) == len(in_pairs) == 3
    for single, a, b, path in zip(singles, together, in_pairs, REAL_SIZES, strict=True):
        assert a.input_size == b.input_size == REAL_SIZES[path]
        assert a.disparity.shape == REAL_SIZES[path]
        np.testing.assert_allclose(a.disparity, single.disparity, atol=1e-5, rtol=0)
        np.testing.assert_allclose(b.disparity, single.disparity, atol=1e-5, rtol=0)
        np.testing.assert_allclose(a.depth, single.depth, rtol=1e-4, atol=0)


def test_a_batch_tensor_gives_a_list(predictor: DepthPredictor) -> None:
    batch = torch.rand(3, 3, 40, 100, generator=torch.Generator().manual_seed(2))

    results = predictor.infer(batch)

    assert isinstance(results, list) and len(results) == 3
    for k, result in enumerate(results):
        assert result.input_size == (40, 100)
        single = predictor.infer(batch[k])
        np.testing.assert_allclose(result.disparity, single.disparity, atol=1e-5, rtol=0)


def test_every_input_type_gives_the_same_disparity(predictor: DepthPredictor) -> None:
    image = _rgb(KITTI_LIKE)
    array = np.asarray(image)  # (H, W, 3) uint8
    inputs = {
        "pil": image,
        "uint8 array": array,
        "float array": array.astype(np.float32) / 255.0,
        "float64 array": array / 255.0,
        "uint8 tensor": torch.from_numpy(array.copy()).permute(2, 0, 1),
        "float tensor": torch.from_numpy(array.copy()).permute(2, 0, 1).float() / 255.0,
        "rgba array": np.concatenate([array, np.full((*array.shape[:2], 1), 7, np.uint8)], -1),
        "path": KITTI_LIKE,
        "str path": str(KITTI_LIKE),
    }

    reference = predictor.infer(image).disparity
    for what, value in inputs.items():
        result = predictor.infer(value)
        assert result.input_size == (235, 638), what
        np.testing.assert_allclose(result.disparity, reference, atol=1e-5, rtol=0, err_msg=what)


def test_grayscale_images_work_as_three_equal_channels(predictor: DepthPredictor) -> None:
    gray = np.asarray(_rgb(KITTI_LIKE).convert("L"))

    result = predictor.infer(gray)
    as_rgb = predictor.infer(np.stack([gray] * 3, axis=-1))
    as_pil = predictor.infer(Image.fromarray(gray))

    assert result.input_size == gray.shape == (235, 638)
    np.testing.assert_allclose(result.disparity, as_rgb.disparity, atol=1e-6, rtol=0)
    np.testing.assert_allclose(as_pil.disparity, as_rgb.disparity, atol=1e-6, rtol=0)


def test_post_process_blends_with_the_mirrored_prediction(predictor: DepthPredictor) -> None:
    x = torch.rand(3, HEIGHT, WIDTH, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        disp = predictor.net(x[None])[0][0, 0].numpy().astype(np.float64)
        flipped_back = predictor.net(x[None].flip(-1))[0].flip(-1)[0, 0].numpy().astype(np.float64)

    plain = predictor.infer(x).disparity
    blended = predictor.infer(x, post_process=True).disparity

    # Monodepth2's blend, by hand: the left 5% of columns take the mirrored prediction, the right
    # 5% the plain one, the middle 80% their mean, with linear ramps over the 5% in between.
    ramp = np.linspace(0.0, 1.0, WIDTH)
    left = 1.0 - np.clip(20.0 * (ramp - 0.05), 0.0, 1.0)
    right = left[::-1]
    expected = right * disp + left * flipped_back + (1 - left - right) * (disp + flipped_back) / 2
    np.testing.assert_allclose(plain, disp, atol=1e-6, rtol=0)
    np.testing.assert_allclose(blended, expected, atol=1e-6, rtol=0)
    np.testing.assert_allclose(blended[:, 0], flipped_back[:, 0], atol=1e-6, rtol=0)
    np.testing.assert_allclose(blended[:, -1], disp[:, -1], atol=1e-6, rtol=0)
    middle = WIDTH // 2
    np.testing.assert_allclose(
        blended[:, middle], (disp[:, middle] + flipped_back[:, middle]) / 2, atol=1e-6, rtol=0
    )
    assert np.abs(blended - plain).max() > 1e-4
    library = post_process_disparity(torch.from_numpy(disp), torch.from_numpy(flipped_back))
    np.testing.assert_allclose(blended, library.numpy(), atol=1e-6, rtol=0)

    odd = predictor.infer(_rgb(KITTI_LIKE), post_process=True)
    assert odd.input_size == (235, 638)
    assert np.abs(odd.disparity - predictor.infer(_rgb(KITTI_LIKE)).disparity).max() > 1e-4


# --- wrong inputs and checkpoints ----------------------------------------------------------


def test_a_corrupt_image_file_names_itself(predictor: DepthPredictor, tmp_path: Path) -> None:
    bad = tmp_path / "x.jpg"
    bad.write_bytes(np.random.default_rng(0).bytes(500))

    with pytest.raises(DataError, match=r"x\.jpg"):
        predictor.infer(bad)
    with pytest.raises(DataError, match=r"missing\.jpg"):
        predictor.infer(tmp_path / "missing.jpg")


@pytest.mark.parametrize(
    "image",
    [
        np.full((8, 8, 3), 1.5, np.float32),
        np.full((8, 8, 3), -0.1, np.float64),
        torch.full((3, 8, 8), 2.0),
    ],
    ids=["above 1", "below 0", "tensor above 1"],
)
def test_float_images_outside_0_1_are_refused(predictor: DepthPredictor, image) -> None:
    with pytest.raises(DataError, match=r"\[0, 1\]"):
        predictor.infer(image)


@pytest.mark.parametrize(
    "image",
    [
        np.zeros((8, 8, 5), np.uint8),
        np.zeros((2, 8, 8, 3), np.uint8),
        np.zeros(8, np.uint8),
        torch.zeros(1, 8, 8),
        torch.zeros(8, 8, 3),
        [[0, 1], [1, 0]],
    ],
    ids=["5 channels", "numpy batch", "1-d", "1-channel tensor", "hwc tensor", "nested list"],
)
def test_wrongly_shaped_images_are_refused(predictor: DepthPredictor, image) -> None:
    with pytest.raises(DataError):
        predictor.infer(image)


def test_wrong_checkpoints_say_what_they_are(tmp_path: Path) -> None:
    pose = tmp_path / "pose_net.safetensors"
    save_network(
        pose,
        create_pose_net("posenet_tiny"),
        NetworkCard("pose", "posenet_tiny", {}, height=64, width=192),
    )
    stage1 = save_stage1(
        tmp_path / "stage1.safetensors", create_depth_net("hybrid_tiny").stage1_modules(), {}
    )
    lightning = tmp_path / "last.ckpt"
    lightning.touch()
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(np.random.default_rng(1).bytes(300))
    onnx = tmp_path / "model.onnx"
    onnx.write_bytes(b"\x08\x07")
    empty_dir = tmp_path / "empty"
    empty_dir.mkdir()

    cases = {
        pose: [r"holds a pose net", DEPTH_FILE],
        stage1: [r"stage-1", r"train the fine stage"],
        lightning: [r"Lightning", DEPTH_FILE],
        garbage: [r"not a safetensors file"],
        onnx: [r"ONNX"],
        empty_dir: [r"neither an export bundle", DEPTH_FILE],
        tmp_path / "nowhere.safetensors": [r"not found"],
    }
    for path, words in cases.items():
        with pytest.raises(DataError) as info:
            DepthPredictor.from_checkpoint(path, device="cpu")
        message = str(info.value)
        assert str(path) in message
        for word in words:
            assert word in message, (path.name, message)


def test_a_bundle_with_a_foreign_config_is_refused(tmp_path: Path) -> None:
    (tmp_path / "config.json").write_text(json.dumps({"format": "other/1", "kind": "depth"}))
    with pytest.raises(DataError, match="not a hybrid-depth bundle config"):
        DepthPredictor.from_checkpoint(tmp_path, device="cpu")
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(DataError, match="unreadable bundle config"):
        DepthPredictor.from_checkpoint(tmp_path, device="cpu")


_CARD = {"kind": "depth", "name": "monodepth2_tiny", "options": {}, "height": 64, "width": 192}


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ([1, 2], r"not a hybrid-depth bundle config \(format 'list'"),
        ("hybriddepth/2", r"not a hybrid-depth bundle config \(format 'str'"),
        ({"format": "hybriddepth/2"}, r"the network card is a NoneType, not an object"),
        ({"format": "hybriddepth/2", "card": "x"}, r"the network card is a str, not an object"),
        (
            {"format": "hybriddepth/2", "card": _CARD | {"height": None}},
            r"field 'height' is None, expected a positive integer",
        ),
        (
            {"format": "hybriddepth/2", "card": {k: v for k, v in _CARD.items() if k != "width"}},
            r"lacks the field\(s\) \['width'\]",
        ),
        (
            {"format": "hybriddepth/2", "card": _CARD | {"kind": "pose", "name": "posenet_tiny"}},
            r"a bundle of a pose net; bundles hold single-frame depth nets",
        ),
    ],
    ids=["list", "string", "no-card", "card-not-object", "null-height", "no-width", "pose"],
)
def test_a_bundle_config_with_a_bad_card_names_the_file_and_the_field(
    tmp_path: Path, config, message
) -> None:
    (tmp_path / "config.json").write_text(json.dumps(config))
    with pytest.raises(DataError, match=str(tmp_path / "config.json") + ": .*" + message):
        DepthPredictor.from_checkpoint(tmp_path, device="cpu")


# --- intrinsics and point clouds ------------------------------------------------------------


def _json(tmp_path: Path, data, name: str = "k.json") -> Path:
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


def test_read_intrinsics_of_the_normalised_fixture() -> None:
    camera = read_intrinsics(INTRINSICS)
    assert camera == {"fx": 0.58, "fy": 1.92, "cx": 0.5, "cy": 0.5, "normalized": True}


def test_read_intrinsics_in_every_layout(tmp_path: Path) -> None:
    pixels = {"fx": 700.0, "fy": 710.0, "cx": 320.0, "cy": 96.0}
    matrix = [[700, 0, 320], [0, 710, 96], [0, 0, 1]]

    assert read_intrinsics(_json(tmp_path, pixels)) == {**pixels, "normalized": False}
    assert read_intrinsics(_json(tmp_path, matrix)) == {**pixels, "normalized": False}
    assert read_intrinsics(_json(tmp_path, {"K": matrix})) == {**pixels, "normalized": False}
    small = {"fx": 0.9, "fy": 0.8, "cx": 0.5, "cy": 0.4}
    assert read_intrinsics(_json(tmp_path, small))["normalized"] is True
    overridden = read_intrinsics(_json(tmp_path, {**small, "normalized": False}))
    assert overridden == {**small, "normalized": False}
    flagged = read_intrinsics(_json(tmp_path, {"K": matrix, "normalized": True}))
    assert flagged["normalized"] is True and flagged["fx"] == 700.0


@pytest.mark.parametrize(
    "data",
    [
        "{not json",
        {"fx": 700, "fy": 700, "cx": 320},
        [[1, 0], [0, 1]],
        {"K": [[1, 0, 0], [0, 1, 0]]},
        {"fx": "wide", "fy": 700, "cx": 320, "cy": 96},
        {"fx": -700, "fy": 700, "cx": 320, "cy": 96},
        None,
    ],
    ids=["malformed", "missing cy", "2x2", "2x3 K", "text", "negative focal", "null"],
)
def test_bad_intrinsics_are_refused(tmp_path: Path, data) -> None:
    path = _json(tmp_path, data if data is not None else "null")
    with pytest.raises(DataError, match=r"k\.json"):
        read_intrinsics(path)
    with pytest.raises(DataError):
        read_intrinsics(tmp_path / "absent.json")


def test_depth_to_points_a_constant_depth_in_pixels() -> None:
    camera = {"fx": 100.0, "fy": 100.0, "cx": 2.0, "cy": 1.0, "normalized": False}

    points = depth_to_points(np.full((3, 5), 2.0, np.float32), camera)

    assert points.shape == (3, 5, 3) and points.dtype == np.float32
    expected_x = np.array([-0.04, -0.02, 0.0, 0.02, 0.04])  # (u - 2) * 2 / 100
    expected_y = np.array([-0.02, 0.0, 0.02])  # (v - 1) * 2 / 100
    np.testing.assert_allclose(points[..., 0], np.tile(expected_x, (3, 1)), atol=1e-7)
    np.testing.assert_allclose(points[..., 1], np.tile(expected_y[:, None], (1, 5)), atol=1e-7)
    np.testing.assert_array_equal(points[..., 2], np.full((3, 5), 2.0))
    assert points[1, 2].tolist() == [0.0, 0.0, 2.0]  # the principal point looks straight ahead


def test_depth_to_points_scales_normalised_intrinsics_by_width_and_height() -> None:
    # fx 0.5 * W 5 = 2.5 px, cx 0.5 * 5 = 2.5; fy 1.0 * H 4 = 4 px, cy 0.25 * 4 = 1.
    camera = {"fx": 0.5, "fy": 1.0, "cx": 0.5, "cy": 0.25, "normalized": True}
    depth = np.arange(1, 21, dtype=np.float32).reshape(4, 5)

    points = depth_to_points(depth, camera)

    v, u = np.mgrid[0:4, 0:5]
    np.testing.assert_allclose(points[..., 0], (u - 2.5) * depth / 2.5, rtol=1e-6)
    np.testing.assert_allclose(points[..., 1], (v - 1.0) * depth / 4.0, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(points[..., 2], depth)
    np.testing.assert_allclose(points[0, 0], [-1.0, -0.25, 1.0], rtol=1e-6)


def test_planes_stay_planar() -> None:
    fx, fy, cx, cy, height, width = 120.0, 110.0, 31.5, 19.5, 40, 64
    camera = {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "normalized": False}
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1)

    fronto = depth_to_points(np.full((height, width), 7.5, np.float32), camera)
    assert np.all(fronto[..., 2] == 7.5)

    # The plane n . X = d, tilted about both axes: along each ray X = z * ray, so z = d / (n . ray).
    normal, offset = np.array([0.2, -0.6, 0.8]), 4.0
    depth = (offset / (rays @ normal)).astype(np.float32)
    assert depth.min() > 0
    points = depth_to_points(depth, camera).astype(np.float64)
    np.testing.assert_allclose(points @ normal, offset, rtol=2e-6)


def test_ply_round_trip_and_header(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    points = rng.normal(size=(37, 3)).astype(np.float32)
    colors = rng.integers(0, 256, size=(37, 3), dtype=np.uint8)

    path = write_ply(tmp_path / "cloud.ply", points, colors)
    found_points, found_colors = read_ply(path)

    np.testing.assert_array_equal(found_points, points)
    np.testing.assert_array_equal(found_colors, colors)
    assert found_points.dtype == np.float32 and found_colors.dtype == np.uint8
    data = path.read_bytes()
    header, _, body = data.partition(b"end_header\n")
    lines = header.decode("ascii").splitlines()
    assert lines[:3] == ["ply", "format binary_little_endian 1.0", "element vertex 37"]
    assert len(body) == 37 * (3 * 4 + 3)
    assert np.frombuffer(body[:4], "<f4")[0] == points[0, 0]


# --- saved files ------------------------------------------------------------------------------


def test_saved_files_read_back_with_their_documented_encoding(tmp_path: Path) -> None:
    height, width = 4, 6
    rng = np.random.default_rng(5)
    depth = rng.uniform(0.5, 80.0, (height, width)).astype(np.float32)
    depth[0, 0], depth[0, 1], depth[0, 2], depth[0, 3] = 300.0, 255.99, 1.0, 0.5
    disparity = rng.uniform(0.01, 0.99, (height, width)).astype(np.float32)
    result = DepthResult(disparity, depth, "relative", (height, width))
    image = _random_image(height, width, seed=6)
    camera = {"fx": 5.0, "fy": 5.0, "cx": 2.5, "cy": 1.5, "normalized": False}

    written = save_result(
        tmp_path, "frame", image, result, ["npy", "png16", "color", "ply"], camera
    )

    names = ["frame_depth.npy", "frame_depth.png", "frame_color.png", "frame.ply"]
    assert written == [tmp_path / n for n in names]
    npy = np.load(tmp_path / "frame_depth.npy")
    assert npy.dtype == np.float32
    np.testing.assert_array_equal(npy, depth)

    with Image.open(tmp_path / "frame_depth.png") as png:
        assert png.mode == "I;16"
        encoded = np.asarray(png)
    assert encoded.dtype == np.uint16 and encoded.shape == (height, width)
    assert encoded[0, 0] == 0  # 300 m does not fit: 0, as KITTI's "no depth"
    assert encoded[0, 1] == 65533  # 255.99 * 256 = 65533.44
    assert encoded[0, 2] == 256 and encoded[0, 3] == 128
    decoded = encoded / PNG16_SCALE
    fits = depth < 255.0
    assert np.abs(decoded[fits] - depth[fits]).max() <= 1 / 512

    with Image.open(tmp_path / "frame_color.png") as color:
        rgb = np.asarray(color)
    assert rgb.shape == (height, width, 3) and rgb.dtype == np.uint8

    points, colors = read_ply(tmp_path / "frame.ply")
    assert points.shape == (height * width, 3)
    np.testing.assert_array_equal(points[:, 2], depth.reshape(-1))
    np.testing.assert_array_equal(colors, np.asarray(image).reshape(-1, 3))
    np.testing.assert_allclose(points[0, :2], [-2.5 * 300 / 5, -1.5 * 300 / 5], rtol=1e-6)


def test_save_result_writes_only_the_formats_asked(tmp_path: Path) -> None:
    result = DepthResult(
        np.full((2, 3), 0.5, np.float32), np.full((2, 3), 2.0, np.float32), "metric", (2, 3)
    )
    written = save_result(tmp_path, "a", _random_image(2, 3, 0), result, ["png16"])
    assert written == [tmp_path / "a_depth.png"]
    assert sorted(os.listdir(tmp_path)) == ["a_depth.png"]


# --- hybrid-depth predict ---------------------------------------------------------------------


def _predict(*args: str | Path) -> int:
    return main(["predict", *map(str, args)])


def _bad_image(path: Path) -> Path:
    path.write_bytes(np.random.default_rng(7).bytes(400))
    return path


@pytest.mark.e2e
def test_cli_predict_writes_every_format(mono_file: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    inputs = list(REAL_SIZES)

    code = _predict(
        "--checkpoint", mono_file, *inputs, "--out", out,
        "--save", "npy,png16,color,ply", "--intrinsics", INTRINSICS,
    )  # fmt: skip

    assert code == 0, capsys.readouterr().err
    expected = {
        f"{p.stem}{suffix}"
        for p in inputs
        for suffix in ("_depth.npy", "_depth.png", "_color.png", ".ply")
    }
    assert set(os.listdir(out)) == expected
    assert "wrote 12 files" in capsys.readouterr().out

    height, width = REAL_SIZES[SOURCE]
    depth = np.load(out / "sequence_source_depth.npy")
    assert depth.shape == (height, width) and depth.dtype == np.float32
    api = DepthPredictor.from_checkpoint(mono_file, device="cpu").infer(SOURCE)
    np.testing.assert_allclose(depth, api.depth, rtol=1e-5)
    with Image.open(out / "sequence_source_depth.png") as png:
        assert np.abs(np.asarray(png) / 256.0 - depth).max() <= 1 / 512
    with Image.open(out / "sequence_source_color.png") as color:
        assert np.asarray(color).shape == (height, width, 3)
    points, colors = read_ply(out / "sequence_source.ply")
    assert len(points) == height * width
    np.testing.assert_array_equal(points[:, 2], depth.reshape(-1))
    np.testing.assert_array_equal(colors, np.asarray(_rgb(SOURCE)).reshape(-1, 3))
    # Normalised intrinsics: fx = 0.58 * W px, cx = 0.5 * W.
    u = np.tile(np.arange(width), height)
    np.testing.assert_allclose(
        points[:, 0], (u - 0.5 * width) * points[:, 2] / (0.58 * width), rtol=1e-5, atol=1e-6
    )


@pytest.mark.e2e
def test_cli_predict_takes_globs_and_folders(mono_file: Path, tmp_path: Path) -> None:
    folder = tmp_path / "images"
    folder.mkdir()
    shutil.copy(KITTI_LIKE, folder / "a.jpg")
    shutil.copy(SOURCE, folder / "b.JPG")
    shutil.copy(TARGET, folder / "c.png.txt")  # not an image suffix: ignored in a folder

    assert _predict("--checkpoint", mono_file, folder / "*.jpg", "--out", tmp_path / "g") == 0
    assert set(os.listdir(tmp_path / "g")) == {"a_depth.npy", "a_color.png"}

    assert _predict("--checkpoint", mono_file, folder, "--out", tmp_path / "f") == 0
    assert set(os.listdir(tmp_path / "f")) == {
        "a_depth.npy",
        "a_color.png",
        "b_depth.npy",
        "b_color.png",
    }
    assert np.load(tmp_path / "f" / "b_depth.npy").shape == REAL_SIZES[SOURCE]


@pytest.mark.e2e
def test_cli_predict_skips_bad_inputs_and_exits_1(mono_file: Path, tmp_path: Path, capsys) -> None:
    bad = _bad_image(tmp_path / "broken.jpg")
    missing = tmp_path / "missing.jpg"
    out = tmp_path / "out"

    code = _predict(
        "--checkpoint", mono_file, KITTI_LIKE, missing, bad, TARGET,
        tmp_path / "none-*.png", "--out", out, "--save", "npy", "--batch-size", "1",
    )  # fmt: skip

    assert code == 1
    assert set(os.listdir(out)) == {"kitti_like_test_image_depth.npy", "sequence_target_depth.npy"}
    err = capsys.readouterr().err
    summary = err.strip().splitlines()[-1]
    assert "3 input(s) failed" in summary
    for name in ("missing.jpg", "broken.jpg", "none-*.png"):
        assert name in summary
    assert "not found" in err and "no file matches" in err


@pytest.mark.e2e
@pytest.mark.parametrize(
    ("options", "words"),
    [
        (["--save", "ply"], ["--intrinsics"]),
        (["--save", "npy,tiff"], ["tiff", "choose among"]),
        (["--save", ","], ["choose among"]),
        (["--save", "ply", "--intrinsics", "MISSING.json"], ["MISSING.json"]),
    ],
    ids=["ply without intrinsics", "unknown format", "no format", "missing intrinsics"],
)
def test_cli_predict_refuses_bad_options_with_exit_2(
    mono_file: Path, tmp_path: Path, capsys, options: list[str], words: list[str]
) -> None:
    code = _predict("--checkpoint", mono_file, KITTI_LIKE, "--out", tmp_path / "out", *options)

    assert code == 2
    err = capsys.readouterr().err
    assert "hybrid-depth predict: error:" in err
    for word in words:
        assert word in err
    assert not (tmp_path / "out").exists() or not os.listdir(tmp_path / "out")


@pytest.mark.e2e
def test_cli_predict_refuses_a_wrong_checkpoint_with_exit_2(tmp_path: Path, capsys) -> None:
    code = _predict("--checkpoint", tmp_path / "nothing", KITTI_LIKE, "--out", tmp_path / "out")
    assert code == 2
    assert "not found" in capsys.readouterr().err


def _write_video(path: Path, frames: int = 3) -> Path:
    import av

    container = av.open(str(path), "w")
    stream = container.add_stream("mpeg4", rate=5)
    stream.width, stream.height = 96, 64
    stream.pix_fmt = "yuv420p"
    rng = np.random.default_rng(8)
    for _ in range(frames):
        array = rng.integers(0, 256, (64, 96, 3), dtype=np.uint8)
        container.mux(stream.encode(av.VideoFrame.from_ndarray(array, format="rgb24")))
    container.mux(stream.encode())
    container.close()
    return path


@pytest.mark.e2e
def test_cli_predict_a_video_frame_by_frame(mono_file: Path, tmp_path: Path) -> None:
    video = _write_video(tmp_path / "drive.mp4")
    out = tmp_path / "out"

    assert _predict("--checkpoint", mono_file, video, "--out", out, "--save", "npy") == 0

    assert sorted(os.listdir(out)) == [f"drive_00000{k}_depth.npy" for k in range(3)]
    for k in range(3):
        assert np.load(out / f"drive_00000{k}_depth.npy").shape == (64, 96)


def test_png16_keeps_depth_x_256_and_counts_its_levels() -> None:
    depth = np.array([[0.1, 0.1001], [2.5, 300.0]])  # 300 m does not fit: 0
    assert encode_png16(depth).tolist() == [[26, 26], [640, 0]]
    assert png16_levels(depth) == 3
    assert png16_levels(np.linspace(1, 80, 10_000).reshape(100, 100)) > MIN_PNG16_LEVELS


def test_predict_warns_once_when_a_16_bit_png_keeps_few_depths(
    mono_file: Path, tmp_path: Path, capsys
) -> None:
    # a random net's relative depth sits near 1/0.5 of its range's start: a few steps x 256
    predict_files(mono_file, [str(KITTI_LIKE), str(SOURCE)], tmp_path, ["png16"], device="cpu")
    err = capsys.readouterr().err
    assert err.count("keeps only") == 1
    assert re.search(
        r"warning: \w+_depth\.png keeps only \d+ distinct depths \(relative depth x 256", err
    )
    assert "--save npy keeps the float32 depth" in err


def test_the_progress_bar_knows_its_total(mono_file: Path, tmp_path: Path, capsys) -> None:
    """Stills count one each, a video its frames, an input that names nothing one (it is
    reported as it comes); the bar reads k/total, not a bare count."""
    (tmp_path / "in").mkdir()
    _write_video(tmp_path / "in" / "drive.mp4", frames=4)
    shutil.copy(KITTI_LIKE, tmp_path / "in" / "a.jpg")
    shutil.copy(SOURCE, tmp_path / "b.png")
    inputs = [str(tmp_path / "in"), str(tmp_path / "b.png"), str(tmp_path / "absent.jpg")]
    assert resolve_inputs(inputs).count() == 1 + 4 + 1 + 1
    assert len(list(resolve_inputs(inputs))) == 7
    predict_files(mono_file, inputs, tmp_path / "out", ["npy"], device="cpu")
    assert "7/7" in capsys.readouterr().err


@pytest.mark.e2e
def test_cli_predict_gives_duplicate_stems_distinct_names(mono_file: Path, tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    shutil.copy(KITTI_LIKE, tmp_path / "a" / "img.jpg")
    shutil.copy(SOURCE, tmp_path / "b" / "img.jpg")
    out = tmp_path / "out"

    code = _predict(
        "--checkpoint", mono_file, tmp_path / "a", tmp_path / "b" / "img.jpg", "--out", out,
        "--save", "npy",
    )  # fmt: skip

    assert code == 0
    assert sorted(os.listdir(out)) == ["img_1_depth.npy", "img_depth.npy"]
    assert np.load(out / "img_depth.npy").shape == REAL_SIZES[KITTI_LIKE]
    assert np.load(out / "img_1_depth.npy").shape == REAL_SIZES[SOURCE]


def test_to_tensor_scales_uint8_and_keeps_floats() -> None:
    array = np.array([[[0, 51, 255]]], np.uint8)  # one pixel
    np.testing.assert_allclose(to_tensor(array)[:, 0, 0].numpy(), [0.0, 0.2, 1.0], atol=1e-7)
    floats = np.array([[[0.25, 0.5, 0.75]]], np.float64)
    tensor = to_tensor(floats)
    assert tensor.dtype == torch.float32 and tensor.shape == (3, 1, 1)
    np.testing.assert_array_equal(tensor[:, 0, 0].numpy(), [0.25, 0.5, 0.75])


@pytest.mark.e2e
def test_a_file_whose_name_looks_like_a_pattern_is_read_as_itself(
    mono_file: Path, tmp_path: Path
) -> None:
    bracketed = tmp_path / "frame[1].jpg"
    shutil.copy(KITTI_LIKE, bracketed)
    out = tmp_path / "out"
    assert _predict("--checkpoint", mono_file, bracketed, "--out", out, "--save", "npy") == 0
    assert os.listdir(out) == ["frame[1]_depth.npy"]


@pytest.mark.e2e
def test_a_video_file_without_a_video_stream_is_skipped(
    mono_file: Path, tmp_path: Path, capsys
) -> None:
    import av

    audio = tmp_path / "sound.mp4"
    with av.open(str(audio), "w") as container:
        stream = container.add_stream("aac", rate=8000)
        frame = av.AudioFrame.from_ndarray(
            np.zeros((1, 1024), np.float32), format="fltp", layout="mono"
        )
        frame.sample_rate = 8000
        for packet in stream.encode(frame):
            container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    out = tmp_path / "out"
    code = _predict("--checkpoint", mono_file, KITTI_LIKE, audio, "--out", out, "--save", "npy")
    assert code == 1
    assert os.listdir(out) == ["kitti_like_test_image_depth.npy"]
    assert "no video stream" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("image", "words"),
    [
        (np.full((8, 8, 3), np.nan, np.float32), "NaN or infinite"),
        (np.zeros((8, 8, 3), np.uint16), "uint16 images are not supported"),
    ],
    ids=["nan", "uint16"],
)
def test_nan_and_non_uint8_integer_images_are_refused(
    predictor: DepthPredictor, image, words
) -> None:
    with pytest.raises(DataError, match=words):
        predictor.infer(image)


def test_files_without_a_recorded_scale_are_relative_and_export(tmp_path: Path) -> None:
    """Depth files written before the scale was recorded predict and export as relative."""
    old = tmp_path / DEPTH_FILE
    card = NetworkCard("depth", "monodepth2_tiny", {}, height=64, width=192)
    save_network(old, create_depth_net("monodepth2_tiny"), card)
    assert DepthPredictor.from_checkpoint(old, device="cpu").scale == "relative"
    assert export_bundle(old, tmp_path / "bundle")["card"]["scale"] == "relative"


# --- precision and compile ----------------------------------------------------------------------

# bf16 keeps 8 bits of mantissa: through a tiny random net a sigmoid disparity in (0, 1) moves by
# at most a few 1e-3; 2e-2 is the stated bound, and the maps must still agree in their order.
BF16_ATOL = 2e-2


@pytest.mark.parametrize("name", TINY_NETS)
def test_bf16_autocast_stays_within_its_tolerance_of_fp32(run_dirs, name: str) -> None:
    fp32 = DepthPredictor.from_checkpoint(run_dirs[name], device="cpu").infer(KITTI_LIKE)
    bf16 = DepthPredictor.from_checkpoint(run_dirs[name], device="cpu", precision="bf16")
    found = bf16.infer(KITTI_LIKE)
    assert found.disparity.dtype == np.float32 and found.disparity.shape == REAL_SIZES[KITTI_LIKE]
    difference = np.abs(found.disparity - fp32.disparity)
    assert 0 < difference.max() <= BF16_ATOL  # bf16 did run, and stayed close
    assert np.corrcoef(found.disparity.ravel(), fp32.disparity.ravel())[0, 1] > 0.99


@pytest.mark.parametrize(
    ("precision", "message"),
    [("fp16", r"precision fp16 runs on a GPU; on the CPU give bf16"), ("fp8", r"precision='fp8'")],
)
def test_a_precision_the_device_cannot_run_is_refused(mono_file, precision, message) -> None:
    with pytest.raises(ConfigError, match=message):
        DepthPredictor.from_checkpoint(mono_file, device="cpu", precision=precision)


@pytest.mark.slow
def test_compiled_inference_matches_eager(run_dirs) -> None:
    eager = DepthPredictor.from_checkpoint(run_dirs["monodepth2_tiny"], device="cpu")
    compiled = DepthPredictor.from_checkpoint(
        run_dirs["monodepth2_tiny"], device="cpu", compile=True
    )
    assert compiled.net is not eager.net and hasattr(compiled.net, "_orig_mod")
    images = [_rgb(KITTI_LIKE), _rgb(SOURCE)]
    for got, want in zip(compiled.infer(images), eager.infer(images), strict=True):
        np.testing.assert_allclose(got.disparity, want.disparity, atol=1e-5, rtol=0)
