"""Every registered net, forward and backward at a small size; the factory's errors; weight files.

Tier 1 of the test plan: shapes, value ranges, finiteness, a gradient for every trainable
parameter. One full-size test checks the 640x192 shapes and Monodepth2's parameter count.
"""

from __future__ import annotations

import re

import pytest
import timm
import torch
from safetensors.torch import save_file

from hybriddepth.errors import ConfigError, DataError
from hybriddepth.models import (
    create_depth_net,
    create_pose_net,
    list_depth_nets,
    list_pose_nets,
    uses_neighbour_frames,
)
from hybriddepth.models.registry import without_random_init

HEIGHT, WIDTH = 64, 96  # the deepest (stride-32) map is 2x3


def _batch(name: str) -> int:
    return 2 if name.endswith("_tiny") else 1  # two samples where it is cheap, to mix up none


def _undo_zero_init(net: torch.nn.Module) -> None:
    """timm zero-initialises the last BatchNorm scale of every residual block, which makes the
    first-step gradient of the block's other layers exactly zero; set those scales to one so that
    a zero gradient can only mean a broken path."""
    for module in net.modules():
        if isinstance(module, torch.nn.BatchNorm2d) and not module.weight.any():
            torch.nn.init.ones_(module.weight)


def _assert_every_parameter_has_a_gradient(net: torch.nn.Module) -> None:
    trainable = [(n, p) for n, p in net.named_parameters() if p.requires_grad]
    assert trainable, "the net has no trainable parameters"
    missing = [n for n, p in trainable if p.grad is None]
    assert not missing, f"{len(missing)} parameters received no gradient: {missing}"
    not_finite = [n for n, p in trainable if not torch.isfinite(p.grad).all()]
    assert not not_finite, f"non-finite gradients: {not_finite}"
    zero = [n for n, p in trainable if not p.grad.abs().sum() > 0]
    assert not zero, f"all-zero gradients: {zero}"


def test_the_registries_hold_the_documented_nets():
    assert {"monodepth2_r18", "monodepth2_r50", "monodepth2_tiny"} <= set(list_depth_nets())
    assert {"posenet_r18", "posenet_tiny"} <= set(list_pose_nets())


def _full_size_towers(name: str) -> bool:
    return "hybrid" in name and not name.endswith("_tiny")  # CLIP RN50 and DINOv2 ViT-B


