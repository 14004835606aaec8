"""The nuScenes input pipeline of BEVDet: per sample the six cameras' images, intrinsics and
mountings, the image augmentation as the matrix it is, the BEV augmentation, and the ground-truth
boxes in the ego frame, read through the nuscenes-devkit.

Image augmentation (BEVDet's ``img_aug``): the image resized by ``W / W0`` plus a draw from
``resize_range``, cropped to (H, W) at the bottom and at a random column, flipped, rotated by
up to ``rotate_degrees``; without augmentation, resized by ``W / W0`` and cropped at the bottom,
centred. It is one affine map of pixels, ``post_rotation @ (u, v, 1) + post_translation``, and
the image is resampled by exactly that map. BEV augmentation (BEVDet's ``bda``): a rotation of
up to ``bev_rotate_degrees``, a scale in ``bev_scale_range``, flips of x and y; applied to the
boxes and given to the view transformer for the lifted points.

Boxes: (x, y, z, w, l, h, yaw, vx, vy) in the ego frame of the sample's LiDAR, the z of the
box's centre; only boxes with points in them (BEVDet's ``valid_flag``) of the given classes.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image

from hybriddepth.bev.devkit import load_nuscenes
from hybriddepth.errors import ConfigError, DataError

CAMERAS = (
    "CAM_FRONT_LEFT",
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK_LEFT",
    "CAM_BACK",
    "CAM_BACK_RIGHT",
)  # BEVDet's order


@dataclass(frozen=True)
class Augmentation:
    """BEVDet-R50's training augmentation (``ida_aug_conf``, ``bda_aug_conf``)."""

    resize_range: tuple[float, float] = (-0.06, 0.11)
    rotate_degrees: float = 5.4
    flip: bool = True
    bev_rotate_degrees: float = 22.5
    bev_scale_range: tuple[float, float] = (0.95, 1.05)
    bev_flip: float = 0.5  # probability of each of the x and y flips


