"""Export bundles: their files and config, the folded Hybrid-depth net (no text encoder, the same
output), ONNX parity with torch, ``hybrid-depth export`` and the full-size inference form."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from hybriddepth.checkpoint import DEPTH_FILE, NetworkCard, save_network, save_stage1
from hybriddepth.cli import main
from hybriddepth.inference import DepthPredictor, export_bundle, load_model
from hybriddepth.models import create_depth_net, create_pose_net
from hybriddepth.models.hybrid import FoldedHybridDepthNet, HybridDepthNet
from hybriddepth.models.towers import TextTower

HEIGHT, WIDTH = 64, 192
CONFIG_KEYS = {"format", "card", "files"}

# One worker for the module: its bundles' ONNX exports (about 10 s for the hybrid's) once.
pytestmark = pytest.mark.xdist_group("bundle")


@pytest.fixture(scope="session")
def save(write_depth_net):
    """``save(path, name, kwargs=None, **card) -> (net, path)``."""

    def write(path: Path, name: str, kwargs: dict | None = None, **card):
        return write_depth_net(path, name, kwargs, **card), path

    return write


def _images(batch: int, seed: int = 0) -> torch.Tensor:
    return torch.rand(batch, 3, HEIGHT, WIDTH, generator=torch.Generator().manual_seed(seed))


@pytest.fixture(scope="module")
def hybrid(tmp_path_factory: pytest.TempPathFactory, save) -> tuple[HybridDepthNet, Path, Path]:
    """The original hybrid_tiny, its depth-net file and its bundle with ONNX."""
    root = tmp_path_factory.mktemp("hybrid")
    net, path = save(root / "run" / DEPTH_FILE, "hybrid_tiny")
    export_bundle(path, root / "bundle", onnx=True)
    return net, path, root / "bundle"


@pytest.fixture(scope="module")
def mono(tmp_path_factory: pytest.TempPathFactory, save) -> tuple[torch.nn.Module, Path, Path]:
    """monodepth2_tiny (stereo-trained: metric), its file and the bundle ``hybrid-depth export
    --onnx`` writes of it."""
    root = tmp_path_factory.mktemp("mono")
    net, path = save(root / "run" / DEPTH_FILE, "monodepth2_tiny", scale="metric")
    code = main(
        ["export", "--checkpoint", str(root / "run"), "--out", str(root / "bundle"), "--onnx"]
    )
    assert code == 0
    return net, path, root / "bundle"


def test_the_cli_export_writes_a_bundle(mono, capsys) -> None:
    _, path, bundle = mono

    assert sorted(p.name for p in bundle.iterdir()) == [
        "config.json",
        "model.onnx",
        "model.safetensors",
    ]
    config = json.loads((bundle / "config.json").read_text())
    assert CONFIG_KEYS <= set(config)
    card = config["card"]
    assert config["format"] == "hybriddepth/2"
    assert card["name"] == "monodepth2_tiny" and card["options"] == {}
    assert (card["height"], card["width"], card["scale"]) == (HEIGHT, WIDTH, "metric")
    assert config["files"] == {"weights": "model.safetensors", "onnx": "model.onnx"}
    assert config["onnx"]["input"] == "images" and config["onnx"]["output"] == "disparity"
    assert card["folded"] is False  # nothing to fold in a Monodepth2
    assert load_file(bundle / "model.safetensors").keys() == load_file(path).keys()


def test_export_bundle_without_onnx(hybrid, tmp_path: Path) -> None:
    _, path, _ = hybrid

    config = export_bundle(path, tmp_path / "b")

    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == [
        "config.json",
        "model.safetensors",
    ]
    assert config == json.loads((tmp_path / "b" / "config.json").read_text())
    assert config["files"] == {"weights": "model.safetensors"}
    card = config["card"]
    assert (card["name"], card["options"], card["folded"]) == ("hybrid_tiny", {}, True)
    assert (card["height"], card["width"], card["scale"]) == (HEIGHT, WIDTH, "relative")


def test_an_export_over_an_earlier_bundle_replaces_it_whole(mono, tmp_path: Path) -> None:
    """The earlier bundle's ONNX graph must not stay beside new weights it does not match."""
    _, path, earlier = mono
    again = tmp_path / "bundle"
    shutil.copytree(earlier, again)
    export_bundle(path, again)  # without --onnx this time
    assert sorted(p.name for p in again.iterdir()) == ["config.json", "model.safetensors"]
    assert [p.name for p in tmp_path.iterdir()] == ["bundle"]  # no temporary folder left
    assert "onnx" not in json.loads((again / "config.json").read_text())["files"]


