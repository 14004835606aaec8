"""Tests of the KITTI readers, LiDAR ground truth, split lists, datasets and ground-truth export.

Every dataset here is a tiny fake KITTI tree written into ``tmp_path``: synthetic calibration with
round numbers (so expected pixels and intrinsics can be worked out by hand), 32x16 images and
velodyne scans of a few points. The real calibration files in tests/fixtures are used where the
point is the real format.
"""

from __future__ import annotations

import random
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pytest
import torch
import torchvision.transforms.functional as TF
from PIL import Image
from torch.utils.data import DataLoader

from hybriddepth.data import transforms
from hybriddepth.data.io import write_uint16_png
from hybriddepth.data.kitti import (
    DEFAULT_INTRINSICS,
    KittiOdomDataset,
    KittiRawDataset,
    SplitEntry,
    export_ground_truth,
    generate_depth_map,
    list_standard_splits,
    load_ground_truth,
    load_ground_truth_lines,
    load_velodyne_points,
    read_calib_file,
    read_poses_file,
    read_split_file,
    standard_split_path,
)
from hybriddepth.errors import DataError

REAL_CALIB = Path(__file__).resolve().parents[1] / "fixtures/kitti_calib/2011_09_26"

DATE = "2011_09_26"
DRIVE = f"{DATE}/{DATE}_drive_0001_sync"
# Synthetic rectified cameras: 64x32 images, 40 px focal length, right camera 0.54 m to the right.
CALIB_W, CALIB_H = 64, 32
FOCAL, CX_LEFT, CX_RIGHT, CY = 40.0, 30.2, 33.6, 15.4
# LiDAR axes (x forward, y left, z up) turned into camera axes; the camera sits 0.5 m ahead.
VELO_R = [0, -1, 0, 0, 0, -1, 1, 0, 0]
VELO_T = [0, 0, -0.5]
IMAGE_W, IMAGE_H = 32, 16  # the images on disk, and the datasets' scale-0 size
SCALES = 4


# --- fixture writers ----------------------------------------------------------------------------


def write_calib(date_dir: Path, drop: Iterable[str] = ()) -> None:
    """Writes calib_cam_to_cam.txt and calib_velo_to_cam.txt, leaving out the keys in ``drop``."""
    cam = {
        "calib_time": "09-Jan-2012 13:57:47",
        "S_rect_02": [CALIB_W, CALIB_H],
        "R_rect_00": np.eye(3).ravel(),
        "P_rect_02": [FOCAL, 0, CX_LEFT, 0, 0, FOCAL, CY, 0, 0, 0, 1, 0],
        "S_rect_03": [CALIB_W, CALIB_H],
        "P_rect_03": [FOCAL, 0, CX_RIGHT, -0.54 * FOCAL, 0, FOCAL, CY, 0, 0, 0, 1, 0],
    }
    velo = {"calib_time": "15-Mar-2012 11:37:16", "R": VELO_R, "T": VELO_T}
    date_dir.mkdir(parents=True, exist_ok=True)
    for name, calib in (("calib_cam_to_cam.txt", cam), ("calib_velo_to_cam.txt", velo)):
        lines = [
            f"{key}: {format_values(value)}" for key, value in calib.items() if key not in drop
        ]
        (date_dir / name).write_text("\n".join(lines) + "\n")


def format_values(value: str | Iterable[float]) -> str:
    return value if isinstance(value, str) else " ".join(f"{float(x):.6e}" for x in value)


def write_image(path: Path, pixels: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.clip(pixels, 0, 255).astype(np.uint8)).save(path)


def write_scan(path: Path, xyz: Iterable[Iterable[float]]) -> None:
    """Writes a velodyne .bin of the given points (reflectance 0.5)."""
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.concatenate([xyz, np.full((len(xyz), 1), 0.5, np.float32)], axis=1).tofile(path)


def scan_of_frame(frame: int) -> list[tuple[float, float, float]]:
    """A point straight ahead at 10 + frame metres and one up and to the left."""
    return [(10.0 + frame, 0.0, 0.0), (8.5, 1.0, 0.5)]


def make_raw_tree(
    root: Path,
    frames: Iterable[int] = range(5),
    ext: str = ".png",
    same_image: bool = False,
    calib: bool = True,
) -> Path:
    """A KITTI raw root with one drive; frame f's images are a texture shifted by 10*f (+7 right)."""
    if calib:
        write_calib(root / DATE)
    texture = np.random.default_rng(0).integers(0, 200, (IMAGE_H, IMAGE_W, 3))
    for camera, shift in (("image_02", 0), ("image_03", 7)):
        for frame in frames:
            shade = 0 if same_image else 10 * frame + shift
            write_image(root / DRIVE / camera / "data" / f"{frame:010d}{ext}", texture + shade)
    for frame in frames:
        write_scan(
            root / DRIVE / "velodyne_points" / "data" / f"{frame:010d}.bin", scan_of_frame(frame)
        )
    return root


