"""BEVDet's input pipeline on the nuScenes-format world, checked against the devkit's boxes and
against the maps the augmentations claim to be."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
import torch
from PIL import Image

from hybriddepth.bev.data import (
    CAMERAS,
    Augmentation,
    NuScenesBEVDataset,
    bev_affine,
    collate,
    image_affine,
    resample,
    transform_boxes,
)
from hybriddepth.data.synthetic import nuscenes as N


@pytest.mark.parametrize(
    "source, augmentation, seed",
    [((99, 176), Augmentation(), s) for s in range(5)] + [((160, 400), None, 0)],
)
def test_the_warped_image_moves_each_pixel_where_the_affine_map_says(source, augmentation, seed):
    """A dot (a 3x3 block where the image shrinks 0.44x, as nuScenes' to BEVDet's, through
    an antialiasing resize first) lands, by its centroid, where the map sends its centre: pixel
    centres stay integers."""
    rng = random.Random(seed)
    A = image_affine(source, (64, 176), augmentation, rng)
    radius = 1 if augmentation is None else 0
    for _ in range(3):
        p = np.array(
            [rng.randrange(20, source[1] - 20), rng.randrange(source[0] // 2, source[0] - 4), 1.0]
        )
        q = A @ p
        if not (2 <= q[0] < 174 and 2 <= q[1] < 62):
            continue
        dot = np.zeros(source, np.uint8)
        dot[
            int(p[1]) - radius : int(p[1]) + radius + 1, int(p[0]) - radius : int(p[0]) + radius + 1
        ] = 255
        warped = np.asarray(resample(Image.fromarray(dot), A, (64, 176)), np.float64)
        v, u = np.indices(warped.shape)
        centre = np.array([(u * warped).sum(), (v * warped).sum()]) / warped.sum()
        np.testing.assert_allclose(centre, q[:2], atol=0.12)


def test_at_test_time_the_image_is_resized_and_cropped_at_the_bottom_centred():
    A = image_affine((900, 1600), (256, 704), None, random.Random(0))
    scale = 704 / 1600
    np.testing.assert_allclose(A, [[scale, 0, 0], [0, scale, -(396 - 256)], [0, 0, 1]])


def _corners(boxes):
    x, y, w, length, yaw = boxes[:, 0], boxes[:, 1], boxes[:, 3], boxes[:, 4], boxes[:, 6]
    out = []
    for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        dx, dy = a * length / 2, b * w / 2
        out.append(
            np.stack(
                [x + np.cos(yaw) * dx - np.sin(yaw) * dy, y + np.sin(yaw) * dx + np.cos(yaw) * dy],
                1,
            )
        )
    return np.stack(out, 1)  # (n, 4, 2)


@pytest.mark.parametrize("seed", range(8))
def test_the_bev_augmentation_moves_boxes_as_it_moves_their_corners(seed):
    rng = random.Random(seed)
    bda = bev_affine(Augmentation(bev_flip=0.5), rng)
    boxes = np.array(
        [
            [3.0, -2.0, 0.8, 1.8, 4.5, 1.6, 0.4, 5.0, 2.0],
            [-9.0, 6.0, 0.7, 0.6, 0.5, 1.8, -2.6, 1.0, 0.0],
        ]
    )
    moved = transform_boxes(boxes, bda)
    expected = _corners(boxes) @ bda[:2, :2].T
    found = _corners(moved)
    # the same four corners (a flip reverses their order)
    for e, f in zip(expected, found, strict=True):
        assert (
            min(np.abs(np.roll(f, k, 0) - e).max() for k in range(4)) < 1e-9
            or min(np.abs(np.roll(f[::-1], k, 0) - e).max() for k in range(4)) < 1e-9
        )
    np.testing.assert_allclose(moved[:, 7:], boxes[:, 7:] @ bda[:2, :2].T)
    scale = np.linalg.norm(bda[:2, 0])
    np.testing.assert_allclose(moved[:, 2], boxes[:, 2] * scale)  # BEVDet scales z as well
    np.testing.assert_allclose(moved[:, 3:6], boxes[:, 3:6] * scale)


@pytest.fixture(scope="module")
def val_set(nuscenes_world):
    return NuScenesBEVDataset(
        nuscenes_world, N.VERSION, "synthetic_val", (64, 176), ("car", "pedestrian")
    )


def test_boxes_are_the_devkit_s_in_the_ego_frame_of_the_lidar(nusc, val_set):
    from pyquaternion import Quaternion

    sample = val_set.samples[1]
    record = nusc.get("sample", sample["token"])
    ego = nusc.get(
        "ego_pose", nusc.get("sample_data", record["data"]["LIDAR_TOP"])["ego_pose_token"]
    )
    kept = [
        nusc.get_box(t)
        for t in record["anns"]
        if nusc.get("sample_annotation", t)["num_lidar_pts"] > 0
    ]
    assert len(kept) == len(sample["boxes"]) > 3
    for box, ours in zip(kept, sample["boxes"], strict=True):
        box.translate(-np.array(ego["translation"]))
        box.rotate(Quaternion(ego["rotation"]).inverse)
        np.testing.assert_allclose(ours[:3], box.center, atol=1e-9)
        np.testing.assert_allclose(ours[3:6], box.wlh)
        assert math.isclose(ours[6], box.orientation.yaw_pitch_roll[0], abs_tol=1e-9)


def test_a_sample_holds_the_six_cameras_in_bevdets_order_and_batches(val_set):
    item = val_set[0]
    assert (
        item["images"].shape == (6, 3, 64, 176)
        and 0 <= item["images"].min() <= item["images"].max() <= 1
    )
    mounts = item["geometry"]["camera_to_ego"]
    for k, channel in enumerate(CAMERAS):
        np.testing.assert_allclose(mounts[k].numpy(), N.sensor_to_ego(channel), atol=1e-6)
    batch = collate([val_set[0], val_set[1]])
    assert batch["images"].shape == (2, 6, 3, 64, 176)
    assert batch["geometry"]["post_rotation"].shape == (2, 6, 3, 3)
    assert len(batch["boxes"]) == 2 and batch["boxes"][0].shape[1] == 9
    torch.testing.assert_close(batch["geometry"]["bev_augmentation"][0], torch.eye(3))


def test_the_draws_come_from_torchs_generator(nuscenes_world):
    train = NuScenesBEVDataset(
        nuscenes_world, N.VERSION, "synthetic_train", (64, 176), ("car",), Augmentation()
    )
    torch.manual_seed(3)
    first, second = train[0], train[0]
    torch.manual_seed(3)
    again = train[0]
    torch.testing.assert_close(first["images"], again["images"])
    torch.testing.assert_close(first["boxes"], again["boxes"])
    assert not torch.equal(
        first["geometry"]["bev_augmentation"], second["geometry"]["bev_augmentation"]
    )


def test_a_split_the_world_lacks_is_named(nuscenes_world):
    from hybriddepth.errors import ConfigError

    with pytest.raises(ConfigError, match="split 'nope'"):
        NuScenesBEVDataset(nuscenes_world, N.VERSION, "nope", (64, 176), ("car",))
