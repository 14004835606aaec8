"""Pictures people would rather look at than read: colour-mapped depth and previews."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np


def colorize_depth(
    depth: np.ndarray, max_depth: float | None = None, cmap: str = "magma"
) -> np.ndarray:
    """Colour-maps a depth map (H, W) in metres as inverse depth (near = bright) -> uint8 (H, W, 3).

    Invalid pixels (0, inf, nan) are black. The range runs from the 5th percentile of the valid
    depths to ``max_depth`` (default: their 95th percentile), so a few very near or very far pixels
    do not wash out the picture.
    """
    import matplotlib

    valid = np.isfinite(depth) & (depth > 0)
    if not valid.any():
        return np.zeros((*depth.shape, 3), np.uint8)
    far = max_depth if max_depth is not None else float(np.percentile(depth[valid], 95))
    near = min(float(np.percentile(depth[valid], 5)), far)
    inv = np.zeros(depth.shape)
    inv[valid] = 1.0 / np.clip(depth[valid], near, far)
    lo, hi = 1.0 / far, 1.0 / near
    normed = np.clip((inv - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    rgb = matplotlib.colormaps[cmap](normed)[..., :3]
    rgb[~valid] = 0.0
    return np.round(rgb * 255).astype(np.uint8)


def save_world_preview(
    path: str | Path,
    image: np.ndarray,
    depth: np.ndarray,
    lidar_depth: np.ndarray,
    lanes: Sequence[np.ndarray],
    title: str = "",
) -> Path:
    """Writes a three-panel PNG: the frame with its lane labels, the rendered depth, the LiDAR depth.

    Args:
        image: (H, W, 3) uint8 frame.
        depth: (H, W) dense depth in metres (0 where none).
        lidar_depth: (H, W) sparse LiDAR depth in metres (0 where none).
        lanes: per lane, (n, 2) pixel (x, y) points.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    height, width = depth.shape
    fig, axes = plt.subplots(
        3, 1, figsize=(10, 3 * 10 * height / width + 1.2), constrained_layout=True
    )
    axes[0].imshow(image)
    for lane in lanes:
        axes[0].plot(lane[:, 0], lane[:, 1], ".-", ms=3, lw=1.2)
    axes[0].set_title("frame with TuSimple lane labels")
    valid = depth > 0
    far = float(np.percentile(depth[valid], 95)) if valid.any() else 80.0
    axes[1].imshow(colorize_depth(depth, far))
    axes[1].set_title(f"rendered depth (inverse depth colour map, clipped at {far:.0f} m)")
    axes[2].imshow(image.mean(-1), cmap="gray", alpha=0.6)
    v, u = np.nonzero(lidar_depth)
    points = axes[2].scatter(u, v, c=lidar_depth[v, u], s=1.5, cmap="turbo", vmin=0, vmax=far)
    fig.colorbar(points, ax=axes[2], label="LiDAR depth (m)", fraction=0.03)
    axes[2].set_title(f"LiDAR ground truth ({len(u)} points)")
    for ax in axes:
        ax.set_axis_off()
    if title:
        fig.suptitle(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
