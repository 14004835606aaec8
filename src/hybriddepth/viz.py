"""Pictures people would rather look at than read: colour-mapped depth and previews."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np


def robust_range(values: np.ndarray, low: float = 5.0, high: float = 95.0) -> tuple[float, float]:
    """The ``low``th and ``high``th percentiles of the finite ``values``: the range a colour map
    spans, so a few extreme pixels do not wash out the rest ((0, 1) when nothing is finite)."""
    finite = values[np.isfinite(values)]
    if not finite.size:
        return 0.0, 1.0
    lo, hi = (float(v) for v in np.percentile(finite, [low, high]))
    return lo, max(hi, lo + 1e-12)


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
    """Colour-maps a disparity (H, W) -> uint8 (H, W, 3) over its 5th to 95th percentiles
    (``robust_range``; near = bright); pixels that are not finite are black."""
    import matplotlib

    lo, hi = robust_range(disp)
    with np.errstate(invalid="ignore"):
        normed = np.clip((disp - lo) / (hi - lo), 0.0, 1.0)
    rgb = matplotlib.colormaps[cmap](np.nan_to_num(normed))[..., :3]
    rgb[~np.isfinite(disp)] = 0.0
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


def plot_predictions(
    path: str | Path,
    images: Sequence[np.ndarray],
    predictions: dict[str, Sequence[np.ndarray]],
    depths: Sequence[np.ndarray],
    titles: Sequence[str],
) -> Path:
    """Writes ``predictions_figure`` to ``path``."""
    return _save(predictions_figure(images, predictions, depths, titles), path)


def predictions_figure(
    images: Sequence[np.ndarray],
    predictions: dict[str, Sequence[np.ndarray]],
    depths: Sequence[np.ndarray],
    titles: Sequence[str],
):
    """Rows of input / each model's predicted disparity / true depth, one row per frame, each
    map over its 5th to 95th percentiles with a colour bar (disparity; true depth in metres).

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
        axes[row, 0].imshow(image)
        axes[row, 0].set_title(f"input: {title}", fontsize=9)
        for ax, (name, disps) in zip(axes[row, 1:], predictions.items(), strict=False):
            lo, hi = robust_range(disps[row])
            shown = ax.imshow(np.ma.masked_invalid(disps[row]), cmap=_magma(), vmin=lo, vmax=hi)
            ax.set_title(f"{name}: disparity", fontsize=9)
            fig.colorbar(shown, ax=ax, fraction=0.03, pad=0.01, label="disparity (relative)")
        _inverse_depth_panel(fig, axes[row, -1], depth)
        for ax in axes[row]:
            ax.set_axis_off()
    return fig


def _save(fig, path: str | Path) -> Path:
    """Writes ``fig`` as a PNG and closes it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _magma():
    """The panels' colour map: magma, black where a map has no value."""
    import matplotlib

    return matplotlib.colormaps["magma"].with_extremes(bad="black")


def _inverse_depth_panel(fig, ax, depth: np.ndarray) -> None:
    """True depth shown as inverse depth (near = bright, like the disparities), over the 5th to
    95th percentiles of the valid pixels, with a colour bar in metres; no depth is black."""
    from matplotlib.ticker import FuncFormatter

    valid = np.isfinite(depth) & (depth > 0)
    inverse = np.full(depth.shape, np.nan)
    inverse[valid] = 1.0 / depth[valid]
    lo, hi = robust_range(inverse)
    shown = ax.imshow(np.ma.masked_invalid(inverse), cmap=_magma(), vmin=lo, vmax=hi)
    bar = fig.colorbar(shown, ax=ax, fraction=0.03, pad=0.01, label="true depth (m)")
    bar.ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{1 / v:.0f}" if v > 0 else ""))
    ax.set_title("true depth (inverse)", fontsize=9)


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
    return _save(fig, path)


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
    return _save(similarity_figure(similarity, prompts, title), path)
