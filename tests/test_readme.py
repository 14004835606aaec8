"""The README's Python examples run as written."""

import re
import shutil
from pathlib import Path

import pytest

pytestmark = pytest.mark.e2e  # runs of the commands, end to end

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def test_readme_python_examples_run(tmp_path, monkeypatch):
    from hybriddepth.checkpoint import NetworkCard, save_network
    from hybriddepth.models import create_depth_net

    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert len(blocks) >= 2, "the README lost a Python example"
    monkeypatch.chdir(tmp_path)
    # What the inference example expects: the demo's run and a picture.
    run = Path("runs/demo/runs/demo")
    card = NetworkCard("depth", "monodepth2_tiny", {}, height=64, width=192, scale="metric")
    save_network(run / "depth_net.safetensors", create_depth_net("monodepth2_tiny"), card)
    shutil.copy(ROOT / "tests/fixtures/real/kitti_like_test_image.jpg", "street.jpg")
    for block in blocks:
        namespace = {}
        exec(compile(block, str(README), "exec"), namespace)
    assert namespace["result"].depth.shape == (235, 638)