@pytest.mark.parametrize(
    "name",
    [
        pytest.param(n, marks=pytest.mark.slow) if _full_size_towers(n) else n
        for n in list_depth_nets()
    ],
)
def test_depth_net_forward_backward(name):
    torch.manual_seed(0)
    batch, height, width = _batch(name), HEIGHT, WIDTH
    net = create_depth_net(name).train()
    _undo_zero_init(net)
    assert net.input_multiple == 32
    images = torch.rand(batch, 3, height, width)

    disps = net(images)

    assert sorted(disps) == [0, 1, 2, 3]
    for scale, disp in disps.items():
        assert disp.shape == (batch, 1, height // 2**scale, width // 2**scale), scale
        assert torch.isfinite(disp).all(), scale
        assert disp.min() > 0 and disp.max() < 1, f"scale {scale}: not a sigmoid disparity"
    loss = sum(disp.mean() for disp in disps.values())
    if uses_neighbour_frames(name):  # Mono-ViFI: the multi-frame path trains the fusion too
        levels = net.encode(images)  # one encoding as all three frames': the full-size net is slow
        flow = torch.rand(batch, 2, height, width) - 0.5
        mask = torch.rand(batch, 1, height, width)
        fused = net.fused((levels, levels, levels), (flow, -flow), mask, (height, width))
        assert sorted(fused) == sorted(disps) and fused[0].shape == disps[0].shape
        loss = loss + sum(disp.mean() for disp in fused.values())
    loss.backward()
    _assert_every_parameter_has_a_gradient(net)


@pytest.mark.parametrize("name", list_pose_nets())
def test_pose_net_forward_backward(name):
    torch.manual_seed(0)
    batch, height, width = _batch(name), HEIGHT, WIDTH
    net = create_pose_net(name).train()
    _undo_zero_init(net)
    pair = torch.rand(batch, 6, height, width)

    axisangle, translation = net(pair)

    assert axisangle.shape == (batch, 1, 3)
    assert translation.shape == (batch, 1, 3)
    assert torch.isfinite(axisangle).all() and torch.isfinite(translation).all()
    (axisangle.square().sum() + translation.square().sum()).backward()
    _assert_every_parameter_has_a_gradient(net)


@pytest.mark.parametrize(("height", "width"), [(64, 100), (70, 96)])
def test_depth_net_rejects_a_size_that_is_not_a_multiple_of_32(height, width):
    net = create_depth_net("monodepth2_tiny")
    with pytest.raises(ConfigError, match=rf"multiples of 32.*got {height}x{width}"):
        net(torch.rand(1, 3, height, width))


def _re_shape(shape: tuple[int, ...]) -> str:
    return r"\(" + r", ".join(map(str, shape)) + r"\)"


@pytest.mark.parametrize("shape", [(1, 1, 64, 96), (1, 4, 64, 96), (3, 64, 96)])
def test_depth_net_rejects_a_wrong_channel_count(shape):
    net = create_depth_net("monodepth2_tiny")
    with pytest.raises(ConfigError, match=r"\(B, 3, H, W\).*" + _re_shape(shape)):
        net(torch.rand(*shape))


def test_unknown_net_name_lists_the_registered_ones():
    with pytest.raises(ConfigError, match=r"unknown depth net 'monodepth3'") as err:
        create_depth_net("monodepth3")
    for name in list_depth_nets():
        assert name in str(err.value)
    with pytest.raises(ConfigError, match=r"unknown pose net 'posenet_r34'") as err:
        create_pose_net("posenet_r34")
    for name in list_pose_nets():
        assert name in str(err.value)


def test_unknown_option_is_named():
    with pytest.raises(
        ConfigError,
        match=r"no option\(s\) \['width'\].*accepts \['initial_disparity', 'pretrained'\]",
    ):
        create_depth_net("monodepth2_r18", width=8)
    with pytest.raises(ConfigError, match=r"posenet_tiny.*no option\(s\) \['pretrained'\]"):
        create_pose_net("posenet_tiny", pretrained=False)


@pytest.mark.parametrize(
    "create, name",
    [
        (create_depth_net, "monodepth2_tiny"),
        (create_depth_net, "hybrid_tiny"),
        (create_depth_net, "manydepth_hybrid_tiny"),
        (create_depth_net, "monovifi_hybrid_tiny"),
        (create_pose_net, "posenet_tiny"),
    ],
)
def test_a_net_built_without_random_init_and_loaded_is_the_net_loaded(create, name):
    torch.manual_seed(0)
    net = create(name).eval()
    with without_random_init():
        skipped = create(name).eval()
    assert skipped.state_dict().keys() == net.state_dict().keys()
    skipped.load_state_dict(net.state_dict())
    # the buffers a file does not hold (a tokenised template, a causal mask) were computed
    assert all(torch.equal(a, b) for a, b in zip(net.buffers(), skipped.buffers(), strict=True))
    torch.manual_seed(1)
    images = torch.rand(1, 6 if "pose" in name else 3, 64, 96)
    with torch.no_grad():
        ours, theirs = skipped(images), net(images)
    if isinstance(ours, dict):  # a depth net's disparities, a pose net's (axisangle, translation)
        ours, theirs = ours.values(), theirs.values()
    assert all(torch.equal(a, b) for a, b in zip(ours, theirs, strict=True))


def test_a_net_built_without_random_init_draws_no_random_numbers_but_other_threads_do():
    import threading

    torch.manual_seed(0)
    state = torch.random.get_rng_state()
    drawn = []
    with without_random_init():
        create_depth_net("monodepth2_tiny")
        create_pose_net("posenet_tiny")
        assert torch.equal(torch.random.get_rng_state(), state)  # no weight was drawn
        elsewhere = threading.Thread(target=lambda: drawn.append(torch.zeros(9).uniform_(1, 2)))
        elsewhere.start()
        elsewhere.join()
    assert drawn[0].min() >= 1  # another thread's fills fill
    torch.manual_seed(0)
    create_depth_net("monodepth2_tiny")
    assert not torch.equal(torch.random.get_rng_state(), state)  # as without it


@pytest.mark.parametrize("name", ["monodepth2_tiny", "monodepth2_r18", "monovifi_tiny"])
def test_initial_disparity_is_where_the_untrained_heads_start(name):
    torch.manual_seed(0)
    images = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        default = create_depth_net(name)(images)  # PyTorch's initialisation: about 0.5
        started = create_depth_net(name, initial_disparity=0.05)
        out = started(images)
    logit = -2.944438979166440  # log(0.05 / 0.95)
    heads = [h for n, m in started.named_modules() if n.endswith("heads") for h in m]
    assert len(heads) == (8 if name.startswith("monovifi") else 4)  # Mono-ViFI: two decoders
    for head in heads:
        torch.testing.assert_close(head.bias, torch.full((1,), logit), atol=1e-7, rtol=0)
    for s in range(4):
        assert 0.3 < default[s].median() < 0.7, (s, default[s].median())
        assert 0.025 < out[s].median() < 0.1, (s, out[s].median())


@pytest.mark.parametrize(
    "value", [0, 1, 0.0, 1.0, -0.05, 1.5, float("nan"), float("inf"), "0.05", True, [0.05]]
)
def test_an_initial_disparity_outside_the_sigmoid_s_range_is_named(value):
    with pytest.raises(ConfigError, match=r"initial_disparity=.*give a number in \(0, 1\)"):
        create_depth_net("monodepth2_tiny", initial_disparity=value)


@pytest.mark.parametrize(
    ("create", "name"), [(create_depth_net, "monodepth2_r18"), (create_pose_net, "posenet_r18")]
)
def test_pretrained_true_offline_says_what_to_do(create, name, tmp_path, monkeypatch):
    # An empty hub cache, so weights cached on this machine cannot make the fetch succeed.
    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path))
    with pytest.raises(ConfigError, match=r"ImageNet weights of resnet18.*Offline\?") as err:
        create(name, pretrained=True)
    assert "pretrained=<local .safetensors file>" in str(err.value)
    assert "pretrained=false" in str(err.value)


