"""Network files: round trips, the refusals of foreign or mismatched files, atomic writes."""

from __future__ import annotations

import os
import random
import re
import stat

import pytest
import torch
from safetensors.torch import load_file, safe_open, save_file

from hybriddepth.checkpoint import (
    DEPTH_FILE,
    POSE_FILE,
    atomic_write,
    load_network,
    read_metadata,
    resolve_network_file,
    save_network,
)
from hybriddepth.errors import ConfigError, DataError
from hybriddepth.models import create_depth_net, create_pose_net


@pytest.fixture
def tiny_depth_file(tmp_path):
    torch.manual_seed(0)
    net = create_depth_net("monodepth2_tiny")
    # Weights and BatchNorm statistics unlike a fresh net's, so a loader that ignored the file
    # would be caught.
    with torch.no_grad():
        for tensor in net.state_dict().values():
            if tensor.is_floating_point():
                tensor.add_(torch.rand_like(tensor) * 0.1)
    path = save_network(
        tmp_path / DEPTH_FILE,
        net,
        "depth",
        "monodepth2_tiny",
        {},
        height=64,
        width=96,
        min_depth=0.1,
        frame_ids=[0, -1, 1],
    )
    return path, net.eval()


def test_depth_net_round_trip(tiny_depth_file):
    path, net = tiny_depth_file
    loaded, meta = load_network(path, "depth")

    assert not loaded.training
    images = torch.rand(1, 3, 64, 96, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        expected, found = net(images), loaded(images)
    assert sorted(found) == sorted(expected) == [0, 1, 2, 3]
    for scale in expected:
        torch.testing.assert_close(found[scale], expected[scale], rtol=0, atol=0)
    assert meta["kind"] == "depth" and meta["name"] == "monodepth2_tiny" and meta["kwargs"] == {}
    assert meta["height"] == 64 and type(meta["height"]) is int
    assert meta["width"] == 96 and type(meta["width"]) is int
    assert meta["min_depth"] == 0.1
    assert meta["frame_ids"] == [0, -1, 1]
    assert read_metadata(path) == meta


def test_pose_net_round_trip(tmp_path):
    torch.manual_seed(0)
    net = create_pose_net("posenet_tiny").eval()
    path = save_network(tmp_path / POSE_FILE, net, "pose", "posenet_tiny", {})
    loaded, meta = load_network(path, "pose")
    pair = torch.rand(2, 6, 64, 96)
    with torch.no_grad():
        for got, want in zip(loaded(pair), net(pair), strict=True):
            torch.testing.assert_close(got, want, rtol=0, atol=0)
    assert meta["kind"] == "pose"


def test_saved_file_is_world_readable(tiny_depth_file):
    path, _ = tiny_depth_file
    assert stat.S_IMODE(path.stat().st_mode) == 0o644


def test_wrong_kind_is_refused(tiny_depth_file):
    path, _ = tiny_depth_file
    with pytest.raises(DataError, match=r"holds a depth net, expected a pose net"):
        load_network(path, "pose")


def test_a_safetensors_file_without_our_metadata(tmp_path):
    path = tmp_path / "plain.safetensors"
    save_file({"weight": torch.zeros(3)}, str(path))
    with pytest.raises(DataError, match=r"not a hybrid-depth network file"):
        load_network(path)
    save_file({"weight": torch.zeros(3)}, str(path), metadata={"format": "someone-else/2"})
    with pytest.raises(DataError, match=r"not a hybrid-depth network file.*'someone-else/2'"):
        read_metadata(path)


@pytest.mark.parametrize(
    "content",
    [random.Random(0).randbytes(512), b"", b"\x08\x00\x00\x00\x00\x00\x00\x00{broken}"],
    ids=["random", "empty", "bad-header"],
)
def test_a_file_that_is_not_safetensors(tmp_path, content):
    path = tmp_path / "junk.safetensors"
    path.write_bytes(content)
    with pytest.raises(DataError, match=re.escape(f"{path}: not a safetensors file")):
        load_network(path)


def test_a_missing_file(tmp_path):
    with pytest.raises(DataError, match=r"weights file not found"):
        load_network(tmp_path / "none.safetensors")


def test_weights_of_another_architecture(tiny_depth_file, tmp_path):
    path, _ = tiny_depth_file
    with safe_open(str(path), framework="pt") as f:
        metadata = f.metadata()
    metadata["name"] = "monodepth2_r18"
    relabelled = tmp_path / "relabelled.safetensors"
    save_file(load_file(str(path)), str(relabelled), metadata=metadata)

    with pytest.raises(DataError, match=r"its weights do not fit a monodepth2_r18") as err:
        load_network(relabelled)
    message = str(err.value)
    assert re.search(r"\d+ missing keys: 'encoder\.body\.layer1\.1\.", message), message
    # The tiny stage-1 convolutions have 8 output channels where ResNet-18 has 64.
    assert "mis-shaped keys: 'encoder.body.layer1.0.conv1.weight' " in message
    assert "(8, 64, 3, 3) in the file, (64, 64, 3, 3) in the model" in message
    assert re.search(r"\(and \d+ more\)", message), message


def test_a_tensor_removed_from_the_file(tiny_depth_file, tmp_path):
    path, _ = tiny_depth_file
    with safe_open(str(path), framework="pt") as f:
        metadata = f.metadata()
    state = load_file(str(path))
    del state["decoder.heads.0.bias"]
    state["extra.weight"] = torch.zeros(1)
    damaged = tmp_path / "damaged.safetensors"
    save_file(state, str(damaged), metadata=metadata)
    with pytest.raises(
        DataError,
        match=r"1 missing keys: 'decoder\.heads\.0\.bias'; 1 unexpected keys: 'extra\.weight'",
    ):
        load_network(damaged)


def test_resolve_network_file(tmp_path, tiny_depth_file):
    path, _ = tiny_depth_file  # written into tmp_path as the run directory would hold it
    assert resolve_network_file(tmp_path, "depth") == tmp_path / DEPTH_FILE
    assert resolve_network_file(path, "depth") == path
    with pytest.raises(DataError, match=rf"run directory without {re.escape(POSE_FILE)}"):
        resolve_network_file(tmp_path, "pose")
    empty = tmp_path / "empty_run"
    empty.mkdir()
    with pytest.raises(DataError, match=rf"run directory without {re.escape(DEPTH_FILE)}"):
        resolve_network_file(empty)
    with pytest.raises(ConfigError, match=r"a Lightning training checkpoint; pass the run dir"):
        resolve_network_file(tmp_path / "checkpoints" / "last.ckpt")


def _folder_listing(folder):
    return sorted(p.name for p in folder.iterdir())


def test_atomic_write_leaves_the_target_alone_when_writing_fails(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old content")

    def write_half_then_fail(temporary):
        with open(temporary, "wb") as f:
            f.write(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(target, write_half_then_fail)
    assert target.read_bytes() == b"old content"
    assert _folder_listing(tmp_path) == ["out.bin"]

    def interrupted(temporary):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):  # an interrupt cleans up too
        atomic_write(target, interrupted)
    assert target.read_bytes() == b"old content"
    assert _folder_listing(tmp_path) == ["out.bin"]


def test_atomic_write_replaces_the_target(tmp_path):
    target = tmp_path / "sub" / "out.bin"  # the folder is created
    seen = []

    def write(temporary):
        seen.append(temporary)
        with open(temporary, "wb") as f:
            f.write(b"new content")

    old_umask = os.umask(0o077)  # mkstemp's 0o600 and a strict umask must not leak through
    try:
        atomic_write(target, write)
    finally:
        os.umask(old_umask)
    assert target.read_bytes() == b"new content"
    assert stat.S_IMODE(target.stat().st_mode) == 0o644
    assert os.path.dirname(seen[0]) == str(target.parent)  # same folder: the rename is atomic
    assert _folder_listing(target.parent) == ["out.bin"]


@pytest.mark.parametrize(
    "metadata",
    [
        {"format": "hybriddepth/1"},
        {"format": "hybriddepth/1", "kind": "depth", "name": "monodepth2_tiny", "kwargs": "{bad"},
    ],
    ids=["incomplete", "not-json"],
)
def test_a_file_with_broken_metadata(tmp_path, metadata):
    path = tmp_path / "broken.safetensors"
    save_file({"weight": torch.zeros(1)}, str(path), metadata=metadata)
    with pytest.raises(DataError, match=re.escape(str(path))):
        load_network(path)
