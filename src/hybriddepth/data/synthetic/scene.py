"""Scene layout of the procedural driving world: road, lanes, kerbs, buildings, cars, poles, ego path.

Coordinates are in the *road frame*: X right, Y down, Z forward along the road, metres; the road
surface is the plane Y = ``camera_height`` and rectified camera 0 travels at Y = 0. Everything
solid is a box, axis-aligned or turned about the vertical (a car at a yaw), which keeps ray
casting exact and vectorised.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Material ids shared by the renderer and the LiDAR, and the classes of the rendered label maps:
# ROAD is the ground plane between the kerbs, TERRAIN the ground beyond them (grass), BUILDING
# the blocks along the road (their facades, mostly). PEDESTRIAN boxes (people standing or walking
# on the sidewalks) are placed in the nuScenes-format world only.
SKY, ROAD, SIDEWALK, BUILDING, CAR, POLE, TERRAIN, PEDESTRIAN = range(8)
CLASS_NAMES = ("sky", "road", "sidewalk", "building", "car", "pole", "terrain", "pedestrian")

LANE_WIDTH = 3.5  # m
PARKING_WIDTH = 2.2  # m, asphalt strip between the edge line and the kerb
KERB_HEIGHT = 0.15  # m
MARKING_WIDTH = 0.15  # m
DASH_PERIOD, DASH_LENGTH = 12.0, 4.0  # m, dashed lane dividers
FRAME_DT = 0.1  # s, KITTI's 10 Hz


@dataclass(frozen=True)
class Boxes:
    """Boxes; a box moves by ``velocity`` metres per frame (zero for static ones).

    ``lo``/``hi`` are a box's corners in its own frame, which is the road frame turned by ``yaw``
    about the vertical through the box's centre ((lo + hi) / 2): the box's Z axis (its length,
    for a car) points along (sin yaw, 0, cos yaw), as the ego's heading does (``rotation_y``).
    """

    lo: np.ndarray  # (M, 3) min corner at frame 0, in the box's frame
    hi: np.ndarray  # (M, 3) max corner at frame 0
    material: np.ndarray  # (M,) int material id
    albedo: np.ndarray  # (M, 3) float base colour in [0, 1]
    velocity: np.ndarray  # (M, 3) m/frame, road frame
    yaw: np.ndarray  # (M,) radians about the vertical, positive towards +X; 0: axis-aligned

    def at(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """Corners (lo, hi), each (M, 3), at ``frame``."""
        offset = self.velocity * frame
        return self.lo + offset, self.hi + offset


@dataclass(frozen=True)
class Scene:
    """One drive's world and ego trajectory."""

    camera_height: float  # m, height of rectified camera 0 above the road
    n_lanes: int
    markings: np.ndarray  # (L,) X of every lane line, left to right
    dashed: np.ndarray  # (L,) bool, True for dividers between lanes
    road_half_width: float  # m, centre to kerb
    boxes: Boxes
    positions: np.ndarray  # (F, 3) camera-0 centre per frame
    yaws: np.ndarray  # (F,) heading, radians, positive turns right (towards +X)
    sun: np.ndarray  # (3,) unit vector the light travels along
    noise_seed: int  # seed of the world-space texture hash

    @property
    def n_frames(self) -> int:
        return len(self.yaws)