def write_split(path: Path, lines: Iterable[str]) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def raw_root(tmp_path: Path) -> Path:
    return make_raw_tree(tmp_path / "kitti")


def raw_dataset(root: Path, entries: Iterable[tuple[int, str]], **options) -> KittiRawDataset:
    split = [SplitEntry(DRIVE, frame, side) for frame, side in entries]
    return KittiRawDataset(root, split, IMAGE_H, IMAGE_W, **options)


def image_tensor(root: Path, frame: int, side: str) -> torch.Tensor:
    camera = "image_02" if side == "l" else "image_03"
    return TF.to_tensor(Image.open(root / DRIVE / camera / "data" / f"{frame:010d}.png"))


# --- calibration and velodyne -------------------------------------------------------------------


def test_read_calib_file_on_real_files() -> None:
    cam = read_calib_file(REAL_CALIB / "calib_cam_to_cam.txt")
    velo = read_calib_file(REAL_CALIB / "calib_velo_to_cam.txt")
    assert cam["P_rect_02"].shape == (12,) and cam["P_rect_02"].dtype == np.float64
    assert cam["P_rect_02"][0] == pytest.approx(721.5377)
    np.testing.assert_array_equal(cam["S_rect_02"], [1242, 375])
    assert cam["calib_time"] == "09-Jan-2012 13:57:47"
    assert velo["R"].shape == (9,) and velo["T"].shape == (3,)


def test_read_calib_file_errors(tmp_path: Path) -> None:
    with pytest.raises(DataError, match=r"nowhere\.txt: calibration file not found"):
        read_calib_file(tmp_path / "nowhere.txt")
    bad = tmp_path / "calib_cam_to_cam.txt"
    bad.write_text("calib_time: 09-Jan-2012 13:57:47\n\nS_rect_02 1242 375\n")
    with pytest.raises(DataError, match=r"calib_cam_to_cam\.txt:3: expected 'key: values'"):
        read_calib_file(bad)


def test_load_velodyne_points_round_trip(tmp_path: Path) -> None:
    points = np.random.default_rng(1).normal(size=(7, 4)).astype(np.float32)
    points.tofile(tmp_path / "scan.bin")
    loaded = load_velodyne_points(tmp_path / "scan.bin")
    assert loaded.dtype == np.float32
    np.testing.assert_array_equal(loaded, points)  # reflectance kept, as on disk


def test_load_velodyne_points_rejects_partial_points(tmp_path: Path) -> None:
    path = tmp_path / "0000000000.bin"
    path.write_bytes(b"\0" * 20)
    with pytest.raises(DataError, match=r"0000000000\.bin: 20 bytes.*not a KITTI velodyne scan"):
        load_velodyne_points(path)


# --- generate_depth_map -------------------------------------------------------------------------


def reference_depth_map(
    calib_dir: Path, velo_path: Path, cam: int, vel_depth: bool, duplicates: str
) -> np.ndarray:
    """The reference algorithm, spelled out with a Python loop over points."""
    cam_calib = read_calib_file(calib_dir / "calib_cam_to_cam.txt")
    velo_calib = read_calib_file(calib_dir / "calib_velo_to_cam.txt")
    velo_to_cam = np.vstack(
        [np.hstack([velo_calib["R"].reshape(3, 3), velo_calib["T"][:, None]]), [0, 0, 0, 1.0]]
    )
    rectify = np.eye(4)
    rectify[:3, :3] = cam_calib["R_rect_00"].reshape(3, 3)
    projection = np.dot(np.dot(cam_calib[f"P_rect_0{cam}"].reshape(3, 4), rectify), velo_to_cam)
    height, width = cam_calib["S_rect_02"][::-1].astype(np.int32)

    scan = np.fromfile(velo_path, dtype=np.float32).reshape(-1, 4)
    scan = scan[scan[:, 0] >= 0].copy()
    scan[:, 3] = 1.0
    image = np.dot(projection, scan.T).T
    with np.errstate(divide="ignore", invalid="ignore"):
        image[:, :2] = image[:, :2] / image[:, 2:3]
    if vel_depth:
        image[:, 2] = scan[:, 0]

    kept = []
    for x, y, depth in image:
        u, v = np.round(x) - 1, np.round(y) - 1
        if 0 <= u < width and 0 <= v < height:
            kept.append((int(u), int(v), depth))
    depth_map = np.zeros((height, width))
    for u, v, depth in kept:
        depth_map[v, u] = depth
    members = defaultdict(list)
    for number, (u, v, _) in enumerate(kept):
        linear = v * (width - 1) + u - 1 if duplicates == "reference" else v * width + u
        members[linear].append(number)
    for group in members.values():
        if len(group) > 1:
            u, v, _ = kept[group[0]]
            depth_map[v, u] = min(kept[number][2] for number in group)
    depth_map[depth_map < 0] = 0
    return depth_map


