"""The CLIP, DINOv2 and text towers: shapes, exactness of the cheap text paths, gradients, weights.

Everything runs on random weights; the full-size RN50 / ViT-B/14 tests are marked slow.
"""

from __future__ import annotations

import copy
import os
import time

import pytest
import timm
import torch
from safetensors.torch import save_file
from torch import nn

from hybriddepth.errors import ConfigError
from hybriddepth.models.towers import ClipVisualTower, DinoTower, TextTower, create_clip

PROMPTS = [
    "This patch appears to be very distant.",
    "close",
    "a longer prompt, with quite a few more words than the template, to test the padding",
]
TEMPLATE = "This patch appears to be X"
TINY_DINO = dict(embed_dim=32, depth=4, num_heads=2)
SIZES = ["tiny", pytest.param("full", marks=pytest.mark.slow)]
offline = pytest.mark.skipif(
    os.environ.get("HF_HUB_OFFLINE") != "1", reason="needs HF_HUB_OFFLINE=1 (tests/conftest.py)"
)


@pytest.fixture(scope="module")
def full_clip():
    return create_clip("RN50")


@pytest.fixture
def clip_model(request):
    """A tiny or full-size RN50 CLIP, by the test's ``size`` parameter."""
    if request.param == "full":
        return request.getfixturevalue("full_clip")
    torch.manual_seed(0)
    return create_clip(tiny=True)


def _seq_lengths(text: TextTower) -> list[int]:
    """Records the sequence length of every run of the text transformer."""
    lengths: list[int] = []
    text.transformer.register_forward_pre_hook(lambda _, args: lengths.append(args[0].shape[1]))
    return lengths


# --- TextTower --------------------------------------------------------------------------------


@pytest.mark.parametrize("clip_model", SIZES, indirect=True)
def test_encode_prompts_equals_open_clip_on_the_truncated_context(clip_model):
    text = TextTower.from_clip(clip_model)
    tokens = text.tokenize(PROMPTS)
    assert tokens.shape == (3, 77)
    exact_length = int(tokens.argmax(dim=-1).max()) + 1  # the last EOT, plus one
    assert exact_length < 77
    with torch.no_grad():
        reference = clip_model.encode_text(tokens)
        lengths = _seq_lengths(text)  # the transformer is shared: hook it after open_clip's run
        ours = text.encode_prompts(PROMPTS)

    assert lengths == [exact_length]
    assert ours.shape == (3, text.embed_dim)
    assert (ours - reference).abs().max() < 1e-5


def _block_tokens(text: TextTower) -> list[tuple[int, int]]:
    """Records (sequences, tokens) of every run of the first transformer block's MLP."""
    shapes: list[tuple[int, int]] = []
    mlp = text.transformer.resblocks[0].mlp
    mlp.register_forward_pre_hook(lambda _, args: shapes.append(tuple(args[0].shape[:2])))
    return shapes


def _with_words(text: TextTower, token_ids, placeholder: int, learnable) -> torch.Tensor:
    """The template's word embeddings with ``learnable`` at the placeholder (N, L, width)."""
    words = text.token_embedding(token_ids).expand(learnable.shape[0], -1, -1)
    return torch.cat([words[:, :placeholder], learnable[:, None], words[:, placeholder + 1 :]], 1)