def image_affine(
    source: tuple[int, int],
    target: tuple[int, int],
    augmentation: Augmentation | None,
    rng: random.Random,
) -> np.ndarray:
    """The 3x3 pixel map (last row 0, 0, 1) of an image of ``source`` (H, W) to the network's
    ``target`` (H, W) input, drawn as the module says (None: the test-time one)."""
    (h0, w0), (h, w) = source, target
    scale = w / w0
    if augmentation is not None:
        scale += rng.uniform(*augmentation.resize_range)
    new_h, new_w = int(h0 * scale), int(w0 * scale)
    crop_top = new_h - h  # the bottom of the image is kept
    crop_left = int(rng.uniform(0, max(0, new_w - w))) if augmentation else max(0, new_w - w) // 2
    A = np.array([[scale, 0.0, -crop_left], [0.0, scale, -crop_top], [0.0, 0.0, 1.0]])
    if augmentation is not None:
        if augmentation.flip and rng.random() < 0.5:
            A = np.array([[-1.0, 0.0, w - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ A
        angle = math.radians(rng.uniform(-augmentation.rotate_degrees, augmentation.rotate_degrees))
        c, s = math.cos(angle), math.sin(angle)
        centre = np.array([(w - 1) / 2, (h - 1) / 2])
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        R[:2, 2] = centre - R[:2, :2] @ centre
        A = R @ A
    return A


def warp_image(image: Image.Image, A: np.ndarray, size: tuple[int, int]) -> Image.Image:
    """``image`` resampled (bilinear) so that its pixel p lands at ``A @ p``; (H, W) ``size``.
    Pixel centres are at integer coordinates, as the cameras' intrinsics have them."""
    inverse = np.linalg.inv(A)
    # PIL's AFFINE samples the input at inverse @ (x + 0.5, y + 0.5) - 0.5 in centre coordinates
    shift = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
    coefficients = (shift @ inverse @ np.linalg.inv(shift))[:2].ravel()
    return image.transform(
        (size[1], size[0]), Image.Transform.AFFINE, tuple(coefficients), Image.Resampling.BILINEAR
    )


def resample(image: Image.Image, A: np.ndarray, size: tuple[int, int]) -> Image.Image:
    """``warp_image``, an image the map shrinks first resized by PIL's (antialiasing) resize to
    about the map's scale, as BEVDet resizes, the rest of the map applied to that."""
    scale = float(np.sqrt(abs(np.linalg.det(A[:2, :2]))))
    if scale >= 1.0:
        return warp_image(image, A, size)
    width, height = image.size
    small = (max(1, round(width * scale)), max(1, round(height * scale)))
    # pixel centres at integers: x -> (x + 0.5) * small / size - 0.5
    sx, sy = small[0] / width, small[1] / height
    shrink = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    resized = image.resize(small, Image.Resampling.BILINEAR)
    return warp_image(resized, A @ np.linalg.inv(shrink), size)


def bev_affine(augmentation: Augmentation | None, rng: random.Random) -> np.ndarray:
    """BEVDet's ``bda`` (3x3, on ego points): flips @ scale @ rotation; identity without."""
    if augmentation is None:
        return np.eye(3)
    angle = math.radians(
        rng.uniform(-augmentation.bev_rotate_degrees, augmentation.bev_rotate_degrees)
    )
    c, s = math.cos(angle), math.sin(angle)
    rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    scale = rng.uniform(*augmentation.bev_scale_range)
    flips = np.diag(
        [
            -1.0 if rng.random() < augmentation.bev_flip else 1.0,
            -1.0 if rng.random() < augmentation.bev_flip else 1.0,
            1.0,
        ]
    )
    return flips @ (scale * rotation)


def transform_boxes(boxes: np.ndarray, bda: np.ndarray) -> np.ndarray:
    """Boxes (n, 9) under the BEV map ``bda`` (a rotation about z, scaled in all three axes as
    BEVDet's, with flips of x and y)."""
    out = boxes.copy()
    out[:, :3] = boxes[:, :3] @ bda.T
    out[:, 3:6] = boxes[:, 3:6] * abs(np.linalg.det(bda)) ** (1 / 3)  # BEVDet scales all three
    heading = np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6])], 1) @ bda[:2, :2].T
    out[:, 6] = np.arctan2(heading[:, 1], heading[:, 0])
    out[:, 7:9] = boxes[:, 7:9] @ bda[:2, :2].T
    return out


def _quaternion_matrix(q) -> np.ndarray:
    from pyquaternion import Quaternion

    return Quaternion(q).rotation_matrix


def _transform(record: dict) -> np.ndarray:
    """4x4 of a devkit record with ``rotation`` (w, x, y, z) and ``translation``."""
    pose = np.eye(4)
    pose[:3, :3] = _quaternion_matrix(record["rotation"])
    pose[:3, 3] = record["translation"]
    return pose


