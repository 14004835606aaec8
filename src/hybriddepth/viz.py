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


def colorize_disparity(disp: np.ndarray, cmap: str = "magma") -> np.ndarray:
    """Colour-maps a disparity (H, W) -> uint8 (H, W, 3), normalised to its 95th percentile as
    Monodepth2 shows it (near = bright)."""
    import matplotlib

    top = float(np.percentile(disp, 95))
    low = float(disp.min())
    normed = np.clip((disp - low) / max(top - low, 1e-12), 0.0, 1.0)
    return np.round(matplotlib.colormaps[cmap](normed)[..., :3] * 255).astype(np.uint8)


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


def plot_predictions(
    path: str | Path,
    images: Sequence[np.ndarray],
    predictions: dict[str, Sequence[np.ndarray]],
    depths: Sequence[np.ndarray],
    titles: Sequence[str],
) -> Path:
    """Rows of input / each model's predicted disparity / true depth, one row per frame.

    Args:
        images: (H, W, 3) uint8 frames. predictions: model name -> per frame (h, w) sigmoid
        disparity. depths: (H, W) true depth in metres (0 where none). titles: one per row.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    height, width = images[0].shape[:2]
    columns = 2 + len(predictions)
    fig, axes = plt.subplots(
        len(images),
        columns,
        figsize=(5 * columns, len(images) * 5 * height / width + 0.8),
        squeeze=False,
        constrained_layout=True,
    )
    for row, (image, depth, title) in enumerate(zip(images, depths, titles, strict=True)):
        panels = [(image, f"input: {title}")]
        panels += [
            (colorize_disparity(disps[row]), f"{name}: disparity")
            for name, disps in predictions.items()
        ]
        panels.append((colorize_depth(depth), "true depth (inverse)"))
        for ax, (picture, label) in zip(axes[row], panels, strict=True):
            ax.imshow(picture)
            ax.set_title(label, fontsize=9)
            ax.set_axis_off()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_training_curves(path: str | Path, runs: dict[str, str | Path]) -> Path:
    """Training loss per step and validation metrics per epoch, one line per run, from each run's
    CSV logs (every ``version_*`` folder, so resumed runs are complete)."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (
        ("train/loss", "step", "training loss"),
        ("val/loss", "epoch", "validation loss"),
        ("val/abs_rel", "epoch", "validation abs rel"),
    )
    fig, axes = plt.subplots(1, 3, figsize=(15, 3.8), constrained_layout=True)
    for name, csv_dir in runs.items():
        rows: list[dict[str, str]] = []
        for metrics in sorted(Path(csv_dir).glob("version_*/metrics.csv")):
            with metrics.open() as f:
                rows.extend(csv.DictReader(f))
        for ax, (key, by, _) in zip(axes, panels, strict=True):
            points = [(float(r[by]), float(r[key])) for r in rows if r.get(key) and r.get(by)]
            ax.plot(
                [p[0] for p in points],
                [p[1] for p in points],
                ".-" if by == "epoch" else "-",
                label=name,
            )
    for ax, (_, by, title) in zip(axes, panels, strict=True):
        ax.set_xlabel(by)
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def similarity_figure(similarity: np.ndarray, prompts: Sequence[str], title: str = ""):
    """A matplotlib figure: heat map of the mean patch-prompt cosine s[i, j] over held-out lanes,
    rows the patches from the farthest (top) down, columns the rank prompts."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(prompts)
    fig, ax = plt.subplots(figsize=(0.8 * n + 2.5, 0.7 * n + 1.5), constrained_layout=True)
    shown = ax.imshow(similarity, cmap="viridis")
    for i in range(n):
        for j in range(n):
            ax.text(
                j, i, f"{similarity[i, j]:.2f}", ha="center", va="center", fontsize=7, color="w"
            )
    words = [p.removeprefix("This patch appears to be ").rstrip(".") for p in prompts]
    ax.set_xticks(range(n), words, rotation=35, ha="right", fontsize=8)
    ax.set_yticks(range(n), [f"patch {i}" for i in range(n)], fontsize=8)
    ax.set_xlabel("rank prompt")
    ax.set_ylabel("lane patch (0 = farthest)")
    ax.set_title(title or "mean cosine, held-out lanes", fontsize=9)
    fig.colorbar(shown, ax=ax)
    return fig


def plot_similarity_matrix(
    path: str | Path, similarity: np.ndarray, prompts: Sequence[str], title: str = ""
) -> Path:
    """Writes ``similarity_figure`` to ``path``."""
    import matplotlib.pyplot as plt

    fig = similarity_figure(similarity, prompts, title)
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