def colliding_scan(calib_dir: Path, rng: np.random.Generator) -> np.ndarray:
    """(N, 4) float32 points crowding a few pixels (row ends included), plus random ones."""
    cam_calib = read_calib_file(calib_dir / "calib_cam_to_cam.txt")
    velo_calib = read_calib_file(calib_dir / "calib_velo_to_cam.txt")
    velo_to_cam = np.eye(4)
    velo_to_cam[:3, :3] = velo_calib["R"].reshape(3, 3)
    velo_to_cam[:3, 3] = velo_calib["T"]
    rectify = np.eye(4)
    rectify[:3, :3] = cam_calib["R_rect_00"].reshape(3, 3)
    projection = cam_calib["P_rect_02"].reshape(3, 4) @ rectify @ velo_to_cam
    width, height = cam_calib["S_rect_02"].astype(int)
    # The last pixel of a row and the first of the next share the reference's linear index.
    targets = np.array([(width - 1, 10), (0, 11), (5, 5), (6, 5), (width - 1, height - 2), (0, 0)])
    count = 3000
    pixels = targets[rng.integers(len(targets), size=count)] + 1  # the map stores round(uv) - 1
    uv = pixels + rng.uniform(-0.45, 0.45, size=(count, 2))
    z = rng.uniform(2.0, 60.0, size=count)
    camera = np.stack([uv[:, 0] * z, uv[:, 1] * z, z], axis=1) - projection[:, 3]
    crowded = np.linalg.solve(projection[:, :3], camera.T).T
    scattered = rng.uniform([-5, -30, -3], [80, 30, 3], size=(1000, 3))  # behind, outside, inside
    xyz = np.concatenate([crowded, scattered])[rng.permutation(count + 1000)]
    return np.concatenate([xyz, rng.uniform(size=(len(xyz), 1))], axis=1).astype(np.float32)


@pytest.mark.parametrize("vel_depth", [False, True])
def test_generate_depth_map_matches_loop_reference(tmp_path: Path, vel_depth: bool) -> None:
    scan_path = tmp_path / "scan.bin"
    colliding_scan(REAL_CALIB, np.random.default_rng(7)).tofile(scan_path)
    maps = {}
    for mode in ("reference", "exact"):
        maps[mode] = generate_depth_map(REAL_CALIB, scan_path, 2, vel_depth, mode)
        expected = reference_depth_map(REAL_CALIB, scan_path, 2, vel_depth, mode)
        assert maps[mode].dtype == np.float64 and maps[mode].shape == (375, 1242)
        np.testing.assert_array_equal(maps[mode], expected)
    assert not np.array_equal(maps["reference"], maps["exact"])  # row ends merged only by one


def test_generate_depth_map_hand_built_scan(tmp_path: Path) -> None:
    write_calib(tmp_path)
    behind = (-5.0, 0.0, 0.0)  # would land on the principal point with depth -5.5 if kept
    outside = (10.0, -20.0, 0.0)  # 80 px right of the principal point: off the 64 px image
    write_scan(tmp_path / "scan.bin", [(10.0, 0.0, 0.0), (8.5, 1.0, 0.5), behind, outside])

    depth = generate_depth_map(tmp_path, tmp_path / "scan.bin")
    assert depth.shape == (CALIB_H, CALIB_W)
    # Straight ahead: the principal point (30.2, 15.4) rounds to (30, 15), minus one.
    assert depth[14, 29] == pytest.approx(9.5)  # camera z: 0.5 m less than the LiDAR x
    # (-1, -0.5, 8) in camera axes: u = 40 * -1/8 + 30.2 = 25.2, v = 40 * -0.5/8 + 15.4 = 12.9.
    assert depth[12, 24] == pytest.approx(8.0)
    assert np.count_nonzero(depth) == 2

    lidar_depth = generate_depth_map(tmp_path, tmp_path / "scan.bin", vel_depth=True)
    assert lidar_depth[14, 29] == 10.0 and lidar_depth[12, 24] == 8.5


def test_generate_depth_map_keeps_the_nearest_of_duplicates(tmp_path: Path) -> None:
    write_calib(tmp_path)
    write_scan(tmp_path / "scan.bin", [(12.0, 0.0, 0.0), (10.0, 0.0, 0.0), (11.0, 0.0, 0.0)])
    for mode in ("reference", "exact"):
        depth = generate_depth_map(tmp_path, tmp_path / "scan.bin", vel_depth=True, duplicates=mode)
        assert depth[14, 29] == 10.0


