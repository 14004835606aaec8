"""The procedural world in the nuScenes layout, for BEV detection (``hybrid-depth synth-nuscenes``).

Written under ``out`` so that the nuscenes-devkit loads it unmodified::

    samples/CAM_{FRONT,FRONT_RIGHT,FRONT_LEFT,BACK,BACK_LEFT,BACK_RIGHT}/<scene>__<channel>__<us>.jpg
    samples/LIDAR_TOP/<scene>__LIDAR_TOP__<us>.pcd.bin   float32 (N, 5): x, y, z, intensity, ring
    depth/<channel>/<scene>__<channel>__<us>.png    uint16 camera z * 256 (0: sky); not nuScenes'
    maps/<token>.png                               drivable area, 0.1 m per pixel (the devkit's)
    <version>/{category,attribute,visibility,instance,sensor,calibrated_sensor,ego_pose,log,
               scene,sample,sample_data,sample_annotation,map}.json, splits.json
    world.json                                     what was generated, with the seed

Each scene is one drive of the procedural world (``scene.make_scene`` with turned cars and
pedestrians), 10 Hz, with keyframes (samples) at 2 Hz as nuScenes: six cameras around the ego
car at nuScenes' mounting positions and fields of view, and a 32-beam spinning LiDAR on the roof,
all sampled at the keyframe's instant. Annotated, within ``ANNOTATION_RANGE`` of the ego car
(each box the object grown by ``ANNOTATION_MARGIN``):

- ``vehicle.car``: parked cars (at up to 0.25 rad to the road, some facing back), cars in the
  gaps between buildings (any yaw), moving cars in the other lanes (heading along their motion);
- ``human.pedestrian.adult``: people standing (any yaw) or walking along the sidewalks.

Each box carries its instance (with prev/next links across keyframes), its attribute
(``vehicle.moving`` / ``vehicle.parked``, ``pedestrian.moving`` / ``pedestrian.standing``), its
LiDAR point count (``num_lidar_pts``; no radar is simulated, ``num_radar_pts`` is 0) and its
visibility (the fraction of its silhouette the six cameras see, in nuScenes' four bins).

Frames: the world's road frame (x right, y down, z forward; ``scene``) maps to the global
frame (x east along the road, y north, z up, the ground at z = 0) of each scene's map; the ego
frame is nuScenes' (x forward, y left, z up, on the ground); cameras are x right, y down, z
forward; the LiDAR x forward, y left, z up. Splits: ``splits.json`` names ``synthetic_train``
and ``synthetic_val`` scenes (the devkit's custom splits).
"""

from __future__ import annotations

import hashlib
import itertools
import json
from collections import Counter
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from PIL import Image

from hybriddepth.data.io import write_uint16_png
from hybriddepth.data.synthetic import render
from hybriddepth.data.synthetic import scene as S
from hybriddepth.data.synthetic.world import run_drives
from hybriddepth.errors import ConfigError, check_choice
from hybriddepth.files import out_folder

VERSION = "v1.0-synthetic"
SPLITS = ("synthetic_train", "synthetic_val")
FRAMES_PER_KEYFRAME = 5  # 10 Hz frames, 2 Hz keyframes
ANNOTATION_RANGE = 60.0  # m from the ego car (x-y)
# Annotated boxes are the objects grown by this on every side, so that the LiDAR returns on an
# object's faces lie inside its box, as nuScenes' boxes are drawn around the points.
ANNOTATION_MARGIN = 0.02  # m
START_US = 1_893_456_000_000_000  # 2030-01-01, microseconds
SCENE_US = 100_000_000  # between the starts of consecutive scenes
MAP_ORIGIN = np.array([100.0, 100.0])  # global x, y of the road frame's origin
MAP_SIZE = (400.0, 200.0)  # m, x by y, at 0.1 m per pixel
MAP_RESOLUTION = 0.1

# nuScenes' rig (approximately): position on the ego car (m), yaw (degrees, left positive) and
# horizontal field of view (degrees: 1266 px focal length at 1600 px, 809 for the back camera).
CAMERAS = {
    "CAM_FRONT": ((1.70, 0.00, 1.51), 0.0, 64.6),
    "CAM_FRONT_RIGHT": ((1.55, -0.49, 1.50), -55.0, 64.6),
    "CAM_FRONT_LEFT": ((1.52, 0.49, 1.51), 55.0, 64.6),
    "CAM_BACK": ((0.03, 0.00, 1.57), 180.0, 89.4),
    "CAM_BACK_LEFT": ((1.04, 0.48, 1.56), 110.0, 64.6),
    "CAM_BACK_RIGHT": ((1.04, -0.48, 1.56), -110.0, 64.6),
}
LIDAR = "LIDAR_TOP"
LIDAR_POSITION = (0.94, 0.00, 1.84)
LIDAR_ELEVATIONS = np.linspace(-30.67, 10.67, 32)  # degrees, HDL-32E-like