def test_the_hybrid_bundle_holds_no_text_encoder(hybrid) -> None:
    net, path, bundle = hybrid
    original = load_file(path)
    exported = load_file(bundle / "model.safetensors")
    config = json.loads((bundle / "config.json").read_text())

    assert config["card"]["folded"] is True
    assert any(k.startswith("prompts.text.") for k in original)  # the file had one
    assert not [k for k in exported if k.startswith("prompts.") or "text" in k]
    assert "align_weight" in exported
    # Everything else is the original's, tensor for tensor.
    kept = {k: v for k, v in original.items() if not k.startswith("prompts.")}
    assert set(exported) - {"align_weight"} == set(kept)
    for key, value in kept.items():
        torch.testing.assert_close(exported[key], value, rtol=0, atol=0)
    # scale * g, with g L2-normalised: 16 tokens x the text width, each row of norm 1 / 0.07.
    weight = exported["align_weight"]
    assert weight.shape == (16, net.prompts.text.embed_dim)
    torch.testing.assert_close(weight.norm(dim=1), torch.full((16,), 1 / 0.07))
    with safe_open(str(bundle / "model.safetensors"), framework="pt") as f:
        assert json.loads(f.metadata()["card"]) == config["card"]


def test_a_folded_bundle_loads_without_a_text_pass(hybrid, monkeypatch) -> None:
    """Its ALIGN weight is the file's: the form it loads into is built with a zero weight of
    that shape, not by encoding prompts whose weights are not loaded yet."""
    net, _, bundle = hybrid
    passes, encode = [], TextTower.encode_with_tokens

    def counted(self, *args, **kwargs):
        passes.append(1)
        return encode(self, *args, **kwargs)

    monkeypatch.setattr(TextTower, "encode_with_tokens", counted)
    unfolded = net.for_inference(fold=False)
    assert passes == [] and not unfolded.align_weight.any()
    assert unfolded.align_weight.shape == net.for_inference().align_weight.shape
    passes.clear()
    loaded = load_model(bundle).net
    assert passes == [] and isinstance(loaded, FoldedHybridDepthNet)
    torch.testing.assert_close(
        loaded.align_weight, load_file(bundle / "model.safetensors")["align_weight"], rtol=0, atol=0
    )


@pytest.mark.parametrize("align", ["replace", "concat", "none"])
def test_the_folded_bundle_reproduces_the_original_net(tmp_path: Path, align: str, save) -> None:
    net, path = save(tmp_path / DEPTH_FILE, "hybrid_tiny", {"align": align})
    export_bundle(path, tmp_path / "bundle")

    model = load_model(tmp_path / "bundle")
    folded = model.net

    assert isinstance(folded, FoldedHybridDepthNet) and model.card.options == {"align": align}
    assert model.card.folded
    assert not any(isinstance(m, TextTower) for m in folded.modules())
    assert ("align_weight" in folded.state_dict()) == (align != "none")
    x = _images(2, seed=1)
    with torch.no_grad():
        expected, found = net(x), folded(x)
    assert sorted(expected) == [0, 1, 2, 3]  # training decodes every scale
    assert sorted(found) == [0]  # inference the one it reads
    assert expected[0].std() > 1e-4  # a constant map would make the comparison moot
    assert found[0].shape == expected[0].shape
    torch.testing.assert_close(found[0], expected[0], atol=1e-5, rtol=0)