@pytest.mark.parametrize(
    ("key", "file"),
    [
        ("R", "calib_velo_to_cam"),
        ("T", "calib_velo_to_cam"),
        ("P_rect_02", "calib_cam_to_cam"),
        ("R_rect_00", "calib_cam_to_cam"),
        ("S_rect_02", "calib_cam_to_cam"),
    ],
)
def test_generate_depth_map_missing_calib_key(tmp_path: Path, key: str, file: str) -> None:
    write_calib(tmp_path, drop=[key])
    write_scan(tmp_path / "scan.bin", [(10.0, 0.0, 0.0)])
    with pytest.raises(DataError, match=rf"{file}\.txt: missing key '{key}'"):
        generate_depth_map(tmp_path, tmp_path / "scan.bin")


# --- split lists and poses ----------------------------------------------------------------------


def test_shipped_eigen_test_split() -> None:
    path = standard_split_path("eigen", "test")
    assert path.name == "test_files.txt" and path.parent.name == "eigen"
    entries = read_split_file(path)
    assert len(entries) == 697
    assert entries[0] == SplitEntry("2011_09_26/2011_09_26_drive_0002_sync", 69, "l")
    assert entries[0].location == f"{path}:1"


def test_shipped_eigen_zhou_train_split() -> None:
    entries = read_split_file(standard_split_path("eigen_zhou", "train"))
    assert len(entries) == 39810
    assert {entry.side for entry in entries} == {"l", "r"}


def test_list_standard_splits() -> None:
    splits = list_standard_splits()
    assert splits["eigen"] == ["test"]
    assert splits["odom"] == ["test_09", "test_10", "train", "val"]
    assert standard_split_path("odom", "test_09").name == "test_files_09.txt"
    with pytest.raises(DataError, match="eigen_zhou"):
        standard_split_path("eigne", "test")
    with pytest.raises(DataError, match="available: test"):
        standard_split_path("eigen", "train")


def test_read_split_file_skips_blank_lines(tmp_path: Path) -> None:
    split = write_split(tmp_path / "split.txt", [f"{DRIVE} 3 l", "", f"  {DRIVE}\t4 r  "])
    entries = read_split_file(split)
    assert entries == [SplitEntry(DRIVE, 3, "l"), SplitEntry(DRIVE, 4, "r")]
    assert entries[1].location == f"{split}:3"


@pytest.mark.parametrize(
    ("line", "message"),
    [
        (f"{DRIVE} 3", "expected 'folder frame side', got 2 fields"),
        (f"{DRIVE} 3 l extra", "expected 'folder frame side', got 4 fields"),
        (f"{DRIVE} three l", "frame 'three' is not a non-negative integer"),
        (f"{DRIVE} 3 left", "side 'left' must be 'l' or 'r'"),
    ],
)
def test_read_split_file_rejects_bad_lines(tmp_path: Path, line: str, message: str) -> None:
    split = write_split(tmp_path / "split.txt", [f"{DRIVE} 1 l", line])
    with pytest.raises(DataError, match=rf"split\.txt:2: '{line}': {message}"):
        read_split_file(split)


def test_read_poses_file(tmp_path: Path) -> None:
    path = tmp_path / "09.txt"
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0.5 0 1 0 0 0 0 1 2.5\n")
    poses = read_poses_file(path)
    assert poses.shape == (2, 4, 4) and poses.dtype == np.float64
    np.testing.assert_array_equal(poses[1, :, 3], [0.5, 0, 2.5, 1])
    np.testing.assert_array_equal(poses[:, 3], [[0, 0, 0, 1], [0, 0, 0, 1]])


def test_read_poses_file_rejects_wrong_count(tmp_path: Path) -> None:
    path = tmp_path / "09.txt"
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(DataError, match=r"09\.txt:2: expected 12 numbers"):
        read_poses_file(path)


# --- raw dataset --------------------------------------------------------------------------------


def test_raw_sample_contract(raw_root: Path) -> None:
    dataset = raw_dataset(
        raw_root, [(2, "l")], frame_ids=(0, -1, 1, "s"), load_depth=True, depth_shape=(32, 64)
    )
    item = dataset[0]
    expected = {"color", "color_aug", "K", "inv_K", "stereo_T", "depth_gt", "index", "flipped"}
    assert set(item) == expected
    for scale in range(SCALES):
        for key in ("color", "color_aug"):
            images = item[key][scale]
            assert images.shape == (4, 3, IMAGE_H >> scale, IMAGE_W >> scale)
            assert images.dtype == torch.float32
            assert 0.0 <= images.min() and images.max() <= 1.0
    # Frames follow frame_ids; scale 0 is the image itself here (same size).
    for position, (frame, side) in enumerate([(2, "l"), (1, "l"), (3, "l"), (2, "r")]):
        assert torch.equal(item["color"][0][position], image_tensor(raw_root, frame, side))
    assert torch.equal(item["color_aug"][0], item["color"][0])  # not training
    assert item["K"].shape == item["inv_K"].shape == (SCALES, 4, 4)
    assert item["K"].dtype == item["inv_K"].dtype == torch.float32
    torch.testing.assert_close(item["K"] @ item["inv_K"], torch.eye(4).expand(SCALES, 4, 4))
    assert item["stereo_T"].shape == (4, 4) and item["stereo_T"][0, 3] == pytest.approx(-0.1)
    assert item["depth_gt"].shape == (1, 32, 64) and item["depth_gt"].dtype == torch.float32
    expected_depth = generate_depth_map(
        raw_root / DATE, raw_root / DRIVE / "velodyne_points/data/0000000002.bin"
    )
    np.testing.assert_array_equal(item["depth_gt"][0].numpy(), expected_depth.astype(np.float32))
    assert item["index"] == 0 and item["flipped"] is False


