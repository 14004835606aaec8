"""Camera rig of the procedural world, written in the KITTI raw and odometry calibration formats.

The rig mirrors KITTI's: four rectified cameras sharing rectified camera 0's orientation
(image_02 is 6 cm left of camera 0, image_03 48 cm right of it: a 0.54 m colour baseline), and a
Velodyne 8 cm above and 27 cm behind camera 0 with a realistic, slightly imperfect mounting
rotation. Intrinsics are KITTI's normalised ones with square pixels.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

CALIB_TIME = "01-Jan-2030 00:00:00"
# Offset of rectified camera i: x_cam_i = x_rect0 + t_i (KITTI's P_rect_0i = K [I | t_i]).
CAMERA_OFFSETS = {
    0: (0.0, 0.0, 0.0),
    1: (-0.54, 0.0, 0.0),
    2: (0.06, 0.0, 0.0),
    3: (-0.48, 0.0, 0.0),
}
# Velodyne axes (x forward, y left, z up) to camera axes (x right, y down, z forward).
VELO_AXES = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def small_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """A random rotation of at most about ``max_deg`` per axis (Rodrigues of a random vector)."""
    w = np.deg2rad(rng.uniform(-max_deg, max_deg, 3))
    theta = np.linalg.norm(w)
    k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / max(theta, 1e-12)
    return np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * k @ k


@dataclass(frozen=True)
class Rig:
    """Calibration of one recording day."""

    width: int
    height: int
    K: np.ndarray  # 3x3 rectified intrinsics, pixels
    R_rect_00: np.ndarray  # 3x3
    velo_R: np.ndarray  # 3x3 velodyne -> unrectified camera 0
    velo_T: np.ndarray  # (3,)
    camera_R: dict[
        int, np.ndarray
    ]  # unrectified camera i orientation w.r.t. camera 0 (unused by rectified data)
    rect_R: dict[int, np.ndarray]

    def P_rect(self, cam: int) -> np.ndarray:
        """3x4 rectified projection of camera ``cam``."""
        return self.K @ np.hstack([np.eye(3), np.asarray(CAMERA_OFFSETS[cam])[:, None]])

    def camera_in_rect0(self, cam: int) -> np.ndarray:
        """4x4 pose of rectified camera ``cam`` in rectified camera 0's frame."""
        pose = np.eye(4)
        pose[:3, 3] = -np.asarray(CAMERA_OFFSETS[cam])
        return pose

    def velo_to_rect0(self) -> np.ndarray:
        """4x4 velodyne -> rectified camera 0 (R_rect_00 @ [R|T]), as KITTI's tools compose it."""
        velo = np.eye(4)
        velo[:3, :3], velo[:3, 3] = self.velo_R, self.velo_T
        rect = np.eye(4)
        rect[:3, :3] = self.R_rect_00
        return rect @ velo


def make_rig(rng: np.random.Generator, width: int, height: int) -> Rig:
    f = 0.58 * width
    K = np.array([[f, 0.0, 0.4908 * width], [0.0, f, 0.4609 * height], [0.0, 0.0, 1.0]])
    velo_T = np.array([-0.004, -0.08, -0.27]) + rng.normal(0, 0.005, 3)
    return Rig(
        width=width,
        height=height,
        K=K,
        R_rect_00=small_rotation(rng, 0.6),
        velo_R=small_rotation(rng, 0.8) @ VELO_AXES,
        velo_T=velo_T,
        camera_R={i: np.eye(3) if i == 0 else small_rotation(rng, 1.5) for i in range(4)},
        rect_R={i: small_rotation(rng, 1.2) for i in range(4)},
    )


def _fmt(values) -> str:
    return " ".join(f"{v:.6e}" for v in np.ravel(values))


def write_raw_calibration(rig: Rig, date_dir: Path) -> None:
    """Writes calib_cam_to_cam.txt, calib_velo_to_cam.txt and calib_imu_to_velo.txt into ``date_dir``."""
    raw_size = (round(rig.width * 1392 / 1242), round(rig.height * 512 / 375))
    distortion = (-0.37, 0.2, 1.4e-3, 5.7e-4, -0.068)
    lines = [f"calib_time: {CALIB_TIME}", f"corner_dist: {9.95e-2:.6e}"]
    for i in range(4):
        K_raw = rig.K.copy()
        K_raw[:2, 2] += (raw_size[0] - rig.width) / 2, (raw_size[1] - rig.height) / 2
        lines += [
            f"S_0{i}: {_fmt(raw_size)}",
            f"K_0{i}: {_fmt(K_raw)}",
            f"D_0{i}: {_fmt(distortion)}",
            f"R_0{i}: {_fmt(rig.camera_R[i])}",
            f"T_0{i}: {_fmt(CAMERA_OFFSETS[i])}",
            f"S_rect_0{i}: {_fmt((rig.width, rig.height))}",
            f"R_rect_0{i}: {_fmt(rig.R_rect_00 if i == 0 else rig.rect_R[i])}",
            f"P_rect_0{i}: {_fmt(rig.P_rect(i))}",
        ]
    (date_dir / "calib_cam_to_cam.txt").write_text("\n".join(lines) + "\n")
    (date_dir / "calib_velo_to_cam.txt").write_text(
        f"calib_time: {CALIB_TIME}\nR: {_fmt(rig.velo_R)}\nT: {_fmt(rig.velo_T)}\n"
        f"delta_f: {_fmt((0.0, 0.0))}\ndelta_c: {_fmt((0.0, 0.0))}\n"
    )
    (date_dir / "calib_imu_to_velo.txt").write_text(
        f"calib_time: {CALIB_TIME}\nR: {_fmt(np.eye(3))}\nT: {_fmt((-0.81, 0.32, -0.80))}\n"
    )


def write_odometry_calibration(rig: Rig, path: Path) -> None:
    """Writes an odometry ``calib.txt``: P0..P3 and Tr (velodyne -> rectified camera 0), 3x4 each."""
    lines = [f"P{i}: {_fmt(rig.P_rect(i))}" for i in range(4)]
    lines.append(f"Tr: {_fmt(rig.velo_to_rect0()[:3])}")
    path.write_text("\n".join(lines) + "\n")


def format_poses(poses: np.ndarray) -> str:
    """(N, 4, 4) camera -> world poses as KITTI odometry lines (12 numbers, 3x4 row-major)."""
    return "".join(_fmt(p[:3]) + "\n" for p in poses)
