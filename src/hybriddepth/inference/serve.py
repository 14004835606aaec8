"""A local web demo: upload an image, see its colour-mapped disparity, download the raw depth.

``hybrid-depth serve --checkpoint CKPT`` serves it on http://127.0.0.1:7860, on loopback only and
with gradio's telemetry off. Gradio is imported inside the functions here, so importing
``hybriddepth`` never imports it.
"""

from __future__ import annotations

import errno
import os
import shutil
import socket
import tempfile
import time
import weakref
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from hybriddepth.checkpoint import is_int
from hybriddepth.errors import ConfigError
from hybriddepth.viz import colorize_disparity

NO_IMAGE = "Upload an image first, then press Estimate depth."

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

    def run(image: np.ndarray | None) -> tuple[np.ndarray | None, str | None, str]:
        if image is None:  # a message in the page, not an error on the server
            return None, None, NO_IMAGE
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


def check_address(host: str, port: int) -> None:
    """Refuses a port outside 1-65535, a host that is not an address of this machine, or a port
    another program holds, before the model loads (gradio would give a traceback and advice the
    CLI cannot follow)."""
    if not is_int(port) or not 1 <= port <= 65535:
        raise ConfigError(f"--port {port}: give a port from 1 to 65535 (default 7860)")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as err:
        raise ConfigError(f"--host {host}: not an address ({err.strerror})") from err
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server will
        try:
            probe.bind(address)
        except OSError as err:
            if err.errno == errno.EADDRINUSE:
                raise ConfigError(
                    f"--port {port}: in use on {host} (another server, or an earlier serve still "
                    "running); stop it or give another --port"
                ) from err
            if err.errno == errno.EACCES:
                raise ConfigError(
                    f"--port {port}: not allowed ({err.strerror}); ports below 1024 need "
                    "administrator rights: give one above 1024, such as the default 7860"
                ) from err
            raise ConfigError(f"--host {host}: cannot listen there ({err.strerror})") from err


def serve(
    checkpoint: str | Path, host: str = "127.0.0.1", port: int = 7860, device: str | None = None
) -> None:
    """Loads ``checkpoint`` (a ``depth_net.safetensors``, a run directory or an export bundle) and
    serves its demo on ``host:port`` until interrupted (``KeyboardInterrupt`` is raised on, once
    the server is closed). No share link, no analytics."""
    from hybriddepth.inference.predictor import DepthPredictor

    check_address(host, port)
    predictor = DepthPredictor.from_checkpoint(checkpoint, device=device)
    app = build_app(predictor)
    try:  # from the launch on: a Ctrl-C at any point closes the server's threads
        app.launch(
            server_name=host,
            server_port=port,
            share=False,
            show_error=True,
            quiet=True,  # gradio's banner speaks of share=True, which this command does not offer
            prevent_thread_lock=True,
        )
        print(
            f"serving {predictor.name} ({predictor.width}x{predictor.height}, {predictor.scale} "
            f"depth) on http://{host}:{port}/ ; Ctrl-C stops",
            flush=True,
        )
        while app.is_running:
            time.sleep(0.2)
    finally:
        app.close()