@pytest.mark.parametrize("which", ["mono", "hybrid"])
@pytest.mark.parametrize("batch", [1, 3])
def test_onnx_matches_torch(request, which: str, batch: int) -> None:
    import onnxruntime

    _, _, bundle = request.getfixturevalue(which)
    predictor = DepthPredictor.from_checkpoint(bundle, device="cpu")
    session = onnxruntime.InferenceSession(
        str(bundle / "model.onnx"), providers=["CPUExecutionProvider"]
    )
    assert [i.name for i in session.get_inputs()] == ["images"]
    assert [o.name for o in session.get_outputs()] == ["disparity"]

    x = _images(batch, seed=10 + batch)
    (found,) = session.run(["disparity"], {"images": x.numpy()})
    with torch.no_grad():
        expected = predictor.net(x)[0].numpy()

    assert found.shape == expected.shape == (batch, 1, HEIGHT, WIDTH)
    np.testing.assert_allclose(found, expected, atol=1e-4, rtol=0)


@pytest.mark.e2e
def test_the_cli_export_refuses_stage1_and_pose_files(tmp_path: Path, capsys) -> None:
    stage1 = save_stage1(
        tmp_path / "stage1.safetensors", create_depth_net("hybrid_tiny").stage1_modules(), {}
    )
    pose = save_network(
        tmp_path / "pose_net.safetensors",
        create_pose_net("posenet_tiny"),
        NetworkCard("pose", "posenet_tiny", {}, height=64, width=192),
    )

    for path, words in ((stage1, "stage-1"), (pose, "pose net")):
        out = tmp_path / f"out-{path.stem}"
        assert main(["export", "--checkpoint", str(path), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert "hybrid-depth export: error:" in err and words in err
        assert not out.exists()


@pytest.mark.slow
def test_the_full_size_inference_form_has_no_text_tower_and_the_same_output() -> None:
    torch.manual_seed(0)
    net = create_depth_net("hybrid_rn50_vitb14").eval()  # random weights: nothing downloaded

    folded = net.for_inference().eval()

    names = [n for n, _ in folded.named_parameters()] + [n for n, _ in folded.named_buffers()]
    names += list(folded.state_dict())
    assert not [n for n in names if "text" in n or "prompts" in n]
    assert not any(isinstance(m, TextTower) for m in folded.modules())
    count = sum(p.numel() for p in net.parameters())
    prompts = sum(p.numel() for p in net.prompts.parameters())
    assert sum(p.numel() for p in folded.parameters()) == count - prompts
    assert folded.align_weight.shape == (256, net.prompts.text.embed_dim)

    x = torch.rand(1, 3, 192, 640, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        expected, found = net(x), folded(x)
    assert sorted(found) == [0] and expected[0].std() > 1e-4
    torch.testing.assert_close(found[0], expected[0], atol=1e-5, rtol=0)


def test_the_bundle_weights_file_alone_loads_too(tmp_path: Path) -> None:
    torch.manual_seed(0)
    source = tmp_path / DEPTH_FILE
    card = NetworkCard("depth", "hybrid_tiny", {}, height=64, width=192, scale="metric")
    save_network(source, create_depth_net("hybrid_tiny"), card)
    export_bundle(source, tmp_path / "bundle")
    alone = DepthPredictor.from_checkpoint(tmp_path / "bundle/model.safetensors", device="cpu")
    whole = DepthPredictor.from_checkpoint(tmp_path / "bundle", device="cpu")
    assert alone.scale == whole.scale == "metric"
    image = np.random.default_rng(0).random((40, 100, 3)).astype(np.float32)
    np.testing.assert_array_equal(alone.infer(image).disparity, whole.infer(image).disparity)
