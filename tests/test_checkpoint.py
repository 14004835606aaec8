"""Network files and their cards: round trips, the refusals of foreign, mismatched or ill-carded
files, atomic writes."""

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
    FORMAT,
    FORMAT_V1,
    POSE_FILE,
    NetworkCard,
    atomic_write,
    load_network,
    read_card,
    resolve_network_file,
    save_network,
)
from hybriddepth.config import code_revision
from hybriddepth.errors import CheckpointError, ConfigError, DataError
from hybriddepth.models import create_depth_net, create_pose_net
from hybriddepth.models.weights import check_finite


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
    card = NetworkCard("depth", "monodepth2_tiny", {}, height=64, width=96, seed=3, epoch=2)
    return save_network(tmp_path / DEPTH_FILE, net, card), net.eval()


def test_depth_net_round_trip(tiny_depth_file):
    path, net = tiny_depth_file
    loaded, card = load_network(path, "depth")

    assert not loaded.training
    images = torch.rand(1, 3, 64, 96, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        expected, found = net(images), loaded(images)
    assert sorted(found) == sorted(expected) == [0, 1, 2, 3]
    for scale in expected:
        torch.testing.assert_close(found[scale], expected[scale], rtol=0, atol=0)
    assert card.kind == "depth" and card.name == "monodepth2_tiny" and card.options == {}
    assert card.height == 64 and type(card.height) is int
    assert card.width == 96 and type(card.width) is int
    assert card.min_depth == 0.1 and type(card.min_depth) is float and card.max_depth == 100.0
    assert (card.scale, card.stage, card.folded, card.matching_frames) == (
        "relative",
        "fine",
        False,
        None,
    )
    assert (card.seed, card.epoch, card.step) == (3, 2, None)
    assert card.revision == code_revision()  # stamped on writing
    assert read_card(path) == card


INF, NAN = float("inf"), float("nan")


@pytest.mark.parametrize(
    "values, dtype, finite",
    [
        ([1.0, -2.0, 0.0], torch.float32, True),
        ([3e38, 3e38, 3e38, 3e38], torch.float32, True),  # the sum overflows, every value fits
        ([-3e38, -3e38], torch.float32, True),
        ([6e4, 6e4], torch.float16, True),  # float16's sum overflows at 65504
        ([3e38, 3e38], torch.bfloat16, True),
        ([1e308, 1e308], torch.float64, True),
        ([], torch.float32, True),
        ([1.0, INF], torch.float32, False),
        ([-INF, 1.0], torch.float32, False),
        ([INF, -INF], torch.float32, False),  # their sum is NaN
        ([3e38, 3e38, INF], torch.float32, False),
        ([NAN, 1.0], torch.float32, False),
        ([NAN], torch.float16, False),
        ([INF, 2.0], torch.bfloat16, False),
        ([NAN, 0.0], torch.float64, False),
    ],
)
def test_non_finite_weights_are_found_whatever_their_sum(values, dtype, finite):
    state = {"ok": torch.ones(3), "w": torch.tensor(values, dtype=dtype).reshape(-1, 1)}
    if finite:
        check_finite(state, "file.safetensors", "advice")
    else:
        with pytest.raises(
            CheckpointError,
            match=r"^file\.safetensors: 1 of 2 tensors hold NaN or infinite values \(w\); advice$",
        ):
            check_finite(state, "file.safetensors", "advice")


def test_pose_net_round_trip(tmp_path):
    torch.manual_seed(0)
    net = create_pose_net("posenet_tiny").eval()
    path = save_network(
        tmp_path / POSE_FILE, net, NetworkCard("pose", "posenet_tiny", {}, height=64, width=96)
    )
    loaded, card = load_network(path, "pose")
    pair = torch.rand(2, 6, 64, 96)
    with torch.no_grad():
        for got, want in zip(loaded(pair), net(pair), strict=True):
            torch.testing.assert_close(got, want, rtol=0, atol=0)
    assert card.kind == "pose"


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
        read_card(path)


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


def test_weights_of_another_architecture(tiny_depth_file, tmp_path, relabel):
    path, _ = tiny_depth_file
    relabelled = relabel(path, tmp_path / "relabelled.safetensors", name="monodepth2_r18")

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
    last = tmp_path / "checkpoints" / "last.ckpt"
    last.parent.mkdir()
    last.write_bytes(b"PK")
    with pytest.raises(CheckpointError, match=r"a Lightning training checkpoint \(for resuming\)"):
        resolve_network_file(last)
    with pytest.raises(CheckpointError, match=r"pose_net\.safetensors \(exported from"):
        resolve_network_file(last, "pose")
    with pytest.raises(CheckpointError, match=r"absent\.safetensors: checkpoint not found"):
        resolve_network_file(tmp_path / "absent.safetensors")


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
        {"format": FORMAT},
        {"format": FORMAT, "card": "{bad"},
        {"format": FORMAT, "card": "[1, 2]"},
        {"format": FORMAT_V1},
        {"format": FORMAT_V1, "kind": "depth", "name": "monodepth2_tiny", "kwargs": "{bad"},
    ],
    ids=["no-card", "not-json", "not-an-object", "v1-incomplete", "v1-not-json"],
)
def test_a_file_with_broken_metadata(tmp_path, metadata):
    path = tmp_path / "broken.safetensors"
    save_file({"weight": torch.zeros(1)}, str(path), metadata=metadata)
    with pytest.raises(CheckpointError, match=re.escape(str(path))):
        load_network(path)