def test_raw_depth_resized_nearest(raw_root: Path) -> None:
    depth = raw_dataset(
        raw_root, [(2, "l")], frame_ids=(0,), load_depth=True, depth_shape=(64, 128)
    )[0]["depth_gt"]
    assert depth.shape == (1, 64, 128)
    # Each pixel of the 64x32 map becomes a 2x2 block; frame 2's point ahead is 11.5 m from the camera.
    assert torch.all(depth[0, 28:30, 58:60] == 11.5)
    assert torch.count_nonzero(depth) == 2 * 4


def test_raw_samples_collate(raw_root: Path) -> None:
    dataset = raw_dataset(
        raw_root,
        [(1, "l"), (2, "r"), (3, "l")],
        frame_ids=(0, -1, 1, "s"),
        is_train=True,
        load_depth=True,
    )
    batch = next(iter(DataLoader(dataset, batch_size=3)))
    assert batch["color_aug"][3].shape == (3, 4, 3, IMAGE_H >> 3, IMAGE_W >> 3)
    assert batch["K"].shape == batch["inv_K"].shape == (3, SCALES, 4, 4)
    assert batch["stereo_T"].shape == (3, 4, 4)
    assert batch["depth_gt"].shape == (3, 1, 375, 1242)
    assert batch["index"].tolist() == [0, 1, 2] and batch["flipped"].dtype == torch.bool


@pytest.mark.parametrize(("side", "cx"), [("l", CX_LEFT), ("r", CX_RIGHT)])
def test_raw_intrinsics_per_scale(raw_root: Path, side: str, cx: float) -> None:
    k = raw_dataset(raw_root, [(2, side)], frame_ids=(0,))[0]["K"]
    for scale in range(SCALES):
        width, height = IMAGE_W >> scale, IMAGE_H >> scale
        expected = torch.tensor(
            [
                [FOCAL / CALIB_W * width, 0, cx / CALIB_W * width, 0],
                [0, FOCAL / CALIB_H * height, CY / CALIB_H * height, 0],
                [0, 0, 1, 0],
                [0, 0, 0, 1],
            ]
        )
        torch.testing.assert_close(k[scale], expected)


def test_raw_intrinsics_default_when_calib_lacks_keys(tmp_path: Path) -> None:
    root = make_raw_tree(tmp_path, calib=False)
    write_calib(root / DATE, drop=["P_rect_02"])
    k = raw_dataset(root, [(2, "l")], frame_ids=(0,))[0]["K"]
    torch.testing.assert_close(
        k[0, :3, :3],
        torch.tensor(DEFAULT_INTRINSICS, dtype=torch.float32)
        * torch.tensor([[IMAGE_W], [IMAGE_H], [1.0]]),
    )


def test_raw_flip(raw_root: Path) -> None:
    options = dict(frame_ids=(0, -1, 1, "s"), load_depth=True, depth_shape=(32, 64))
    plain = raw_dataset(raw_root, [(2, "l")], **options)[0]
    flipped = raw_dataset(
        raw_root, [(2, "l")], is_train=True, flip_prob=1, jitter_prob=0, **options
    )[0]
    assert flipped["flipped"] is True
    assert torch.equal(flipped["color"][0], plain["color"][0].flip(-1))
    assert torch.equal(flipped["color_aug"][0], flipped["color"][0])
    assert torch.equal(flipped["depth_gt"], plain["depth_gt"].flip(-1))
    for scale in range(SCALES):
        width = IMAGE_W >> scale
        assert flipped["K"][scale, 0, 2] == pytest.approx((1 - CX_LEFT / CALIB_W) * width)
        assert flipped["K"][scale, 0, 0] == plain["K"][scale, 0, 0]
    assert flipped["stereo_T"][0, 3] == pytest.approx(0.1)


def test_raw_stereo_transform_sign(raw_root: Path) -> None:
    for side, flip_prob, expected in [("l", 0, -0.1), ("r", 0, 0.1), ("r", 1, -0.1)]:
        dataset = raw_dataset(
            raw_root,
            [(2, side)],
            frame_ids=(0, "s"),
            is_train=True,
            flip_prob=flip_prob,
            jitter_prob=0,
        )
        stereo = dataset[0]["stereo_T"]
        assert stereo[0, 3] == pytest.approx(expected)
        torch.testing.assert_close(stereo[:, :3], torch.eye(4)[:, :3])


