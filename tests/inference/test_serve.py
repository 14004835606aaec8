"""The web demo: its predict function on a real image, its launch settings, and the page driven
end to end in a headless Chromium."""

from __future__ import annotations

import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from hybriddepth.checkpoint import NetworkCard, save_network
from hybriddepth.errors import ConfigError
from hybriddepth.inference.predictor import DepthPredictor
from hybriddepth.inference.serve import NO_IMAGE, build_app, estimate, serve
from hybriddepth.models import create_depth_net

pytestmark = pytest.mark.e2e  # runs of the commands, end to end

IMAGE = Path(__file__).parents[1] / "fixtures" / "real" / "kitti_like_test_image.jpg"
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
TIMEOUT_S = 60


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_network(
        tmp_path_factory.mktemp("serve") / "depth_net.safetensors",
        create_depth_net("monodepth2_tiny"),
        NetworkCard("depth", "monodepth2_tiny", {}, height=64, width=192),
    )


@pytest.fixture(scope="module")
def predictor(checkpoint: Path) -> DepthPredictor:
    return DepthPredictor.from_checkpoint(checkpoint, device="cpu")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_until_up(url: str) -> None:
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # loopback, no proxy
    deadline = time.monotonic() + TIMEOUT_S
    while True:
        try:
            with opener.open(url, timeout=5) as response:
                if response.status == 200:
                    return
        except OSError:
            if time.monotonic() > deadline:
                raise
        time.sleep(0.2)


def test_estimate_on_a_real_image(predictor: DepthPredictor, tmp_path: Path) -> None:
    image = np.array(Image.open(IMAGE).convert("RGB"))
    color, npy_path, summary = estimate(predictor, image, tmp_path)

    assert color.shape == (*image.shape[:2], 3) and color.dtype == np.uint8
    assert color.std() > 0
    path = Path(npy_path)
    assert path.parent.parent == tmp_path and path.suffix == ".npy"
    depth = np.load(path, allow_pickle=False)
    assert depth.dtype == np.float32 and depth.shape == image.shape[:2]
    assert np.isfinite(depth).all() and (depth > 0).all()
    low, median, high = np.min(depth), np.median(depth), np.max(depth)
    # a monocular model's depth has no scale
    assert summary.startswith(
        f"Depth: min {low:.4g}, median {median:.4g}, max {high:.4g} relative units"
    )


def test_importing_serve_does_not_import_gradio() -> None:
    code = "import sys, hybriddepth.inference.serve; assert 'gradio' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=TIMEOUT_S)