# Each class of a bad card field: missing, unknown, of the wrong type, out of range, an
# unregistered net; the file and the field are named, before any net is built.
@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"height": None}, r"lacks the field\(s\) \['height'\]"),
        ({"kind": None, "name": None}, r"lacks the field\(s\) \['kind', 'name'\]"),
        ({"heigth": 64}, r"unknown field\(s\) \['heigth'\]"),
        ({"height": 0}, r"field 'height' is 0, expected a positive integer"),
        ({"height": "64"}, r"field 'height' is '64', expected a positive integer"),
        ({"width": 96.0}, r"field 'width' is 96.0, expected a positive integer"),
        ({"width": True}, r"field 'width' is True, expected a positive integer"),
        ({"min_depth": "0.1"}, r"field 'min_depth' is '0.1', expected a positive number"),
        ({"max_depth": float("inf")}, r"field 'max_depth' is inf, expected a positive number"),
        ({"min_depth": 0}, r"field 'min_depth' is 0, expected a positive number"),
        ({"min_depth": 200}, r"depth range min_depth 200 .. max_depth 100.0 is not increasing"),
        ({"scale": "metres"}, r"field 'scale' is 'metres', expected one of \('metric'"),
        (
            {"kind": "flow"},
            r"field 'kind' is 'flow', expected one of \('depth', 'pose', 'vfi', 'bev'\)",
        ),
        ({"options": []}, r"field 'options' is \[\], expected an object"),
        ({"folded": "no"}, r"field 'folded' is 'no', expected true or false"),
        ({"matching_frames": 0}, r"field 'matching_frames' is 0, expected a positive integer"),
        ({"stage": "third"}, r"field 'stage' is 'third', expected one of"),
        ({"name": "monodepth3"}, r"field 'name': no depth net 'monodepth3' is registered"),
        ({"kind": "pose"}, r"field 'name': no pose net 'monodepth2_tiny' is registered"),
        ({"max_depth": 10**400}, r"field 'max_depth' is 1000.*, expected a positive number"),
        ({"matching_frames": 2}, r"'matching_frames' is 2: only a multi-frame net takes one"),
        ({"name": "manydepth_tiny"}, r"'matching_frames' is None: a multi-frame net needs one"),
    ],
    ids=lambda v: "-".join(f"{k}={str(v[k])[:12]}" for k in v) if isinstance(v, dict) else "",
)
def test_a_bad_card_names_the_file_and_the_field(
    tiny_depth_file, tmp_path, relabel, fields, message
):
    path = relabel(tiny_depth_file[0], tmp_path / "bad.safetensors", **fields)
    with pytest.raises(CheckpointError, match=re.escape(str(path)) + ": .*" + message):
        read_card(path)


def test_a_card_built_in_code_is_validated_too():
    with pytest.raises(ConfigError, match=r"NetworkCard: network card field 'height' is -1"):
        NetworkCard("depth", "monodepth2_tiny", {}, height=-1, width=96)


def test_a_file_written_before_cards_loads(tiny_depth_file, tmp_path):
    """Format 1 kept the card's facts as one metadata key each, with the options as ``kwargs``
    and extras a card has no field for."""
    path, net = tiny_depth_file
    metadata = {
        "format": FORMAT_V1,
        "kind": "depth",
        "name": "monodepth2_tiny",
        "kwargs": "{}",
        "height": "64",
        "width": "96",
        "scale": '"metric"',
        "seed": "7",
        "frame_ids": "[0, -1, 1]",
    }
    old = tmp_path / "old.safetensors"
    save_file(load_file(str(path)), str(old), metadata=metadata)
    loaded, card = load_network(old)
    assert (card.name, card.options, card.height, card.width) == ("monodepth2_tiny", {}, 64, 96)
    assert (card.scale, card.seed, card.min_depth, card.revision) == ("metric", 7, 0.1, "")
    images = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        torch.testing.assert_close(loaded(images)[0], net(images)[0], rtol=0, atol=0)


def test_a_folded_card_for_a_net_without_an_inference_form(tiny_depth_file, tmp_path, relabel):
    path = relabel(tiny_depth_file[0], tmp_path / "folded.safetensors", folded=True)
    with pytest.raises(CheckpointError, match=r"'folded' is true, but monodepth2_tiny has no"):
        load_network(path)