CATEGORIES = {S.CAR: "vehicle.car", S.PEDESTRIAN: "human.pedestrian.adult"}
ATTRIBUTES = (  # all of nuScenes'; a box has one
    "vehicle.moving",
    "vehicle.stopped",
    "vehicle.parked",
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "pedestrian.moving",
)
VISIBILITY = (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))

# road frame -> global: x_g = z_r, y_g = -x_r, z_g = camera_height - y_r (see the module)
_ROAD_TO_GLOBAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
_CAMERA_TO_EGO = _ROAD_TO_GLOBAL  # camera (x right, y down, z forward) of a forward camera


@dataclass(frozen=True)
class NuScenesWorldConfig:
    """What to generate. Presets below; every field can be overridden."""

    width: int  # camera image width, pixels
    height: int  # camera image height, pixels
    scenes: int  # the last ``val_scenes`` are the validation split
    keyframes: int  # samples per scene, 2 Hz
    lidar_azimuths: int  # LiDAR samples per revolution and beam
    moving_cars: int = 4  # per scene, in the other lanes
    pedestrians: int = 10  # per scene, on the sidewalks
    val_scenes: int = 1
    seed: int = 0


PRESETS: dict[str, NuScenesWorldConfig] = {
    "tiny": NuScenesWorldConfig(
        width=176,
        height=99,
        scenes=3,
        keyframes=4,
        lidar_azimuths=360,
        moving_cars=2,
        pedestrians=6,
    ),
    "small": NuScenesWorldConfig(
        width=400, height=225, scenes=8, keyframes=10, lidar_azimuths=1084
    ),
    "nuscenes": NuScenesWorldConfig(
        width=1600, height=900, scenes=10, keyframes=40, lidar_azimuths=1084, val_scenes=2
    ),
}


def resolve_config(preset: str, **overrides) -> NuScenesWorldConfig:
    """A preset with the given non-None fields replaced, validated."""
    check_choice("nuScenes world preset", preset, sorted(PRESETS))
    config = replace(PRESETS[preset], **{k: v for k, v in overrides.items() if v is not None})
    if not 1 <= config.val_scenes < config.scenes:
        raise ConfigError(
            f"scenes={config.scenes}, val_scenes={config.val_scenes}: give at least one scene "
            "to each of the train and validation splits"
        )
    if config.keyframes < 2:
        raise ConfigError(f"keyframes={config.keyframes}: give 2 or more (boxes link across them)")
    if config.width < 32 or config.height < 16:
        raise ConfigError(
            f"image size {config.width}x{config.height} is too small (32x16 at least)"
        )
    return config


def token(*parts) -> str:
    """A stable 32-hex-digit token for what ``parts`` name."""
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def _quaternion_z(angle: float) -> list[float]:
    """(w, x, y, z) of a rotation by ``angle`` about z."""
    return [float(np.cos(angle / 2)), 0.0, 0.0, float(np.sin(angle / 2))]


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _matrix_to_quaternion(R: np.ndarray) -> list[float]:
    """(w, x, y, z) of a proper rotation matrix (Shepperd's method)."""
    trace = np.trace(R)
    if trace > 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0] * 4
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q) * (1 if q[0] >= 0 else -1)
    return (q / np.linalg.norm(q)).tolist()


def _pose(rotation: np.ndarray, translation) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, translation
    return pose


def camera_intrinsics(channel: str, width: int, height: int) -> np.ndarray:
    """3x3 pixel intrinsics of ``channel`` at ``width`` x ``height`` (centred principal point)."""
    focal = width / 2 / np.tan(np.deg2rad(CAMERAS[channel][2]) / 2)
    return np.array([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])


def sensor_to_ego(channel: str) -> np.ndarray:
    """4x4 sensor -> ego transform of ``channel`` (a camera or the LiDAR)."""
    if channel == LIDAR:
        return _pose(np.eye(3), LIDAR_POSITION)
    position, yaw, _ = CAMERAS[channel]
    return _pose(_rotation_z(np.deg2rad(yaw)) @ _CAMERA_TO_EGO, position)


