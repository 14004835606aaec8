"""A local web demo: upload an image, see its colour-mapped disparity, download the raw depth.

``hybrid-depth serve --checkpoint CKPT`` serves it on http://127.0.0.1:7860, on loopback only and
with gradio's telemetry off. Gradio is imported inside the functions here, so importing
``hybriddepth`` never imports it.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import weakref
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from hybriddepth.viz import colorize_disparity

if TYPE_CHECKING:
    import gradio

    from hybriddepth.inference.predictor import DepthPredictor


def _import_gradio() -> ModuleType:
    """Gradio, imported with its analytics (and the version check that comes with them) off."""
    os.environ["GRADIO_ANALYTICS_ENABLED"] = "False"
    import gradio

    return gradio


def estimate(
    predictor: DepthPredictor, image: np.ndarray, out_dir: str | Path | None = None
) -> tuple[np.ndarray, str, str]:
    """The demo's one action, on an (H, W, 3) uint8 image.

    Returns:
        ``(colour, npy_path, summary)``: the colour-mapped disparity (H, W, 3) uint8, the path of
        the raw (H, W) float32 depth as ``depth.npy`` in a fresh directory under ``out_dir``
        (default: the system's temporary directory), and a line with the depth's range.
    """
    result = predictor.infer(image)
    path = Path(tempfile.mkdtemp(prefix="depth-", dir=out_dir)) / "depth.npy"
    np.save(path, result.depth.astype(np.float32, copy=False), allow_pickle=False)
    low, median, high = (float(f(result.depth)) for f in (np.min, np.median, np.max))
    unit = "m" if result.scale == "metric" else "relative units"
    summary = (
        f"Depth: min {low:.4g}, median {median:.4g}, max {high:.4g} {unit} "
        f"({result.depth.shape[1]}x{result.depth.shape[0]} float32)"
    )
    return colorize_disparity(result.disparity), str(path), summary


def build_app(predictor: DepthPredictor) -> gradio.Blocks:
    """The demo page for ``predictor``: an upload, an "Estimate depth" button, the colour-mapped
    disparity beside the input, the raw depth as a ``.npy`` download and its range.

    The depth files go to a temporary directory removed with the app (or at exit); gradio's copies
    of the uploads and results are swept hourly and when the server stops.
    """
    gr = _import_gradio()
    workdir = tempfile.mkdtemp(prefix="hybriddepth-serve-")

    def run(image: np.ndarray | None) -> tuple[np.ndarray, str, str]:
        if image is None:
            raise gr.Error("Upload an image first.")
        return estimate(predictor, image, workdir)

    with gr.Blocks(
        title=f"Hybrid-depth: {predictor.name}", analytics_enabled=False, delete_cache=(3600, 3600)
    ) as demo:
        gr.Markdown(
            f"# Hybrid-depth: {predictor.name} ({predictor.width}x{predictor.height}, "
            f"{predictor.scale} depth)\n"
            "Upload an image and press *Estimate depth*."
        )
        with gr.Row():
            image = gr.Image(
                label="Input image",
                type="numpy",
                image_mode="RGB",
                sources=["upload", "clipboard"],
                elem_id="input-image",
            )
            color = gr.Image(
                label="Disparity (near = bright)",
                type="numpy",
                format="png",
                interactive=False,
                elem_id="disparity",
            )
        button = gr.Button("Estimate depth", variant="primary")
        with gr.Row():
            depth_file = gr.File(label="Raw depth (float32 .npy)", elem_id="depth-file")
            summary = gr.Textbox(label="Depth range", interactive=False, elem_id="depth-range")
        button.click(run, inputs=image, outputs=[color, depth_file, summary], api_name="estimate")
    weakref.finalize(demo, shutil.rmtree, workdir, ignore_errors=True)
    return demo


def serve(
    checkpoint: str | Path, host: str = "127.0.0.1", port: int = 7860, device: str | None = None
) -> None:
    """Loads ``checkpoint`` (a ``depth_net.safetensors``, a run directory or an export bundle) and
    serves its demo on ``host:port`` until interrupted. No share link, no analytics."""
    from hybriddepth.inference.predictor import DepthPredictor

    predictor = DepthPredictor.from_checkpoint(checkpoint, device=device)
    build_app(predictor).launch(server_name=host, server_port=port, share=False, show_error=True)
