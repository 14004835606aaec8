"""The raw and odometry datasets: the sample contract, intrinsics per scale, flips, stereo,
jitter, image formats, and the problems reported at construction."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
import torch
import torchvision.transforms.functional as TF
from PIL import Image
from torch.utils.data import DataLoader

from hybriddepth.data import transforms
from hybriddepth.data.kitti import (
    DEFAULT_INTRINSICS,
    KittiOdomDataset,
    KittiRawDataset,
    SplitEntry,
    generate_depth_map,
)
from hybriddepth.errors import DataError
from support.kitti_files import (
    CALIB_H,
    CALIB_W,
    CX_LEFT,
    CX_RIGHT,
    CY,
    DATE,
    DRIVE,
    FOCAL,
    IMAGE_H,
    IMAGE_W,
    SCALES,
    image_tensor,
    make_raw_tree,
    raw_dataset,
    write_calib,
    write_image,
    write_split,
)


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