class NuScenesBEVDataset(torch.utils.data.Dataset):
    """The samples of ``split`` (a devkit split name or custom split) of a nuScenes-layout root."""

    def __init__(
        self,
        dataroot: str | Path,
        version: str,
        split: str,
        image_size: tuple[int, int],
        classes: tuple[str, ...],
        augmentation: Augmentation | None = None,
    ):
        from nuscenes.eval.detection.utils import category_to_detection_name
        from nuscenes.utils.splits import get_scenes_of_split

        if len(image_size) != 2 or any(s < 16 or s % 16 for s in image_size):
            raise ConfigError(
                f"data.image_size={list(image_size)}: give [H, W], multiples of 16 (the image "
                "features' stride), e.g. [256, 704]"
            )
        self.root, self.image_size, self.classes = Path(dataroot), tuple(image_size), classes
        self.augmentation = augmentation
        nusc = load_nuscenes(dataroot, version)
        try:
            scenes = set(get_scenes_of_split(split, nusc))
        except ValueError as err:
            raise ConfigError(f"split {split!r}: {err}") from err
        self.samples = []
        for sample in nusc.sample:
            if nusc.get("scene", sample["scene_token"])["name"] not in scenes:
                continue
            lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
            ego = nusc.get("ego_pose", lidar["ego_pose_token"])
            to_ego = _quaternion_matrix(ego["rotation"]).T
            global_to_ego = np.linalg.inv(_transform(ego))
            cameras = []
            for channel in CAMERAS:
                record = nusc.get("sample_data", sample["data"][channel])
                sensor = nusc.get("calibrated_sensor", record["calibrated_sensor_token"])
                # the camera's mounting on the ego at its own instant, into the LiDAR's ego
                # frame (BEVDet's sensor2keyego): the car moves between the two
                camera_ego = _transform(nusc.get("ego_pose", record["ego_pose_token"]))
                cameras.append(
                    {
                        "path": self.root / record["filename"],
                        "K": np.asarray(sensor["camera_intrinsic"], np.float64),
                        "camera_to_ego": global_to_ego @ camera_ego @ _transform(sensor),
                    }
                )
            boxes, labels = [], []
            for token in sample["anns"]:
                a = nusc.get("sample_annotation", token)
                name = category_to_detection_name(a["category_name"])
                if name not in classes or a["num_lidar_pts"] + a["num_radar_pts"] == 0:
                    continue
                centre = to_ego @ (np.asarray(a["translation"]) - ego["translation"])
                heading = to_ego @ _quaternion_matrix(a["rotation"])[:, 0]
                velocity = nusc.box_velocity(token)
                velocity = np.zeros(3) if np.isnan(velocity).any() else to_ego @ velocity
                w, length, h = a["size"]
                yaw = math.atan2(heading[1], heading[0])
                boxes.append([*centre, w, length, h, yaw, velocity[0], velocity[1]])
                labels.append(name)
            self.samples.append(
                {
                    "token": sample["token"],
                    "cameras": cameras,
                    "boxes": np.asarray(boxes, np.float64).reshape(-1, 9),
                    "labels": labels,
                }
            )
        if not self.samples:
            raise DataError(f"split {split!r} of {self.root / version} has no samples")

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict[str, Any]:
        sample = self.samples[index]
        # the draws come from torch's generator, which each loader worker has seeded its own
        # way every epoch, and which a resumed run restores
        rng = random.Random(int(torch.randint(0, 2**62, ())) if self.augmentation else 0)
        images, Ks, mounts, rotations, translations = [], [], [], [], []
        for camera in sample["cameras"]:
            try:
                image = Image.open(camera["path"]).convert("RGB")
            except (OSError, ValueError) as err:
                raise DataError(f"{camera['path']}: cannot read the image ({err})") from err
            A = image_affine(image.size[::-1], self.image_size, self.augmentation, rng)
            warped = np.asarray(resample(image, A, self.image_size), np.float32) / 255.0
            images.append(torch.from_numpy(warped).permute(2, 0, 1))
            rotation = np.eye(3)
            rotation[:2, :2] = A[:2, :2]
            Ks.append(camera["K"])
            mounts.append(camera["camera_to_ego"])
            rotations.append(rotation)
            translations.append(np.array([A[0, 2], A[1, 2], 0.0]))
        bda = bev_affine(self.augmentation, rng)
        as_tensor = lambda arrays: torch.from_numpy(np.stack(arrays)).float()  # noqa: E731
        return {
            "token": sample["token"],
            "images": torch.stack(images),
            "geometry": {
                "intrinsics": as_tensor(Ks),
                "camera_to_ego": as_tensor(mounts),
                "post_rotation": as_tensor(rotations),
                "post_translation": as_tensor(translations),
                "bev_augmentation": torch.from_numpy(bda).float(),
            },
            "boxes": torch.from_numpy(transform_boxes(sample["boxes"], bda)).float(),
            "labels": list(sample["labels"]),
        }


def collate(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """A batch: images and geometry stacked, boxes and labels as lists."""
    return {
        "token": [s["token"] for s in samples],
        "images": torch.stack([s["images"] for s in samples]),
        "geometry": {
            key: torch.stack([s["geometry"][key] for s in samples])
            for key in samples[0]["geometry"]
        },
        "boxes": [s["boxes"] for s in samples],
        "labels": [s["labels"] for s in samples],
    }