class _Frames:
    """The transforms between one scene's road frame, the global frame and its ego poses."""

    def __init__(self, scene: S.Scene):
        self.scene = scene
        self.road_to_global = _pose(_ROAD_TO_GLOBAL, (*MAP_ORIGIN, scene.camera_height))
        self.global_to_road = np.linalg.inv(self.road_to_global)

    def ego_to_global(self, frame: int) -> np.ndarray:
        """nuScenes' ego pose at ``frame``: on the ground below the world's camera path."""
        x, _, z = self.scene.positions[frame]
        ground = self.road_to_global @ np.array([x, self.scene.camera_height, z, 1.0])
        return _pose(_rotation_z(-self.scene.yaws[frame]), ground[:3])

    def sensor_to_road(self, channel: str, frame: int) -> np.ndarray:
        return self.global_to_road @ self.ego_to_global(frame) @ sensor_to_ego(channel)


def _box_records(scene: S.Scene, frames: _Frames, frame: int) -> list[dict]:
    """The annotated boxes at ``frame``: index, category, global centre, wlh, yaw, speed."""
    boxes = scene.boxes
    lo, hi = annotated_box(scene, frame)
    ego = frames.ego_to_global(frame)[:2, 3]
    records = []
    for m in np.flatnonzero(np.isin(boxes.material, list(CATEGORIES))):
        centre_road = np.append((lo[m] + hi[m]) / 2, 1.0)
        centre = (frames.road_to_global @ centre_road)[:3]
        if np.linalg.norm(centre[:2] - ego) > ANNOTATION_RANGE:
            continue
        size = hi[m] - lo[m]
        records.append(
            {
                "index": int(m),
                "material": int(boxes.material[m]),
                "translation": centre.tolist(),
                "size": [float(size[0]), float(size[2]), float(size[1])],  # w, l, h
                "yaw": float(-boxes.yaw[m]),  # the road's turn towards +x is clockwise here
                "moving": bool(np.any(boxes.velocity[m] != 0.0)),
            }
        )
    return records


def annotated_box(scene: S.Scene, frame: int) -> tuple[np.ndarray, np.ndarray]:
    """Every box's annotated corners (M, 3) x 2 at ``frame``, in its own frame (``Boxes``)."""
    lo, hi = scene.boxes.at(frame)
    return lo - ANNOTATION_MARGIN, hi + ANNOTATION_MARGIN


def points_in_boxes(points_road: np.ndarray, scene: S.Scene, frame: int, boxes) -> np.ndarray:
    """How many of the road-frame points (N, 3) lie in each of the annotated ``boxes``
    (indices) at ``frame``."""
    lo, hi = annotated_box(scene, frame)
    counts = np.zeros(len(boxes), np.int64)
    for i, m in enumerate(boxes):
        n = len(points_road)
        local, _ = render.to_box_frames(
            points_road,
            np.zeros_like(points_road),
            np.broadcast_to(lo[m], (n, 3)),
            np.broadcast_to(hi[m], (n, 3)),
            np.full(n, scene.boxes.yaw[m]),
        )
        counts[i] = np.all((local >= lo[m]) & (local <= hi[m]), axis=1).sum()
    return counts


def _visibility_token(visible: int, silhouette: int) -> str:
    fraction = visible / silhouette if silhouette else 0.0
    for (name, _), top in zip(VISIBILITY, (0.4, 0.6, 0.8, np.inf), strict=True):
        if fraction < top:
            return name
    return VISIBILITY[-1][0]