def test_raw_jitter_is_the_same_for_every_frame(tmp_path: Path) -> None:
    root = make_raw_tree(tmp_path, same_image=True)
    dataset = raw_dataset(root, [(2, "r")], is_train=True, flip_prob=0, jitter_prob=1)
    torch.manual_seed(0)
    item = dataset[0]
    for scale in range(SCALES):
        augmented = item["color_aug"][scale]
        assert not torch.equal(augmented, item["color"][scale])
        assert torch.equal(augmented[0], augmented[1]) and torch.equal(augmented[0], augmented[2])
        # contiguous like the un-jittered frames (the hue adjustment alone leaves channels-last)
        assert augmented.is_contiguous() and item["color"][scale].is_contiguous()


def test_raw_jitter_brightness_applies_one_factor(
    raw_root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    brightness_only = (torch.tensor([3, 2, 0, 1]), 1.1, 1.0, 1.0, 0.0)
    monkeypatch.setattr(
        transforms.ColorJitter, "get_params", staticmethod(lambda *ranges: brightness_only)
    )
    item = raw_dataset(raw_root, [(2, "l")], is_train=True, flip_prob=0, jitter_prob=1)[0]
    for scale in range(SCALES):
        color = item["color"][scale]
        torch.testing.assert_close(
            item["color_aug"][scale], (color * 1.1).clamp(0, 1), atol=1e-5, rtol=0
        )


def test_raw_augmentation_is_seedable(raw_root: Path) -> None:
    dataset = raw_dataset(raw_root, [(2, "l")], is_train=True)
    draws = []
    for _ in range(2):
        random.seed(5)
        torch.manual_seed(5)
        draws.append([dataset[0] for _ in range(6)])
    for first, second in zip(*draws, strict=True):
        assert first["flipped"] == second["flipped"]
        assert torch.equal(first["color_aug"][1], second["color_aug"][1])
    assert len({item["flipped"] for item in draws[0]}) == 2  # both outcomes drawn


def test_raw_no_augmentation_unless_training(raw_root: Path) -> None:
    item = raw_dataset(raw_root, [(2, "l")], flip_prob=1, jitter_prob=1)[0]
    assert item["flipped"] is False
    assert torch.equal(item["color_aug"][2], item["color"][2])


def test_raw_detects_png_and_jpg(tmp_path: Path) -> None:
    root = make_raw_tree(tmp_path, frames=range(3))
    make_raw_tree(tmp_path, frames=range(3, 5), ext=".jpg")
    item = raw_dataset(root, [(1, "l"), (3, "l")])[1]  # frame 3 needs png 2 and jpg 3, 4
    jpg = TF.to_tensor(Image.open(root / DRIVE / "image_02" / "data" / "0000000003.jpg"))
    assert torch.equal(item["color"][0][0], jpg)
    assert torch.equal(item["color"][0][1], image_tensor(root, 2, "l"))
    assert raw_dataset(root, [(4, "l")], frame_ids=(0,), img_ext="jpg")[0]["color"][0].shape[0] == 1
    with pytest.raises(DataError, match=r"0000000004\.png \(frame 1\)"):
        raw_dataset(root, [(3, "l")], img_ext="png")


def test_raw_corrupt_image_fails_when_read(raw_root: Path) -> None:
    path = raw_root / DRIVE / "image_02" / "data" / "0000000002.png"
    path.write_bytes(np.random.default_rng(2).bytes(300))
    # The file exists, so construction succeeds; decoding fails at the first read.
    dataset = raw_dataset(raw_root, [(2, "l")], frame_ids=(0,))
    with pytest.raises(DataError, match=r"0000000002\.png: cannot decode image"):
        dataset[0]


def test_raw_truncated_image_fails_when_read(tmp_path: Path) -> None:
    root = make_raw_tree(tmp_path)
    path = root / DRIVE / "image_02" / "data" / "0000000002.png"
    noise = np.random.default_rng(3).integers(0, 255, (IMAGE_H, IMAGE_W, 3))
    write_image(path, noise)  # noise does not compress: half the file is half the pixels
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    dataset = raw_dataset(root, [(2, "l")], frame_ids=(0,))
    with pytest.raises(DataError, match=r"0000000002\.png: cannot decode image"):
        dataset[0]


def test_raw_missing_frame_reported_at_construction(raw_root: Path, tmp_path: Path) -> None:
    split = write_split(tmp_path / "split.txt", [f"{DRIVE} 2 l", f"{DRIVE} 9 l"])
    with pytest.raises(
        DataError, match=r"(?s)Problems in the split \(1\).*split\.txt:2: .* 9 l.*0000000009\.png"
    ):
        KittiRawDataset(raw_root, split, IMAGE_H, IMAGE_W, frame_ids=(0,))


def test_raw_missing_neighbours_all_reported_at_once(raw_root: Path, tmp_path: Path) -> None:
    lines = [f"{DRIVE} 0 l", f"{DRIVE} 2 l", f"{DRIVE} 4 l", f"{DRIVE} 4 r"]
    split = write_split(tmp_path / "split.txt", lines)
    with pytest.raises(DataError) as caught:
        KittiRawDataset(raw_root, split, IMAGE_H, IMAGE_W, is_train=True)
    message = str(caught.value)
    assert message.startswith("Problems in the split (3):")
    for number, missing in [
        (1, "image_02/data/-000000001"),
        (3, "image_02/data/0000000005"),
        (4, "image_03/data/0000000005"),
    ]:
        assert f"split.txt:{number}: " in message and missing in message
    assert "split.txt:2" not in message
    assert "use frame_ids that they satisfy" in message


def test_raw_many_problems_are_summarised(raw_root: Path) -> None:
    with pytest.raises(DataError, match=r"Problems in the split \(25, first 20 shown\)"):
        raw_dataset(raw_root, [(frame, "l") for frame in range(10, 35)], frame_ids=(0,))


def test_raw_missing_stereo_partner(tmp_path: Path) -> None:
    root = make_raw_tree(tmp_path)
    (root / DRIVE / "image_03" / "data" / "0000000002.png").unlink()
    with pytest.raises(DataError, match=r"image_03/data/0000000002\.png\|\.jpg \(frame 's'\)"):
        raw_dataset(root, [(2, "l")], frame_ids=(0, "s"))


def test_raw_missing_calib_file(tmp_path: Path) -> None:
    root = make_raw_tree(tmp_path, calib=False)
    with pytest.raises(
        DataError, match=rf"{DATE}/calib_cam_to_cam\.txt: calibration file not found"
    ):
        raw_dataset(root, [(2, "l"), (3, "l")], frame_ids=(0,))


def test_raw_missing_velodyne_reported_at_construction(raw_root: Path) -> None:
    (raw_root / DRIVE / "velodyne_points" / "data" / "0000000003.bin").unlink()
    with pytest.raises(DataError, match=r"0000000003\.bin \(LiDAR scan\)"):
        raw_dataset(raw_root, [(2, "l"), (3, "l")], frame_ids=(0,), load_depth=True)


# --- odometry dataset ---------------------------------------------------------------------------


def make_odom_tree(root: Path, calib: bool = True) -> Path:
    sequence = root / "sequences" / "09"
    texture = np.random.default_rng(4).integers(0, 255, (IMAGE_H, IMAGE_W, 3))
    for camera in ("image_2", "image_3"):
        for frame in range(3):
            write_image(sequence / camera / f"{frame:06d}.png", texture)
    if calib:
        lines = [f"P{n}: 20 0 {14 + n} 0 0 20 7 0 0 0 1 0" for n in range(4)] + ["Tr: " + "0 " * 12]
        (sequence / "calib.txt").write_text("\n".join(lines) + "\n")
    return root


def test_odom_dataset(tmp_path: Path) -> None:
    root = make_odom_tree(tmp_path / "odom")
    split = write_split(tmp_path / "split.txt", ["9 1 l", "9 1 r"])
    dataset = KittiOdomDataset(root, split, IMAGE_H, IMAGE_W, frame_ids=(0, -1, 1, "s"))
    left, right = dataset[0], dataset[1]
    assert left["color"][1].shape == (4, 3, IMAGE_H // 2, IMAGE_W // 2)
    # P2 / P3 over the 32x16 image, times the 32x16 scale-0 size: the pixel values themselves.
    torch.testing.assert_close(
        left["K"][0, :3, :3], torch.tensor([[20.0, 0, 16], [0, 20, 7], [0, 0, 1]])
    )
    assert right["K"][0, 0, 2] == pytest.approx(17.0)
    assert right["stereo_T"][0, 3] == pytest.approx(0.1)


def test_odom_default_intrinsics_without_calib(tmp_path: Path) -> None:
    root = make_odom_tree(tmp_path, calib=False)
    k = KittiOdomDataset(root, [SplitEntry("9", 1, "l")], IMAGE_H, IMAGE_W, frame_ids=(0,))[0]["K"]
    expected = DEFAULT_INTRINSICS * np.array([[IMAGE_W >> 1], [IMAGE_H >> 1], [1]])
    np.testing.assert_allclose(k[1, :3, :3].numpy(), expected, rtol=1e-6)


def test_odom_rejects_depth_and_raw_lines(tmp_path: Path) -> None:
    root = make_odom_tree(tmp_path)
    with pytest.raises(DataError, match="no LiDAR ground truth"):
        KittiOdomDataset(root, [SplitEntry("9", 1, "l")], IMAGE_H, IMAGE_W, load_depth=True)
    with pytest.raises(DataError, match="not a sequence number"):
        KittiOdomDataset(root, [SplitEntry(DRIVE, 1, "l")], IMAGE_H, IMAGE_W)


def test_odom_missing_neighbour(tmp_path: Path) -> None:
    root = make_odom_tree(tmp_path / "odom")
    split = write_split(tmp_path / "split.txt", ["9 2 l"])
    with pytest.raises(DataError, match=r"split\.txt:1: .*image_2/000003\.png"):
        KittiOdomDataset(root, split, IMAGE_H, IMAGE_W)


# --- ground truth export ------------------------------------------------------------------------


def test_export_lidar_ground_truth_round_trip(raw_root: Path, tmp_path: Path) -> None:
    split = write_split(tmp_path / "split.txt", [f"{DRIVE} 1 l", f"{DRIVE} 0000000002 r"])
    out = export_ground_truth(raw_root, split, tmp_path / "gt" / "gt.npz", progress=False)
    assert out == tmp_path / "gt" / "gt.npz"
    assert [p.name for p in out.parent.iterdir()] == ["gt.npz"]  # no temporary file left
    maps = load_ground_truth(out)
    for depth, (frame, cam) in zip(maps, [(1, 2), (2, 3)], strict=True):
        scan = raw_root / DRIVE / "velodyne_points" / "data" / f"{frame:010d}.bin"
        expected = generate_depth_map(raw_root / DATE, scan, cam, vel_depth=True)
        assert depth.dtype == np.float32
        np.testing.assert_array_equal(depth, expected.astype(np.float32))
    assert maps[0][14, 29] == 11.0  # LiDAR x of frame 1's point straight ahead
    assert load_ground_truth_lines(out) == [f"{DRIVE} 1 l", f"{DRIVE} 2 r"]
    with np.load(out, allow_pickle=False) as npz:
        assert npz["lines"].dtype.kind == "U"
        assert str(npz["source"]) == "lidar" and str(npz["duplicates"]) == "reference"


def test_export_annotated_ground_truth_round_trip(raw_root: Path, tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    stored = {}
    for frame in (1, 3):
        stored[frame] = rng.integers(0, 20000, (CALIB_H, CALIB_W)).astype(np.uint16)
        path = raw_root / DRIVE / "proj_depth" / "groundtruth" / "image_02" / f"{frame:010d}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_uint16_png(path, stored[frame])
    split = write_split(tmp_path / "split.txt", [f"{DRIVE} 3 l", f"{DRIVE} 1 l"])
    out = export_ground_truth(
        raw_root, split, tmp_path / "gt.npz", source="annotated", progress=False
    )
    maps = load_ground_truth(out)
    for depth, frame in zip(maps, (3, 1), strict=True):
        assert depth.dtype == np.float32
        np.testing.assert_array_equal(depth, stored[frame].astype(np.float32) / 256)
    with np.load(out, allow_pickle=False) as npz:
        assert str(npz["source"]) == "annotated"


def test_export_reports_missing_inputs_before_writing(raw_root: Path, tmp_path: Path) -> None:
    (raw_root / DRIVE / "velodyne_points" / "data" / "0000000002.bin").unlink()
    split = write_split(tmp_path / "split.txt", [f"{DRIVE} 1 l", f"{DRIVE} 2 l"])
    with pytest.raises(DataError, match=r"split\.txt:2: .*0000000002\.bin"):
        export_ground_truth(raw_root, split, tmp_path / "gt.npz", progress=False)
    with pytest.raises(DataError, match=r"proj_depth/groundtruth/image_02/0000000001\.png"):
        export_ground_truth(
            raw_root, split, tmp_path / "gt.npz", source="annotated", progress=False
        )
    assert not (tmp_path / "gt.npz").exists()


def test_export_rejects_odometry_lines(raw_root: Path, tmp_path: Path) -> None:
    split = write_split(tmp_path / "split.txt", ["9 0 l"])
    with pytest.raises(DataError, match=r"split\.txt:1: .*odometry.*no LiDAR ground truth"):
        export_ground_truth(raw_root, split, tmp_path / "gt.npz", progress=False)


def test_load_ground_truth_rejects_other_files(tmp_path: Path) -> None:
    np.savez(tmp_path / "bad.npz", data=np.zeros(3))
    with pytest.raises(
        DataError, match=r"bad\.npz: .*key 'lines' is missing.*hybrid-depth export-gt"
    ):
        load_ground_truth(tmp_path / "bad.npz")
    np.savez(tmp_path / "pickled.npz", lines=np.array([f"{DRIVE} 1 l"], dtype=object))
    with pytest.raises(DataError, match=r"pickled\.npz: key 'lines' cannot be read safely"):
        load_ground_truth(tmp_path / "pickled.npz")
    (tmp_path / "text.npz").write_text("not an archive")
    with pytest.raises(DataError, match=r"text\.npz: not a ground-truth export"):
        load_ground_truth(tmp_path / "text.npz")