def test_serve_launches_on_loopback_without_share_or_analytics(
    checkpoint: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import gradio

    launched = {}

    def fake_launch(self: gradio.Blocks, **kwargs) -> None:
        launched.update(kwargs, analytics_enabled=self.analytics_enabled, title=self.title)

    monkeypatch.setattr(gradio.Blocks, "launch", fake_launch)
    port = _free_port()
    serve(checkpoint, port=port, device="cpu")

    assert launched["server_name"] == "127.0.0.1" and launched["server_port"] == port
    assert launched["share"] is False and launched["analytics_enabled"] is False
    assert launched["title"] == "Hybrid-depth: monodepth2_tiny"
    assert launched["quiet"] is True  # our banner, not gradio's (which offers share=True)


def test_an_empty_click_is_answered_in_the_page(predictor: DepthPredictor) -> None:
    app = build_app(predictor)
    (estimate_fn,) = [f.fn for f in app.fns.values()]
    assert estimate_fn(None) == (None, None, NO_IMAGE)


@pytest.mark.parametrize(
    ("host", "port", "message"),
    [
        ("127.0.0.1", 99999, r"--port 99999: give a port from 1 to 65535"),
        ("127.0.0.1", 0, r"--port 0: give a port from 1 to 65535"),
        ("127.0.0.1", -80, r"--port -80: give a port from 1 to 65535"),
        ("10.255.255.1", 7860, r"--host 10\.255\.255\.1: cannot listen there"),  # not ours
        ("127.0.0.1", "busy", r"--port \d+: in use on 127\.0\.0\.1 .*give another --port"),
    ],
)
def test_a_bad_or_busy_address_is_refused_before_the_model_loads(
    tmp_path: Path, host: str, port, message: str
) -> None:
    missing = tmp_path / "not-loaded"  # the address is checked first: no model error
    with socket.socket() as holder:
        if port == "busy":
            holder.bind(("127.0.0.1", 0))
            holder.listen()
            port = holder.getsockname()[1]
        with pytest.raises(ConfigError, match=message):
            serve(missing, host=host, port=port, device="cpu")


def test_the_command_prints_its_banner_and_exits_130_on_ctrl_c(checkpoint: Path) -> None:
    port = _free_port()
    command = [sys.executable, "-m", "hybriddepth.cli", "serve", "--checkpoint", str(checkpoint)]
    server = subprocess.Popen(
        [*command, "--port", str(port), "--device", "cpu"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # as a terminal starts it: a test process may ignore SIGINT (Lightning does after a
        # Ctrl-C), and an ignored signal stays ignored across exec
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        banner = server.stdout.readline()  # printed once the server is up
        server.send_signal(signal.SIGINT)  # at once: a Ctrl-C at any moment must close it
        out, err = server.communicate(timeout=TIMEOUT_S)
    finally:
        server.kill()
    assert server.returncode == 130, err
    assert banner.startswith(
        f"serving monodepth2_tiny (192x64, relative depth) on http://127.0.0.1:{port}/"
    )
    assert "share=True" not in banner + out + err and "Traceback" not in err
    assert err.strip().endswith("hybrid-depth serve: interrupted")


# gradio's event monitoring uses pandas options that pandas 3 deprecates
@pytest.mark.filterwarnings("ignore::DeprecationWarning:gradio.queueing")
@pytest.mark.slow
def test_browser_upload_estimate_download(predictor: DepthPredictor, tmp_path: Path) -> None:
    if not CHROMIUM.is_file():
        pytest.fail(f"{CHROMIUM} is missing: run `make browser` (installs Debian's chromium)")
    from playwright.sync_api import expect, sync_playwright

    demo = build_app(predictor)
    port = _free_port()
    url = f"http://127.0.0.1:{port}/"
    try:
        demo.launch(
            server_name="127.0.0.1",
            server_port=port,
            share=False,
            prevent_thread_lock=True,
            quiet=True,
        )
        _wait_until_up(url)
        with sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS
            )
            try:
                page = browser.new_page(viewport={"width": 1280, "height": 900})
                page.set_default_timeout(TIMEOUT_S * 1000)
                expect.set_options(timeout=TIMEOUT_S * 1000)
                page.goto(url)
                expect(page.locator("h1")).to_have_text(
                    "Hybrid-depth: monodepth2_tiny (192x64, relative depth)"
                )
                page.locator("#input-image input[type=file]").set_input_files(IMAGE)
                expect(page.locator("#input-image img")).to_be_visible()  # uploaded
                page.get_by_role("button", name="Estimate depth").click()

                expect(page.locator("#disparity img")).to_be_visible()
                expect(page.locator("#depth-range textarea")).to_have_value(
                    re.compile(r"^Depth: min .+, median .+, max .+ relative units")
                )
                expect(
                    page.locator("#depth-file").get_by_role("cell", name="depth.npy")
                ).to_be_visible()
                link = page.locator('#depth-file a[download="depth.npy"]')
                with page.expect_download() as download:
                    link.click()
                saved = tmp_path / "downloaded.npy"
                download.value.save_as(saved)
                depth = np.load(saved, allow_pickle=False)
                width, height = Image.open(IMAGE).size
                assert depth.dtype == np.float32 and depth.shape == (height, width)

                shot = tmp_path / "demo.png"
                page.screenshot(path=shot, full_page=True)
            finally:
                browser.close()
    finally:
        demo.close()
    assert shot.read_bytes().startswith(b"\x89PNG\r\n\x1a\n") and shot.stat().st_size > 20_000
    pixels = np.asarray(Image.open(shot).convert("RGB"))
    assert pixels.shape[1] == 1280 and pixels.std() > 10  # a rendered page, not a blank one
