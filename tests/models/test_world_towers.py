"""The world-pretrained towers the package ships: they equal their cards, load through every
``world`` tag, differ from a random start, and a net of other shapes refuses them."""

import hashlib

import pytest
import safetensors.torch
import torch

from hybriddepth.errors import ConfigError
from hybriddepth.models import create_depth_net, create_pose_net
from hybriddepth.models.registry import create_bev_net
from hybriddepth.models.towers import world
from hybriddepth.models.towers.clip import create_clip
from hybriddepth.models.towers.dino import DinoTower


def shipped(tower: str) -> dict[str, torch.Tensor]:
    """The shipped file's tensors, floating ones in float32 as a net holds them."""
    state = safetensors.torch.load_file(str(world.world_file(tower)))
    return {k: v.float() if v.is_floating_point() else v for k, v in state.items()}


@pytest.mark.parametrize("tower", world.TOWERS)
def test_each_shipped_file_equals_its_card(tower):
    path = world.world_file(tower)
    card = world.world_card(tower)
    state = safetensors.torch.load_file(str(path))
    assert card["tower"] == tower
    assert card["file"]["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert card["file"]["tensors"] == len(state)
    assert card["file"]["parameters"] == sum(v.numel() for v in state.values())
    assert {v.dtype for v in state.values() if v.is_floating_point()} == {torch.float16}
    assert card["stills"]["seed"] not in (0, card["probe_stills"]["seed"])  # not the demo's
    assert card["command"].startswith(f"hybrid-depth pretrain-towers {tower} ")
    assert card["seconds"] <= 30 * 60
    for probe, value in card["probes"]["pretrained"].items():
        assert value > card["probes"]["random"][probe], probe


def test_the_shipped_clip_finds_captions_its_random_start_does_not():
    from hybriddepth.data.synthetic.stills import render_stills
    from hybriddepth.eval.probes import caption_retrieval

    stills = render_stills(world.world_card("clip")["probe_stills"]["seed"], 10, 2)  # held out
    top1, top5 = caption_retrieval(create_clip("RN50", "world", tiny=True), stills)
    torch.manual_seed(0)
    random_top1, random_top5 = caption_retrieval(create_clip("RN50", tiny=True), stills)
    assert top1 >= random_top1 + 0.3 and top5 >= random_top5 + 0.3


def test_the_shipped_towers_fit_in_40_mb():
    assert sum(world.world_file(t).stat().st_size for t in world.TOWERS) <= 40e6


def assert_holds(module: torch.nn.Module, state: dict[str, torch.Tensor], prefix: str = ""):
    """Every tensor of ``state`` is the module's tensor of the same name (under ``prefix``)."""
    own = module.state_dict()
    for key, value in state.items():
        if prefix + key in own:
            torch.testing.assert_close(own[prefix + key], value, rtol=0, atol=0, msg=key)
    assert sum(prefix + k in own for k in state) >= len(own) * 0.5


def test_hybrid_tiny_loads_both_towers_by_tag():
    net = create_depth_net("hybrid_tiny", clip_weights="world", dino_weights="world")
    clip, dino = shipped("clip"), shipped("dino")
    visual = {k.removeprefix("visual."): v for k, v in clip.items() if k.startswith("visual.")}
    assert_holds(net.encoder.clip, {k: v for k, v in visual.items() if "attnpool" not in k})
    assert_holds(net.encoder.dino.model, dino)
    torch.testing.assert_close(
        net.prompts.text.token_embedding.weight, clip["token_embedding.weight"], rtol=0, atol=0
    )
    torch.manual_seed(0)
    random = create_depth_net("hybrid_tiny")
    for pretrained, start in (
        (net.encoder.clip.layer4[0].conv1.weight, random.encoder.clip.layer4[0].conv1.weight),
        (
            net.encoder.dino.model.blocks[3].mlp.fc2.weight,
            random.encoder.dino.model.blocks[3].mlp.fc2.weight,
        ),
        (
            net.prompts.text.transformer.resblocks[1].attn.in_proj_weight,
            random.prompts.text.transformer.resblocks[1].attn.in_proj_weight,
        ),
    ):
        assert (pretrained - start).abs().mean() > 0.1 * start.abs().mean()


def trunk_of(net: torch.nn.Module) -> torch.nn.Module:
    """The timm ResNet inside a net."""
    return next(m for m in net.modules() if hasattr(m, "layer4") and hasattr(m, "conv1"))


@pytest.mark.parametrize(
    ("kind", "name"),
    [
        ("depth", "monodepth2_r18"),
        ("depth", "manydepth_r18"),
        ("depth", "monovifi_r18"),
        ("pose", "posenet_r18"),
        ("bev", "bevdet_r50_tiny"),
    ],
)
def test_every_resnet_18_trunk_loads_the_world_resnet(kind, name):
    create = {"depth": create_depth_net, "pose": create_pose_net, "bev": create_bev_net}[kind]
    net = create(name, pretrained="world")
    state = shipped("resnet")
    own = trunk_of(net).state_dict()
    for key in ("layer1.0.conv1.weight", "layer4.1.bn2.running_var", "bn1.weight"):
        torch.testing.assert_close(own[key], state[key], rtol=0, atol=0)
    torch.manual_seed(0)
    start = trunk_of(create(name)).state_dict()
    floats = [k for k, v in state.items() if k in own and v.is_floating_point()]
    moved = [k for k in floats if not torch.equal(own[k], start[k])]
    assert len(moved) == len(floats) >= 100  # every weight and statistic, none at its start
    first = own["conv1.weight"]
    if first.shape[1] == 3:
        torch.testing.assert_close(first, state["conv1.weight"], rtol=0, atol=0)
    else:  # a pose net's 6 channels: timm spreads the 3 over them
        torch.testing.assert_close(first.sum(1), state["conv1.weight"].sum(1), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    ("build", "shapes"),
    [
        (lambda: create_clip("RN50", "world"), "(32, 3, 3, 3)"),
        (lambda: create_depth_net("monodepth2_r50", pretrained="world"), "(64, 64, 1, 1)"),
        (lambda: DinoTower("vit_small_patch14_dinov2", weights="world"), "(1, 1370, 384)"),
    ],
)
def test_a_world_tag_on_a_tower_of_other_shapes_stops_with_both_shapes(build, shapes):
    with pytest.raises(ConfigError) as raised:
        build()
    message = str(raised.value)
    assert "in the file" in message and "in the model" in message and shapes in message
    assert "the world-pretrained" in message


def test_a_missing_shipped_file_names_the_command_that_rebuilds_it(monkeypatch, tmp_path):
    monkeypatch.setattr(world, "folder", lambda: tmp_path)
    with pytest.raises(ConfigError, match="hybrid-depth pretrain-towers dino"):
        create_depth_net("hybrid_tiny", dino_weights="world")