def rotation_y(angle: float) -> np.ndarray:
    """Rotation about the (downward) Y axis: maps camera forward (0,0,1) to (sin a, 0, cos a)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def off_road(scene: Scene, x: np.ndarray) -> np.ndarray:
    """Which ground points (road-frame X, metres) are grass, not asphalt: from 5 cm beyond the
    kerb line (the foot of the kerb stays asphalt). The road texture and the label maps share it."""
    return np.abs(x) > scene.road_half_width + 0.05


def camera_to_road(scene: Scene, frame: int) -> np.ndarray:
    """4x4 pose of rectified camera 0 (camera -> road frame) at ``frame``."""
    pose = np.eye(4)
    pose[:3, :3] = rotation_y(scene.yaws[frame])
    pose[:3, 3] = scene.positions[frame]
    return pose


def _ego_path(rng: np.random.Generator, n_frames: int, x0: float):
    """Smooth ego-motion: ~0.8-1.2 m/frame and a small sinusoidal yaw that keeps it in lane."""
    t = np.arange(n_frames, dtype=np.float64)
    speed = rng.uniform(0.9, 1.1) + 0.1 * np.sin(
        2 * np.pi * t / rng.uniform(30, 60) + rng.uniform(0, 6.3)
    )
    yaw_amp = np.deg2rad(rng.uniform(0.5, 2.5))
    yaws = yaw_amp * np.sin(2 * np.pi * t / rng.uniform(40, 80) + rng.uniform(0, 6.3))
    step = np.stack([np.sin(yaws), np.zeros(n_frames), np.cos(yaws)], axis=1) * speed[:, None]
    positions = np.concatenate([np.zeros((1, 3)), np.cumsum(step[:-1], axis=0)])
    positions[:, 0] += x0 - positions[:, 0].mean()  # centre the lateral wobble on the lane
    return positions, yaws


class _BoxList:
    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def add(self, lo, hi, material, albedo, velocity=(0.0, 0.0, 0.0), yaw=0.0) -> None:
        self.rows.append((lo, hi, material, albedo, velocity, yaw))

    def build(self) -> Boxes:
        lo, hi, material, albedo, velocity, yaw = zip(*self.rows, strict=True)
        return Boxes(
            np.asarray(lo, np.float64),
            np.asarray(hi, np.float64),
            np.asarray(material, np.int64),
            np.asarray(albedo, np.float64),
            np.asarray(velocity, np.float64),
            np.asarray(yaw, np.float64),
        )


# The base colours buildings and cars are drawn around, by the names captions give them.
BUILDING_COLOURS = {
    "beige": (0.72, 0.62, 0.50),
    "brick": (0.60, 0.35, 0.28),
    "white": (0.78, 0.76, 0.70),
    "grey": (0.55, 0.58, 0.62),
    "sand": (0.80, 0.70, 0.55),
}
CAR_COLOURS = {
    "red": (0.75, 0.1, 0.1),
    "blue": (0.1, 0.2, 0.6),
    "white": (0.85, 0.85, 0.85),
    "black": (0.1, 0.1, 0.1),
    "grey": (0.5, 0.5, 0.52),
    "green": (0.2, 0.45, 0.25),
}


def _building_color(rng: np.random.Generator) -> np.ndarray:
    base = rng.choice(list(BUILDING_COLOURS.values()))
    return np.clip(np.asarray(base) * rng.uniform(0.8, 1.15) + rng.normal(0, 0.03, 3), 0.05, 0.95)


def _car_color(rng: np.random.Generator) -> np.ndarray:
    base = rng.choice(list(CAR_COLOURS.values()))
    return np.clip(np.asarray(base) + rng.normal(0, 0.04, 3), 0.03, 0.95)


def make_scene(
    rng: np.random.Generator,
    n_frames: int,
    moving_objects: int = 0,
    turned: bool = False,
    pedestrians: int = 0,
) -> Scene:
    """Draws one drive: road cross-section, roadside objects along the whole path, ego trajectory.

    ``turned`` (the nuScenes-format world) parks cars at a yaw of up to 0.25 rad either way of
    the road, some facing back, fills some gaps between buildings with cars at any yaw, and
    heads the moving cars along their motion (0 or pi, +-0.06 rad); ``pedestrians`` people
    stand or walk on the sidewalks. Without them the draws, and so the KITTI world, are as
    they always were."""
    camera_height = rng.uniform(1.60, 1.70)
    ground = camera_height
    n_lanes = int(rng.integers(2, 4))
    lanes_half = n_lanes * LANE_WIDTH / 2
    road_half = lanes_half + PARKING_WIDTH
    markings = np.linspace(-lanes_half, lanes_half, n_lanes + 1)
    dashed = np.zeros(n_lanes + 1, bool)
    dashed[1:-1] = True
    ego_lane = int(rng.integers(0, n_lanes))
    positions, yaws = _ego_path(rng, n_frames, -lanes_half + (ego_lane + 0.5) * LANE_WIDTH)

    z_start, z_end = positions[0, 2] - 40.0, positions[-1, 2] + 160.0
    boxes = _BoxList()
    sidewalk_width = rng.uniform(2.5, 4.5)
    for side in (-1, 1):
        inner, outer = side * road_half, side * (road_half + sidewalk_width)
        boxes.add(
            (min(inner, outer), ground - KERB_HEIGHT, z_start),
            (max(inner, outer), ground, z_end),
            SIDEWALK,
            (0.62, 0.60, 0.56),
        )
        frontage = road_half + sidewalk_width
        _add_buildings(rng, boxes, side, frontage, ground, z_start, z_end, turned)
        _add_parked_cars(rng, boxes, side, lanes_half, ground, z_start, z_end, turned)
        _add_poles(rng, boxes, side, road_half, ground, z_start, z_end)
    for _ in range(moving_objects):
        lane = int(rng.choice([i for i in range(n_lanes) if i != ego_lane]))
        x = -lanes_half + (lane + 0.5) * LANE_WIDTH
        z = positions[0, 2] + rng.uniform(8.0, 40.0)
        speed = rng.uniform(0.3, 1.5) * rng.choice([-1.0, 1.0])  # m/frame
        if not turned:
            _add_car(boxes, rng, x, z, ground, velocity=(0.0, 0.0, speed))
            continue
        yaw = (0.0 if speed > 0 else np.pi) + rng.uniform(-0.06, 0.06)
        velocity = abs(speed) * np.array([np.sin(yaw), 0.0, np.cos(yaw)])
        _add_car(boxes, rng, x, z, ground, velocity=tuple(velocity), yaw=yaw)
    for _ in range(pedestrians):
        side = rng.choice([-1.0, 1.0])
        x = side * (road_half + rng.uniform(0.5, sidewalk_width - 0.5))
        z = positions[0, 2] + rng.uniform(-20.0, positions[-1, 2] - positions[0, 2] + 40.0)
        walking = rng.random() < 0.6
        yaw = (
            rng.choice([0.0, np.pi]) + rng.uniform(-0.2, 0.2)
            if walking
            else rng.uniform(-np.pi, np.pi)
        )
        speed = rng.uniform(0.08, 0.16) if walking else 0.0  # m/frame: 0.8-1.6 m/s
        _add_pedestrian(boxes, rng, x, z, ground - KERB_HEIGHT, yaw, speed)

    sun = np.array([rng.uniform(-0.6, 0.6), 1.0, rng.uniform(-0.2, 0.8)])
    return Scene(
        camera_height=camera_height,
        n_lanes=n_lanes,
        markings=markings,
        dashed=dashed,
        road_half_width=road_half,
        boxes=boxes.build(),
        positions=positions,
        yaws=yaws,
        sun=sun / np.linalg.norm(sun),
        noise_seed=int(rng.integers(0, 2**31)),
    )


def _add_buildings(
    rng,
    boxes: _BoxList,
    side: int,
    frontage: float,
    ground: float,
    z0: float,
    z1: float,
    turned: bool = False,
) -> None:
    z = z0
    while z < z1:
        length = rng.uniform(8.0, 25.0)
        if rng.random() < 0.15:  # a gap between buildings shows what lies behind
            gap = rng.uniform(4.0, 12.0)
            if turned and gap > 6.0:  # a car park: a car at any yaw
                x = side * (frontage + rng.uniform(3.0, 6.0))
                _add_car(boxes, rng, x, z + gap / 2 - 2.2, ground, yaw=rng.uniform(-np.pi, np.pi))
            z += gap
            continue
        near = frontage + rng.uniform(0.0, 6.0)
        depth, height = rng.uniform(8.0, 15.0), rng.uniform(6.0, 22.0)
        x_near, x_far = side * near, side * (near + depth)
        boxes.add(
            (min(x_near, x_far), ground - height, z),
            (max(x_near, x_far), ground, z + length),
            BUILDING,
            _building_color(rng),
        )
        z += length + rng.uniform(0.0, 1.5)


def _add_car(
    boxes: _BoxList, rng, x: float, z: float, ground: float, velocity=(0.0, 0.0, 0.0), yaw=0.0
) -> None:
    width, length, height = rng.uniform(1.6, 1.9), rng.uniform(3.8, 4.8), rng.uniform(1.4, 1.7)
    boxes.add(
        (x - width / 2, ground - height, z),
        (x + width / 2, ground - 0.05, z + length),  # 5 cm ground clearance keeps the road visible
        CAR,
        _car_color(rng),
        velocity,
        yaw,
    )


def _add_pedestrian(
    boxes: _BoxList, rng, x: float, z: float, ground: float, yaw: float, speed: float
) -> None:
    """A person: a 0.5-0.65 m wide, 1.55-1.9 m tall box in clothes' colours, walking at
    ``speed`` m/frame along its yaw."""
    width, height = rng.uniform(0.5, 0.65), rng.uniform(1.55, 1.9)
    depth = width * 0.7
    clothes = np.clip(rng.uniform(0.05, 0.8, 3), 0.0, 1.0)
    velocity = speed * np.array([np.sin(yaw), 0.0, np.cos(yaw)])
    boxes.add(
        (x - width / 2, ground - height, z - depth / 2),
        (x + width / 2, ground, z + depth / 2),
        PEDESTRIAN,
        clothes,
        tuple(velocity),
        yaw,
    )


def _add_parked_cars(
    rng,
    boxes: _BoxList,
    side: int,
    lanes_half: float,
    ground: float,
    z0: float,
    z1: float,
    turned: bool = False,
) -> None:
    x = side * (lanes_half + PARKING_WIDTH / 2 + rng.uniform(-0.1, 0.1))
    z = z0 + rng.uniform(0.0, 10.0)
    while z < z1:
        if rng.random() < 0.55:
            yaw = rng.choice([0.0, np.pi]) + rng.uniform(-0.25, 0.25) if turned else 0.0
            _add_car(boxes, rng, x, z, ground, yaw=yaw)
        z += rng.uniform(5.5, 14.0)


def _add_poles(
    rng, boxes: _BoxList, side: int, road_half: float, ground: float, z0: float, z1: float
) -> None:
    x = side * (road_half + 0.5)
    z = z0 + rng.uniform(0.0, 20.0)
    while z < z1:
        height = rng.uniform(4.0, 7.0)
        boxes.add(
            (x - 0.09, ground - height, z),
            (x + 0.09, ground - KERB_HEIGHT, z + 0.18),
            POLE,
            (0.45, 0.46, 0.48),
        )
        z += rng.uniform(15.0, 35.0)