@pytest.mark.parametrize("clip_model", SIZES, indirect=True)
def test_learnable_words_equal_real_words_and_take_gradients(clip_model):
    text = TextTower.from_clip(clip_model)
    token_ids, placeholder, eot = text.prompt_template(TEMPLATE)
    assert eot == len(token_ids) - 1 and token_ids[eot] == token_ids.max()
    words = ["close", "distant"]
    word_ids = [text.tokenizer.encode(word) for word in words]
    assert all(len(ids) == 1 for ids in word_ids)
    learnable = text.token_embedding.weight[[ids[0] for ids in word_ids]].clone()
    learnable.requires_grad_(True)
    shapes = _block_tokens(text)

    features = text.encode_with_tokens(token_ids, placeholder, learnable)
    features.square().sum().backward()

    # the words before the placeholder, the same in every prompt, go through the layers once
    assert shapes == [(1, placeholder), (2, len(token_ids) - placeholder)]
    with torch.no_grad():
        reference = text.encode_prompts([TEMPLATE.replace("X", word) for word in words])
    assert (features - reference).abs().max() < 1e-5
    assert learnable.grad.abs().sum() > 0
    assert not any(p.requires_grad for p in text.parameters())
    assert all(p.grad is None for p in text.parameters())
    # in float64, features and gradients are those of the whole prompts through open_clip's
    # transformer to 1e-10 (in float32 the gradients differ by rounding, about 1e-6 of them)
    text = copy.deepcopy(text).double()
    ours, whole = (learnable.detach().double().requires_grad_(True) for _ in range(2))
    features = text.encode_with_tokens(token_ids, placeholder, ours)
    x = _with_words(text, token_ids, placeholder, whole)
    reference = text._encode_embeddings(x, torch.full((2,), eot))
    (features * reference.detach().sin()).sum().backward()
    (reference * reference.detach().sin()).sum().backward()
    torch.testing.assert_close(features, reference, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(ours.grad, whole.grad, rtol=1e-10, atol=1e-10)


def test_a_tower_whose_blocks_differ_takes_the_whole_prompts_through_its_transformer():
    torch.manual_seed(0)
    text = TextTower.from_clip(create_clip(tiny=True))
    token_ids, placeholder, _ = text.prompt_template(TEMPLATE)
    learnable = torch.randn(3, text.width)
    with torch.no_grad():
        shared = text.encode_with_tokens(token_ids, placeholder, learnable)
        text.transformer.resblocks[0].attn.head_scale = nn.Parameter(torch.ones(1, 1, 1) * 2)
        shapes = _block_tokens(text)
        scaled = text.encode_with_tokens(token_ids, placeholder, learnable)
        x = _with_words(text, token_ids, placeholder, learnable)
        assert shapes == [(3, len(token_ids))]  # not the prefix alone
        reference = text._encode_embeddings(x, torch.full((3,), len(token_ids) - 1))
    assert (scaled - reference).abs().max() < 1e-5 and (scaled - shared).abs().max() > 1e-3


@pytest.mark.slow
def test_full_text_tower_dimensions(full_clip):
    text = TextTower.from_clip(full_clip)
    assert (text.width, text.embed_dim, text.context_length) == (512, 1024, 77)


def test_text_tower_stays_frozen_in_a_training_parent():
    text = TextTower.from_clip(create_clip(tiny=True))
    parent = nn.ModuleDict({"text": text, "head": nn.Linear(2, 2)})

    parent.train()

    assert parent.head.training
    assert not any(module.training for module in text.modules())
    assert not any(p.requires_grad for p in text.parameters())


@pytest.mark.parametrize(
    ("template", "placeholder"),
    [
        ("This patch appears to be far.", "X"),  # no placeholder
        ("X or X.", "X"),  # twice
        ("This patch appears to be very distant.", "very distant"),  # two tokens
    ],
)
def test_prompt_template_needs_one_single_token_placeholder(template, placeholder):
    text = TextTower.from_clip(create_clip(tiny=True))
    with pytest.raises(ConfigError, match="placeholder"):
        text.prompt_template(template, placeholder)


def test_text_tower_needs_an_eot_pooled_causal_clip():
    clip_model = create_clip(tiny=True)
    clip_model.text_pool_type = "last"
    with pytest.raises(ConfigError, match="argmax"):
        TextTower.from_clip(clip_model)


# --- ClipVisualTower ---------------------------------------------------------------------------


def test_tiny_clip_visual_tower_strides_and_gradients():
    clip_model = create_clip(tiny=True)
    tower = ClipVisualTower.from_clip(clip_model)
    images = torch.rand(2, 3, 64, 96)

    features = tower(images)
    sum(f.sum() for f in features).backward()

    assert tower.channels == [32, 64, 128, 256]
    assert [f.shape for f in features] == [
        (2, c, 64 // s, 96 // s) for c, s in zip(tower.channels, tower.strides, strict=True)
    ]
    assert not [n for n, p in tower.named_parameters() if p.grad is None]
    # no attention pool, and otherwise open_clip's names: visual's state dict loads as it is
    visual_keys = {k for k in clip_model.visual.state_dict() if not k.startswith("attnpool.")}
    assert set(tower.state_dict()) == visual_keys


@pytest.mark.slow
def test_full_clip_visual_tower_at_640x192(full_clip):
    tower = ClipVisualTower(full_clip.visual).eval()
    with torch.no_grad():
        features = tower(torch.rand(1, 3, 192, 640))
    assert [tuple(f.shape) for f in features] == [
        (1, 256, 48, 160),
        (1, 512, 24, 80),
        (1, 1024, 12, 40),
        (1, 2048, 6, 20),
    ]
    assert not any("attnpool" in name for name, _ in tower.named_parameters())


def test_clip_visual_tower_needs_a_modified_resnet():
    with pytest.raises(ConfigError, match="ModifiedResNet"):
        ClipVisualTower(nn.Conv2d(3, 8, 3))


# --- DinoTower ---------------------------------------------------------------------------------


def test_tiny_dino_tower_at_an_odd_size_gives_every_parameter_a_gradient():
    tower = DinoTower(indices=(0, 1, 2, 3), **TINY_DINO)
    images = torch.rand(2, 3, 50, 70)  # runs at 56x70: 4x5 tokens

    features = tower(images)
    sum(f.sum() for f in features).backward()

    assert [tuple(f.shape) for f in features] == [(2, 32, 4, 5)] * 4
    assert tower.channels == [32] * 4 and tower.patch_size == 14
    no_grad = [n for n, p in tower.named_parameters() if p.grad is None or not p.grad.any()]
    assert not no_grad


@pytest.mark.parametrize("norm", [True, False])
def test_dino_tower_prunes_what_its_indices_do_not_reach(norm):
    """Blocks after the last index and the head go; the final norm stays when the taps use it."""
    tower = DinoTower(indices=(0, 2), norm=norm, **TINY_DINO)
    assert len(tower.model.blocks) == 3
    keys = set(tower.model.state_dict())
    assert not any(key.startswith("head.") for key in keys)
    final_norm = {key for key in keys if key.startswith("norm.")}
    assert final_norm == ({"norm.weight", "norm.bias"} if norm else set())
    features = tower(torch.rand(1, 3, 28, 42))
    sum(f.sum() for f in features).backward()
    assert all(p.grad is not None for p in tower.parameters())  # nothing kept that is unused


@pytest.mark.parametrize(
    ("size", "runs_at"),
    [((192, 640), (196, 644)), ((196, 644), (196, 644)), ((21, 35), (28, 42)), ((6, 20), (14, 14))],
)
def test_dino_input_size_rounds_to_the_nearest_patch_multiple(size, runs_at):
    assert DinoTower(depth=1, embed_dim=32, num_heads=2, indices=(0,)).input_size(*size) == runs_at


@pytest.mark.parametrize("indices", [(2, 1), (0, 4), (-1,), ()])
def test_dino_indices_must_be_increasing_blocks(indices):
    with pytest.raises(ConfigError, match="indices"):
        DinoTower(indices=indices, **TINY_DINO)


@pytest.mark.slow
def test_full_dino_tower_at_640x192():
    tower = DinoTower().eval()
    with torch.no_grad():
        features = tower(torch.rand(1, 3, 192, 640))
    assert [tuple(f.shape) for f in features] == [(1, 768, 14, 46)] * 4


# --- weights -----------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".safetensors", ".pt"])
def test_clip_weights_file_round_trip(tmp_path, suffix):
    source = create_clip(tiny=True)
    path = tmp_path / f"clip{suffix}"
    if suffix == ".safetensors":
        save_file(source.state_dict(), path)
    else:
        torch.save(source.state_dict(), path)

    torch.manual_seed(1)  # a different random init, so equality comes from the file
    loaded = create_clip(tiny=True, weights=str(path))

    for key, value in source.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key


def test_dino_weights_file_round_trip(tmp_path):
    source = timm.create_model("vit_base_patch14_dinov2", **TINY_DINO)
    path = tmp_path / "dino.safetensors"
    save_file(source.state_dict(), path)

    tower = DinoTower(weights=path, indices=(0, 1, 2, 3), **TINY_DINO)

    reference = source.state_dict()
    for key, value in tower.model.state_dict().items():
        assert torch.equal(value, reference[key]), key


def test_openai_torchscript_clip_archive_loads_without_running_its_code(tmp_path):
    """OpenAI publishes CLIP as a TorchScript archive (RN50.pt): a tiny CLIP traced to one stands
    in. Its tensors are read from the archive (nothing of its code or pickles runs) and its
    constant attention mask, which open_clip rebuilds, is dropped."""
    source = create_clip(tiny=True).eval()
    scripted = torch.jit.trace_module(source, {"encode_image": torch.rand(1, 3, 64, 64)})
    path = tmp_path / "RN50.pt"
    scripted.save(str(path))
    assert "attn_mask" in scripted.state_dict()  # what the archive holds beyond open_clip's keys

    torch.manual_seed(1)  # a different random init, so equality comes from the file
    loaded = create_clip(tiny=True, weights=path)

    assert loaded.state_dict().keys() == source.state_dict().keys()
    for key, value in source.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key


def test_meta_dinov2_layout_loads(tmp_path):
    """Meta's dinov2_vitb14_pretrain.pth: timm's layout plus the pretraining's mask token."""
    source = timm.create_model("vit_base_patch14_dinov2", **TINY_DINO)
    path = tmp_path / "dinov2_vitb14_pretrain.pth"
    torch.save({**source.state_dict(), "mask_token": torch.zeros(1, 32)}, path)

    tower = DinoTower(weights=path, indices=(0, 1, 2, 3), **TINY_DINO)

    for key, value in tower.model.state_dict().items():
        assert torch.equal(value, source.state_dict()[key]), key


def test_weights_of_another_architecture_are_refused_naming_the_file(tmp_path):
    other = timm.create_model("vit_base_patch14_dinov2", embed_dim=32, depth=2, num_heads=2)
    path = tmp_path / "depth2.safetensors"
    save_file(other.state_dict(), path)

    with pytest.raises(ConfigError, match=r"missing keys: 'blocks\.2") as err:
        DinoTower(weights=path, indices=(0, 1, 2, 3), **TINY_DINO)
    assert str(path) in str(err.value)
    with pytest.raises(ConfigError, match="unexpected keys") as err:
        create_clip(tiny=True, weights=path)
    assert str(path) in str(err.value)


def test_a_mis_shaped_key_is_named(tmp_path):
    state = create_clip(tiny=True).state_dict()
    state["token_embedding.weight"] = torch.zeros(10, 32)
    path = tmp_path / "clip.safetensors"
    save_file(state, path)
    with pytest.raises(ConfigError, match=r"mis-shaped keys: 'token_embedding\.weight' \(10, 32\)"):
        create_clip(tiny=True, weights=path)


def test_pickled_objects_and_missing_files_are_refused(tmp_path):
    path = tmp_path / "module.pt"
    torch.save({"model": nn.Linear(2, 2)}, path)  # loading it would need unpickling code
    with pytest.raises(
        ConfigError,
        match=r"it pickles torch\.nn\.modules\.linear\.Linear, which needs code to load\): it must "
        r"be a safetensors file, a plain torch state dict or a TorchScript archive",
    ):
        create_clip(tiny=True, weights=path)
    with pytest.raises(ConfigError, match="does not exist"):
        create_clip(tiny=True, weights=tmp_path / "absent.safetensors")


@offline
@pytest.mark.parametrize(
    ("build", "hint"),
    [
        (lambda: create_clip("RN50", weights="openai"), "huggingface.co/timm/resnet50_clip.openai"),
        (
            lambda: DinoTower(weights="lvd142m", **TINY_DINO),
            "huggingface.co/timm/vit_base_patch14_dinov2.lvd142m",
        ),
        (lambda: DinoTower(weights=True, **TINY_DINO), "model.safetensors"),
    ],
    ids=["clip-openai", "dino-lvd142m", "dino-default"],
)
def test_a_tag_offline_fails_fast_and_says_how_to_use_a_local_file(build, hint):
    start = time.perf_counter()
    with pytest.raises(ConfigError, match="pass its path") as err:
        build()
    assert time.perf_counter() - start < 5
    assert hint in str(err.value)


@pytest.mark.parametrize(
    "build",
    [
        lambda: create_clip("RN50", weights="laion9000"),
        lambda: DinoTower(weights="laion9000", **TINY_DINO),
        lambda: create_clip(tiny=True, weights="openai"),
    ],
    ids=["clip", "dino", "tiny-clip"],
)
def test_unknown_tags_are_refused(build):
    with pytest.raises(ConfigError, match=r"laion9000|tiny CLIP"):
        build()