@pytest.fixture(scope="module")
def resnet18_weights(tmp_path_factory):
    """A random timm ResNet-18 (with its classifier) saved as a .safetensors state dict."""
    torch.manual_seed(1)
    state = timm.create_model("resnet18", num_classes=1000).state_dict()
    path = tmp_path_factory.mktemp("weights") / "resnet18.safetensors"
    save_file(state, str(path))
    return path, state


def test_depth_net_loads_a_local_weights_file(resnet18_weights):
    path, state = resnet18_weights
    net = create_depth_net("monodepth2_r18", pretrained=str(path))
    body = net.encoder.body.state_dict()
    for key in ("conv1.weight", "bn1.running_var", "layer1.0.conv1.weight", "layer4.1.bn2.bias"):
        torch.testing.assert_close(body[key], state[key], rtol=0, atol=0, msg=key)


def test_pose_net_adapts_the_local_conv1_to_six_channels(resnet18_weights):
    path, state = resnet18_weights
    net = create_pose_net("posenet_r18", pretrained=path)  # a Path works as well as a str
    conv1 = net.encoder.body.conv1.weight.detach()
    original = state["conv1.weight"]
    assert conv1.shape == (64, 6, 7, 7)
    # timm repeats the RGB filters over both frames and scales them by 3 / in_chans, so the
    # response to two identical frames equals the original response to one.
    torch.testing.assert_close(conv1[:, :3], conv1[:, 3:], rtol=0, atol=0)
    torch.testing.assert_close(conv1[:, :3], original * 0.5)
    torch.testing.assert_close(
        net.encoder.body.state_dict()["layer1.0.conv1.weight"], state["layer1.0.conv1.weight"]
    )


def test_missing_weights_file_is_a_config_error(tmp_path):
    missing = tmp_path / "no_such.safetensors"
    with pytest.raises(
        ConfigError, match=re.escape(f"pretrained weights file {missing} not found")
    ):
        create_depth_net("monodepth2_r18", pretrained=str(missing))


def test_weights_file_with_foreign_keys_is_refused(resnet18_weights, tmp_path):
    _, state = resnet18_weights
    prefixed = tmp_path / "prefixed.safetensors"
    save_file({f"encoder.body.{k}": v for k, v in state.items()}, str(prefixed))
    with pytest.raises(ConfigError, match=r"prefixed\.safetensors"):
        create_depth_net("monodepth2_r18", pretrained=str(prefixed))


def test_a_weights_file_with_nan_is_refused(resnet18_weights, tmp_path):
    _, state = resnet18_weights
    state = {k: v.clone() for k, v in state.items()}
    state["layer2.0.bn1.running_var"][3] = float("nan")
    path = tmp_path / "nan.safetensors"
    save_file(state, str(path))
    with pytest.raises(
        DataError, match=rf"{re.escape(str(path))}: 1 of \d+ tensors hold NaN .*layer2\.0\.bn1"
    ):
        create_depth_net("monodepth2_r18", pretrained=str(path))


@pytest.mark.slow
def test_monodepth2_r18_at_full_size():
    net = create_depth_net("monodepth2_r18").eval()
    assert sum(p.numel() for p in net.parameters()) == 14_329_236
    with torch.no_grad():
        disps = net(torch.rand(1, 3, 192, 640))
    assert {s: tuple(d.shape) for s, d in disps.items()} == {
        0: (1, 1, 192, 640),
        1: (1, 1, 96, 320),
        2: (1, 1, 48, 160),
        3: (1, 1, 24, 80),
    }
    assert all(torch.isfinite(d).all() for d in disps.values())


_CHANNELS_LAST_STEP = """
import torch
from hybriddepth.models import create_depth_net, create_pose_net
torch.manual_seed(0)
depth, pose = create_depth_net("monodepth2_tiny"), create_pose_net("posenet_tiny")
for _ in range(3):
    frames = torch.rand(1, 192, 640, 6).permute(0, 3, 1, 2)  # channels-last, as jittered frames
    loss = sum(d.mean() for d in depth(frames[:, :3]).values())
    (loss + sum(t.sum() for t in pose(frames))).backward()
print("ok")
"""


@pytest.mark.e2e
def test_channels_last_inputs_train_without_corrupting_the_heap():
    """PyTorch 2.14's CPU backward of some strided convolutions of channels-last activations
    aborts the process ("double free or corruption"): the nets make their input contiguous. Run
    apart, so that a regression fails this test instead of killing the suite."""
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "-c", _CHANNELS_LAST_STEP], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0 and "ok" in done.stdout, done.stderr[-2000:]