def _ring(points: np.ndarray) -> np.ndarray:
    """Beam index of each LiDAR point (sensor frame), from its elevation."""
    elevation = np.rad2deg(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
    return np.abs(elevation[:, None] - LIDAR_ELEVATIONS[None]).argmin(1)


def _generate_scene(config: NuScenesWorldConfig, index: int, out: Path) -> dict:
    """Renders scene ``index`` and returns its table rows (tokens cross-reference)."""
    rng = np.random.default_rng([config.seed, index])
    n_frames = (config.keyframes - 1) * FRAMES_PER_KEYFRAME + 1
    scene = S.make_scene(
        rng, n_frames, config.moving_cars, turned=True, pedestrians=config.pedestrians
    )
    frames = _Frames(scene)
    name = f"scene-{index + 1:04d}"
    log = token("log", name)
    rows: dict[str, list] = {
        t: []
        for t in ("calibrated_sensor", "ego_pose", "sample", "sample_data", "sample_annotation")
    }
    calibration = {}
    for channel in (*CAMERAS, LIDAR):
        calibration[channel] = token("calibrated_sensor", name, channel)
        pose = sensor_to_ego(channel)
        K = camera_intrinsics(channel, config.width, config.height) if channel != LIDAR else None
        rows["calibrated_sensor"].append(
            {
                "token": calibration[channel],
                "sensor_token": token("sensor", channel),
                "translation": pose[:3, 3].tolist(),
                "rotation": _matrix_to_quaternion(pose[:3, :3]),
                "camera_intrinsic": [] if K is None else K.tolist(),
            }
        )
    samples = [token("sample", name, k) for k in range(config.keyframes)]
    annotations: dict[int, list[tuple[int, str]]] = {}  # box -> [(keyframe, annotation token)]
    for k in range(config.keyframes):
        frame = k * FRAMES_PER_KEYFRAME
        stamp = START_US + index * SCENE_US + frame * round(S.FRAME_DT * 1e6)
        ego_pose = token("ego_pose", name, frame)
        ego = frames.ego_to_global(frame)
        rows["ego_pose"].append(
            {
                "token": ego_pose,
                "timestamp": stamp,
                "rotation": _matrix_to_quaternion(ego[:3, :3]),
                "translation": ego[:3, 3].tolist(),
            }
        )
        rows["sample"].append(
            {
                "token": samples[k],
                "timestamp": stamp,
                "prev": samples[k - 1] if k else "",
                "next": samples[k + 1] if k + 1 < config.keyframes else "",
                "scene_token": token("scene", name),
            }
        )
        boxes = _box_records(scene, frames, frame)
        indices = [b["index"] for b in boxes]
        visible = np.zeros(len(boxes), np.int64)
        silhouette = np.zeros(len(boxes), np.int64)
        for channel in (*CAMERAS, LIDAR):
            stem = f"{name}__{channel}__{stamp}"
            pose = frames.sensor_to_road(channel, frame)
            if channel == LIDAR:
                scan = render.scan_lidar(
                    scene, frame, pose, LIDAR_ELEVATIONS, config.lidar_azimuths
                )
                road = (pose[:3, :3] @ scan[:, :3].astype(np.float64).T).T + pose[:3, 3]
                lidar_points = points_in_boxes(road, scene, frame, indices)
                cloud = np.column_stack([scan[:, :3], scan[:, 3] * 255.0, _ring(scan[:, :3])])
                filename = f"samples/{channel}/{stem}.pcd.bin"
                (out / filename).parent.mkdir(parents=True, exist_ok=True)
                cloud.astype(np.float32).tofile(out / filename)
                size = (0, 0)
            else:
                K = camera_intrinsics(channel, config.width, config.height)
                image, depth, _, hit = render.render_view(
                    scene, frame, pose, K, config.height, config.width, hits=True
                )
                visible += np.array([(hit == m).sum() for m in indices], np.int64)
                silhouette += render.silhouettes(
                    scene, frame, pose, K, config.height, config.width, indices
                )
                filename = f"samples/{channel}/{stem}.jpg"
                (out / filename).parent.mkdir(parents=True, exist_ok=True)
                Image.fromarray(np.round(image * 255).astype(np.uint8)).save(
                    out / filename, quality=95
                )
                depth_png = out / f"depth/{channel}/{stem}.png"
                depth_png.parent.mkdir(parents=True, exist_ok=True)
                scaled = np.where(np.isfinite(depth), np.round(depth * 256.0), 0.0)
                write_uint16_png(depth_png, np.clip(scaled, 0, 65535).astype(np.uint16))
                size = (config.height, config.width)
            rows["sample_data"].append(
                {
                    "token": token("sample_data", name, channel, k),
                    "sample_token": samples[k],
                    "ego_pose_token": ego_pose,
                    "calibrated_sensor_token": calibration[channel],
                    "timestamp": stamp,
                    "fileformat": "pcd" if channel == LIDAR else "jpg",
                    "is_key_frame": True,
                    "height": size[0],
                    "width": size[1],
                    "filename": filename,
                    "prev": token("sample_data", name, channel, k - 1) if k else "",
                    "next": token("sample_data", name, channel, k + 1)
                    if k + 1 < config.keyframes
                    else "",
                }
            )
        for box, points, seen, whole in zip(boxes, lidar_points, visible, silhouette, strict=True):
            annotation = token("sample_annotation", name, box["index"], k)
            annotations.setdefault(box["index"], []).append((k, annotation))
            car = box["material"] == S.CAR
            attribute = ("vehicle" if car else "pedestrian") + (
                ".moving" if box["moving"] else (".parked" if car else ".standing")
            )
            rows["sample_annotation"].append(
                {
                    "token": annotation,
                    "sample_token": samples[k],
                    "instance_token": token("instance", name, box["index"]),
                    "visibility_token": _visibility_token(int(seen), int(whole)),
                    "attribute_tokens": [token("attribute", attribute)],
                    "translation": box["translation"],
                    "size": box["size"],
                    "rotation": _quaternion_z(box["yaw"]),
                    "prev": "",
                    "next": "",
                    "num_lidar_pts": int(points),
                    "num_radar_pts": 0,
                    "category": CATEGORIES[box["material"]],  # for the instance rows
                }
            )
    by_token = {a["token"]: a for a in rows["sample_annotation"]}
    instances = []
    for box, chain in annotations.items():
        for (_, a), (_, b) in itertools.pairwise(chain):
            by_token[a]["next"], by_token[b]["prev"] = b, a
        instances.append(
            {
                "token": token("instance", name, box),
                "category_token": token("category", by_token[chain[0][1]]["category"]),
                "nbr_annotations": len(chain),
                "first_annotation_token": chain[0][1],
                "last_annotation_token": chain[-1][1],
            }
        )
    for annotation in rows["sample_annotation"]:
        del annotation["category"]
    map_token = token("map", name)
    _write_map(out / f"maps/{map_token}.png", scene)
    rows["instance"] = instances
    rows["scene"] = [
        {
            "token": token("scene", name),
            "log_token": log,
            "nbr_samples": config.keyframes,
            "first_sample_token": samples[0],
            "last_sample_token": samples[-1],
            "name": name,
            "description": f"procedural drive {index}, seed {config.seed}",
        }
    ]
    rows["log"] = [
        {
            "token": log,
            "logfile": name,
            "vehicle": "procedural",
            "date_captured": "2030-01-01",
            "location": f"procedural-{name}",
        }
    ]
    rows["map"] = [
        {
            "token": map_token,
            "log_tokens": [log],
            "category": "semantic_prior",
            "filename": f"maps/{map_token}.png",
        }
    ]
    return {"name": name, "rows": rows}


def _write_map(path: Path, scene: S.Scene) -> None:
    """The drivable area (the road between the kerbs) as the devkit's map mask: 0.1 m per
    pixel, global (0, 0) at the bottom-left corner."""
    width, height = (round(s / MAP_RESOLUTION) for s in MAP_SIZE)
    y = (height - 0.5 - np.arange(height)) * MAP_RESOLUTION  # global y of each row
    road = np.abs(y - MAP_ORIGIN[1]) <= scene.road_half_width
    mask = np.broadcast_to(road[:, None], (height, width)).astype(np.uint8) * 255
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(mask).save(path)


def generate_nuscenes(
    out: str | Path, config: NuScenesWorldConfig, workers: int = 1, progress: bool = True
) -> dict:
    """Generates the nuScenes-format world under ``out``; returns its manifest (see the module).
    Deterministic; each scene has its own random stream (``(seed, scene index)``)."""
    out = out_folder(out)
    scenes = run_drives(
        _generate_scene,
        [(config, i, out) for i in range(config.scenes)],
        workers,
        "rendering scenes",
        progress,
        "scene",
    )
    tables: dict[str, list] = {
        "category": [
            {"token": token("category", c), "name": c, "description": c}
            for c in CATEGORIES.values()
        ],
        "attribute": [
            {"token": token("attribute", a), "name": a, "description": a} for a in ATTRIBUTES
        ],
        "visibility": [
            {"token": t, "level": level, "description": f"visibility of whole object is {level}"}
            for t, level in VISIBILITY
        ],
        "sensor": [
            {
                "token": token("sensor", c),
                "channel": c,
                "modality": "lidar" if c == LIDAR else "camera",
            }
            for c in (*CAMERAS, LIDAR)
        ],
    }
    for table in (
        "calibrated_sensor",
        "ego_pose",
        "log",
        "scene",
        "sample",
        "sample_data",
        "sample_annotation",
        "instance",
        "map",
    ):
        tables[table] = [row for s in scenes for row in s["rows"][table]]
    version = out / VERSION
    version.mkdir(parents=True, exist_ok=True)
    for table, rows in tables.items():
        (version / f"{table}.json").write_text(json.dumps(rows, indent=0))
    names = [s["name"] for s in scenes]
    split = len(names) - config.val_scenes
    splits = {SPLITS[0]: names[:split], SPLITS[1]: names[split:]}
    (version / "splits.json").write_text(json.dumps(splits, indent=2) + "\n")
    category_of = {i["token"]: i["category_token"] for i in tables["instance"]}
    name_of = {token("category", c): c for c in CATEGORIES.values()}
    counts = Counter(name_of[category_of[a["instance_token"]]] for a in tables["sample_annotation"])
    manifest = {
        "config": asdict(config),
        "version": VERSION,
        "splits": splits,
        "samples": len(tables["sample"]),
        "annotations": {name: counts[name] for name in CATEGORIES.values()},
    }
    (out / "world.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest
