"""Vectorised ray casting of the procedural world: camera images with exact z-depth, LiDAR scans.

Rays are laid out on a 2-D grid (image rows x columns, or LiDAR beams x azimuth steps). Each box
is tested only against the block of the grid its silhouette can cover, which makes a full
KITTI-size frame affordable in NumPy.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from hybriddepth.data.synthetic import scene as S
from hybriddepth.data.synthetic import textures

GROUND, NO_HIT = -1, -2  # hit ids that are not boxes
_EPS = 1e-6

Block = tuple[int, int, int, int]  # rows [r0, r1), columns [c0, c1)


def box_corners(lo: np.ndarray, hi: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(M, 3) x 2 and (M,) yaws -> (M, 8, 3) corners in the road frame (``scene.Boxes``)."""
    sel = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], bool)
    corners = np.where(sel[None], hi[:, None], lo[:, None])
    centre = (lo + hi)[:, None] / 2
    turned = np.einsum("mij,mkj->mki", _rotations(yaw), corners - centre) + centre
    return np.where((yaw != 0.0)[:, None, None], turned, corners)


def _rotations(yaw: np.ndarray) -> np.ndarray:
    """(M,) yaws -> (M, 3, 3) box frame -> road frame rotations (``scene.rotation_y``)."""
    c, s = np.cos(yaw), np.sin(yaw)
    zero, one = np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack([c, zero, s, zero, one, zero, -s, zero, c], -1).reshape(-1, 3, 3)


def to_box_frames(
    points: np.ndarray, vectors: np.ndarray, lo: np.ndarray, hi: np.ndarray, yaw: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Road-frame points (N, 3) and directions (N, 3), each on its box (rows of ``lo``, ``hi``,
    ``yaw``), in that box's frame (where its corners are ``lo`` and ``hi``)."""
    rotation = _rotations(yaw)  # local = R^T (p - c) + c
    centre = (lo + hi) / 2
    local = np.einsum("nji,nj->ni", rotation, points - centre) + centre
    return local, np.einsum("nji,nj->ni", rotation, vectors)


def cast(
    origin: np.ndarray,
    directions: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    ground_y: float,
    blocks: list[Block | None],
    yaw: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit of each ray with the ground plane Y = ``ground_y`` and the boxes.

    Args:
        origin: (3,) ray origin.
        directions: (R, C, 3) ray directions (any length; distances are in units of it).
        lo, hi: (M, 3) box corners, each in its box's frame (``scene.Boxes``).
        blocks: per box, the grid block its silhouette can cover, or None to skip the box.
        yaw: (M,) the boxes' yaws; None: all axis-aligned. A turned box is tested in its own
            frame, where the ray is turned back (distances along it are unchanged).

    Returns:
        t (R, C) ray parameter of the hit (inf where nothing is hit), hit id (R, C) (box index,
        ``GROUND`` or ``NO_HIT``), normal (R, C, 3) unit outward normal.
    """
    dy = directions[..., 1]
    with np.errstate(divide="ignore"):
        t = np.where(dy > _EPS, (ground_y - origin[1]) / np.where(dy > _EPS, dy, 1.0), np.inf)
    hit = np.where(np.isfinite(t), GROUND, NO_HIT)
    axis = np.full(t.shape, 1)
    safe = np.where(np.abs(directions) < 1e-12, 1e-12, directions)
    inv = 1.0 / safe
    turned = np.zeros(len(lo), bool) if yaw is None else yaw != 0.0
    for m, block in enumerate(blocks):
        if block is None:
            continue
        r0, r1, c0, c1 = block
        start, inv_b = origin, inv[r0:r1, c0:c1]
        if turned[m]:
            rotation, centre = _rotations(yaw[m : m + 1])[0], (lo[m] + hi[m]) / 2
            start = (origin - centre) @ rotation + centre
            local = directions[r0:r1, c0:c1] @ rotation
            inv_b = 1.0 / np.where(np.abs(local) < 1e-12, 1e-12, local)
        t1 = (lo[m] - start) * inv_b
        t2 = (hi[m] - start) * inv_b
        near_axes = np.minimum(t1, t2)
        t_near = _max3(near_axes)
        t_far = _min3(np.maximum(t1, t2))
        t_b = t[r0:r1, c0:c1]
        better = (t_near <= t_far) & (t_near > _EPS) & (t_near < t_b)
        if better.any():
            t_b[better] = t_near[better]
            hit[r0:r1, c0:c1][better] = m
            axis[r0:r1, c0:c1][better] = _argmax3(near_axes[better])
    normal = np.zeros((*t.shape, 3))
    rows, cols = np.indices(t.shape)
    sign = -np.sign(np.take_along_axis(directions, axis[..., None], -1)[..., 0])
    normal[rows, cols, axis] = np.where(hit == GROUND, -1.0, sign)
    for m in np.flatnonzero(turned):  # the face's normal in the box's frame, turned back
        on = hit == m
        if on.any():
            rotation = _rotations(yaw[m : m + 1])[0]
            face = axis[on]
            local = np.zeros((len(face), 3))
            along = np.take_along_axis(directions[on] @ rotation, face[:, None], -1)[:, 0]
            local[np.arange(len(face)), face] = -np.sign(along)
            normal[on] = local @ rotation.T
    return t, hit, normal


def _max3(a: np.ndarray) -> np.ndarray:
    """``a.max(-1)`` over a last axis of 3, as two elementwise maxima: numpy reduces a last axis
    this short element by element, several times slower."""
    return np.maximum(np.maximum(a[..., 0], a[..., 1]), a[..., 2])


def _min3(a: np.ndarray) -> np.ndarray:
    """``a.min(-1)`` over a last axis of 3 (see ``_max3``)."""
    return np.minimum(np.minimum(a[..., 0], a[..., 1]), a[..., 2])


def _argmax3(a: np.ndarray) -> np.ndarray:
    """``a.argmax(-1)`` over a last axis of 3 without NaNs: the first axis that holds the maximum."""
    x, y, z = a[..., 0], a[..., 1], a[..., 2]
    return np.where((x >= y) & (x >= z), 0, np.where(y >= z, 1, 2))


def camera_blocks(
    corners: np.ndarray, pose: np.ndarray, K: np.ndarray, height: int, width: int, max_depth: float
) -> list[Block | None]:
    """Image-space bounding block of each box (perspective keeps convexity, so corners bound it).

    A box with every corner within 5 cm of the camera plane or behind it is skipped. One that
    reaches behind the camera is bounded by its part in front, where hits lie (a camera ray's t
    is its z-depth, and a hit's t exceeds ``_EPS``): its corners there and the points where its
    edges cross a plane just short of that depth (half of it: rounding cannot lose a hit)."""
    R, c = pose[:3, :3], pose[:3, 3]
    cam = (corners - c) @ R  # (M, 8, 3) in camera coordinates
    blocks: list[Block | None] = []
    for pts in cam:
        z = pts[:, 2]
        if (z <= 0.05).all() or z.min() > max_depth:
            blocks.append(None)
            continue
        if (z <= 0.05).any():
            pts = _in_front(pts, _EPS / 2)
            z = pts[:, 2]
        u = K[0, 0] * pts[:, 0] / z + K[0, 2]
        v = K[1, 1] * pts[:, 1] / z + K[1, 2]
        c0, c1 = max(int(np.floor(u.min())) - 1, 0), min(int(np.ceil(u.max())) + 2, width)
        r0, r1 = max(int(np.floor(v.min())) - 1, 0), min(int(np.ceil(v.max())) + 2, height)
        blocks.append((r0, r1, c0, c1) if r0 < r1 and c0 < c1 else None)
    return blocks


# the 12 edges of a box, as pairs of ``box_corners`` indices (corners differing in one bit)
_EDGES = [(i, i | bit) for i in range(8) for bit in (1, 2, 4) if not i & bit]


def _in_front(corners: np.ndarray, near: float) -> np.ndarray:
    """The vertices of a box's part beyond the plane z = ``near``: its corners there and where its
    edges cross the plane; (8, 3) corners (``box_corners`` order) -> (K, 3)."""
    z = corners[:, 2]
    points = [corners[z > near]]
    for i, j in _EDGES:
        if (z[i] > near) != (z[j] > near):
            s = (near - z[i]) / (z[j] - z[i])
            crossing = corners[i] + s * (corners[j] - corners[i])
            crossing[2] = near  # on the plane, not a rounding off it
            points.append(crossing[None])
    return np.concatenate(points)


def lidar_blocks(
    corners: np.ndarray, pose: np.ndarray, n_beams: int, n_azimuth: int, max_range: float
) -> list[Block | None]:
    """Azimuth block of each box in the sensor frame (x forward, y left); all beams are tested."""
    local = (corners - pose[:3, 3]) @ pose[:3, :3]
    blocks: list[Block | None] = []
    for pts in local:
        lo, hi = pts.min(0), pts.max(0)
        nearest = np.linalg.norm(np.maximum(np.maximum(lo, -hi), 0.0))
        if nearest > max_range:
            blocks.append(None)
            continue
        az = np.arctan2(pts[:, 1], pts[:, 0])
        around = np.linalg.norm(np.maximum(np.maximum(lo[:2], -hi[:2]), 0.0)) < 0.5
        if around or az.max() - az.min() > np.pi:
            blocks.append((0, n_beams, 0, n_azimuth))
            continue
        cols = (az + np.pi) / (2 * np.pi) * n_azimuth - 0.5
        c0, c1 = max(int(np.floor(cols.min())) - 1, 0), min(int(np.ceil(cols.max())) + 2, n_azimuth)
        blocks.append((0, n_beams, c0, c1))
    return blocks


def surface_albedo(
    scene: S.Scene,
    frame: int,
    points: np.ndarray,
    normals: np.ndarray,
    hit: np.ndarray,
    footprint: np.ndarray,
) -> np.ndarray:
    """Unlit colour (N, 3) of surface points (N, 3) with hit ids (N,)."""
    boxes = scene.boxes
    out = np.zeros((len(points), 3))
    ground = hit == GROUND
    if ground.any():
        out[ground] = textures.road(points[ground], footprint[ground], scene)
    material = np.where(hit >= 0, boxes.material[np.maximum(hit, 0)], S.ROAD)
    local = points - boxes.velocity[np.maximum(hit, 0)] * frame * (hit >= 0)[:, None]
    turned = (hit >= 0) & (boxes.yaw[np.maximum(hit, 0)] != 0.0)
    if turned.any():  # textures live in a box's own frame
        normals = normals.copy()
        on = hit[turned]
        local[turned], normals[turned] = to_box_frames(
            local[turned], normals[turned], boxes.lo[on], boxes.hi[on], boxes.yaw[on]
        )
    seed, ground_y = scene.noise_seed, scene.camera_height
    shaders: dict[int, Callable[[np.ndarray], np.ndarray]] = {
        S.SIDEWALK: lambda m: textures.sidewalk(local[m], normals[m], footprint[m], seed),
        S.BUILDING: lambda m: textures.building(
            local[m], normals[m], footprint[m], boxes.albedo[hit[m]], ground_y, seed
        ),
        S.CAR: lambda m: textures.car(
            local[m],
            normals[m],
            footprint[m],
            boxes.albedo[hit[m]],
            boxes.lo[hit[m]],
            boxes.hi[hit[m]],
            seed,
        ),
        S.POLE: lambda m: textures.pole(local[m], footprint[m], boxes.albedo[hit[m]], seed),
        S.PEDESTRIAN: lambda m: textures.person(
            local[m], footprint[m], boxes.albedo[hit[m]], boxes.lo[hit[m]], boxes.hi[hit[m]], seed
        ),
    }
    for material_id, shade in shaders.items():
        mask = (hit >= 0) & (material == material_id)
        if mask.any():
            out[mask] = shade(mask)
    return out


def _camera_rays(pose: np.ndarray, K: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W, 3) road-frame ray of each pixel; its camera z component is 1, so t is z-depth."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    return rays_cam @ pose[:3, :3].T


def render_view(
    scene: S.Scene,
    frame: int,
    pose: np.ndarray,
    K: np.ndarray,
    height: int,
    width: int,
    max_depth: float = 400.0,
    hits: bool = False,
) -> tuple[np.ndarray, ...]:
    """Renders one pinhole view.

    Args:
        pose: 4x4 camera -> road frame (x right, y down, z forward camera axes).
        K: 3x3 intrinsics in pixels; pixel (row v, column u) has its centre at (u, v).
        hits: also return what each pixel sees.

    Returns:
        image (H, W, 3) float in [0, 1]; depth (H, W) camera z in metres, inf where sky;
        labels (H, W) uint8 class ids (``scene.CLASS_NAMES``); with ``hits``, the (H, W) box
        index each pixel sees (``GROUND``, ``NO_HIT`` where it sees none).
    """
    directions = _camera_rays(pose, K, height, width)
    origin = pose[:3, 3]
    lo, hi = scene.boxes.at(frame)
    yaw = scene.boxes.yaw
    blocks = camera_blocks(box_corners(lo, hi, yaw), pose, K, height, width, max_depth)
    t, hit, normal = cast(origin, directions, lo, hi, scene.camera_height, blocks, yaw)
    t = np.where(t > max_depth, np.inf, t)
    hit = np.where(np.isfinite(t), hit, NO_HIT)

    image = np.zeros((height, width, 3))
    solid = hit != NO_HIT
    d_solid = directions[solid]
    n_solid = normal[solid]
    points = origin + t[solid, None] * d_solid
    length = np.linalg.norm(d_solid, axis=-1)
    cos = np.abs((n_solid * d_solid).sum(-1)) / length
    footprint = t[solid] / K[0, 0] * length / np.maximum(cos, 0.15)
    albedo = surface_albedo(scene, frame, points, n_solid, hit[solid], footprint)
    light = 0.55 + 0.45 * np.clip(-(n_solid @ scene.sun), 0.0, 1.0)
    image[solid] = albedo * light[:, None]
    unit = directions[~solid] / np.linalg.norm(directions[~solid], axis=-1, keepdims=True)
    image[~solid] = textures.sky(unit, scene.noise_seed)
    labels = np.where(hit >= 0, scene.boxes.material[np.maximum(hit, 0)], S.SKY)
    across = np.zeros(hit.shape)  # road-frame X of each hit
    across[solid] = points[:, 0]
    ground = hit == GROUND
    labels[ground] = np.where(S.off_road(scene, across[ground]), S.TERRAIN, S.ROAD)
    view = np.clip(image, 0.0, 1.0), np.where(solid, t, np.inf), labels.astype(np.uint8)
    return (*view, hit) if hits else view


def silhouettes(
    scene: S.Scene, frame: int, pose: np.ndarray, K: np.ndarray, height: int, width: int, boxes
) -> np.ndarray:
    """Pixels each of ``boxes`` (indices) would cover in the view alone, nothing in front of it."""
    lo, hi = scene.boxes.at(frame)
    yaw = scene.boxes.yaw
    blocks = camera_blocks(box_corners(lo, hi, yaw), pose, K, height, width, np.inf)
    directions = _camera_rays(pose, K, height, width)
    counts = np.zeros(len(boxes), np.int64)
    for i, m in enumerate(boxes):
        if blocks[m] is None:
            continue
        r0, r1, c0, c1 = blocks[m]
        alone = (lo[m : m + 1], hi[m : m + 1], np.inf, [(0, r1 - r0, 0, c1 - c0)], yaw[m : m + 1])
        _, hit, _ = cast(pose[:3, 3], directions[r0:r1, c0:c1], *alone)
        counts[i] = (hit == 0).sum()
    return counts


def lidar_directions(elevations_deg: np.ndarray, n_azimuth: int) -> np.ndarray:
    """Unit beam directions (E, A, 3) in the sensor frame (x forward, y left, z up)."""
    el = np.deg2rad(elevations_deg)[:, None]
    az = -np.pi + 2 * np.pi * (np.arange(n_azimuth) + 0.5) / n_azimuth
    az = az[None, :]
    return np.stack(
        np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) + 0 * az),
        -1,
    )


def scan_lidar(
    scene: S.Scene,
    frame: int,
    pose: np.ndarray,
    elevations_deg: np.ndarray,
    n_azimuth: int,
    max_range: float = 120.0,
) -> np.ndarray:
    """Simulated spinning LiDAR scan.

    Args:
        pose: 4x4 sensor -> road frame.

    Returns:
        (N, 4) float32 points in the sensor frame: x, y, z in metres and reflectance in [0, 1],
        ordered beam by beam (bottom beam first), azimuth increasing within a beam.
    """
    beams = lidar_directions(elevations_deg, n_azimuth)
    directions = beams @ pose[:3, :3].T
    origin = pose[:3, 3]
    lo, hi = scene.boxes.at(frame)
    yaw = scene.boxes.yaw
    blocks = lidar_blocks(box_corners(lo, hi, yaw), pose, len(elevations_deg), n_azimuth, max_range)
    t, hit, normal = cast(origin, directions, lo, hi, scene.camera_height, blocks, yaw)
    keep = (hit != NO_HIT) & (t > 0.9) & (t < max_range)
    points_road = origin + t[keep, None] * directions[keep]
    albedo = surface_albedo(scene, frame, points_road, normal[keep], hit[keep], t[keep] * 0.003)
    xyz = t[keep, None] * beams[keep]
    reflectance = np.clip(albedo.mean(-1), 0.0, 1.0)
    return np.concatenate([xyz, reflectance[:, None]], axis=1).astype(np.float32)
