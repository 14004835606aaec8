"""Hybrid-depth stage 2: contract, gradient flow and freezing, the g cache, the paper/authors switches."""

import pytest
import torch
import torch.nn.functional as F

from hybriddepth.errors import ConfigError
from hybriddepth.models import create_depth_net
from hybriddepth.models.hybrid import (
    DECODER_FEATURES,
    INITIAL_DISPARITY,
    DepthPrompts,
    DPTDecoder,
    FusionBlock,
)


def _images(b=2, h=64, w=96):
    return torch.rand(b, 3, h, w, generator=torch.Generator().manual_seed(0))


def test_tiny_hybrid_contract_and_gradients():
    net = create_depth_net("hybrid_tiny").train()
    out = net(_images())
    assert sorted(out) == [0, 1, 2, 3]
    for s, disp in out.items():
        assert disp.shape == (2, 1, 64 // 2**s, 96 // 2**s)
        assert torch.isfinite(disp).all() and ((disp > 0) & (disp < 1)).all()
    sum(d.mean() for d in out.values()).backward()
    trainable = {n: p for n, p in net.named_parameters() if p.requires_grad}
    no_grad = [
        n for n, p in trainable.items() if p.grad is None or not torch.isfinite(p.grad).all()
    ]
    assert not no_grad, no_grad
    assert "prompts.tokens" in trainable
    frozen = [n for n, p in net.named_parameters() if not p.requires_grad]
    assert frozen and all(n.startswith("prompts.text.") for n in frozen)


def test_training_step_leaves_the_text_encoder_bit_identical():
    net = create_depth_net("hybrid_tiny").train()
    text_before = {k: v.clone() for k, v in net.prompts.text.state_dict().items()}
    tokens_before = net.prompts.tokens.detach().clone()
    optimizer = torch.optim.AdamW(net.parameters(), lr=1e-2, weight_decay=0.01)
    loss = sum(d.mean() for d in net(_images()).values())
    loss.backward()
    optimizer.step()
    for key, value in net.prompts.text.state_dict().items():
        assert torch.equal(value, text_before[key]), key
    assert not torch.equal(net.prompts.tokens, tokens_before)
    assert not net.prompts.text.training  # frozen parts stay in eval mode


def test_prompt_cache_is_reused_and_invalidated_when_tokens_change(monkeypatch):
    net = create_depth_net("hybrid_tiny").eval()
    calls = []
    original = net.prompts.text.encode_with_tokens
    monkeypatch.setattr(
        net.prompts.text, "encode_with_tokens", lambda *a: calls.append(1) or original(*a)
    )
    x = _images(1)
    with torch.no_grad():
        first = net(x)
        g_first = net.prompts()
        second = net(x)
        assert len(calls) == 1
        torch.testing.assert_close(first[0], second[0], rtol=0, atol=0)
        # in place, as an optimiser step or load_state_dict changes them
        net.prompts.tokens.add_(torch.randn_like(net.prompts.tokens))
        g_changed = net.prompts()
        net(x)
    assert len(calls) == 2
    assert not torch.allclose(g_first, g_changed)


def test_cached_and_uncached_inference_agree():
    net = create_depth_net("hybrid_tiny").eval()
    x = _images(1)
    with torch.no_grad():
        cached = net(x)[0]
    uncached = net(x)[0]  # autograd on: a fresh g
    torch.testing.assert_close(cached, uncached.detach())


@pytest.mark.parametrize(
    "options",
    [
        {"align": "concat"},
        {"fusion": "authors"},
        {"clip_resize": "nearest"},
        {"clip_normalisation": "none", "dino_normalisation": "none"},
        {"text_trainable": "authors"},
        {"use_clip": False},
        {"use_dino": False},
        {"num_tokens": 8},
    ],
)
def test_switches_build_and_run(options):
    net = create_depth_net("hybrid_tiny", **options)
    out = net(_images(1))
    assert out[0].shape == (1, 1, 64, 96)
    if options.get("text_trainable") == "authors":
        names = {
            n
            for n, p in net.named_parameters()
            if p.requires_grad and n.startswith("prompts.text.")
        }
        assert any("token_embedding" in n for n in names) and any("ln_final" in n for n in names)


def test_align_none_feeds_the_fused_features_and_leaves_the_prompts_out(monkeypatch):
    """ "w/o fi-gc": the decoder reads the encoder's features as they are; the tokens neither
    train nor run (no unused parameter waits for a gradient under DDP)."""
    net = create_depth_net("hybrid_tiny", align="none").train()
    x = _images(1)
    levels = net.encoder(x)
    seen = []
    forward = net.decoder.forward
    monkeypatch.setattr(
        net.decoder, "forward", lambda lv, size: seen.append(lv) or forward(lv, size)
    )
    monkeypatch.setattr(net.prompts, "forward", lambda: pytest.fail("the prompts ran"))
    out = net(x)
    for got, expected in zip(seen[0], levels, strict=True):
        torch.testing.assert_close(got, expected)
    assert not net.prompts.tokens.requires_grad
    sum(d.mean() for d in out.values()).backward()
    trainable = [n for n, p in net.named_parameters() if p.requires_grad]
    assert all(p.grad is not None for n, p in net.named_parameters() if n in trainable)


def test_bad_switches_and_sizes_are_refused():
    with pytest.raises(ConfigError, match="align='sideways'"):
        create_depth_net("hybrid_tiny", align="sideways")
    with pytest.raises(ConfigError, match="at least one tower"):
        create_depth_net("hybrid_tiny", use_clip=False, use_dino=False)
    with pytest.raises(ConfigError, match="multiples of 32"):
        create_depth_net("hybrid_tiny")(torch.rand(1, 3, 50, 96))
    net = create_depth_net("hybrid_tiny")
    with pytest.raises(ConfigError, match="num_tokens=1"):
        DepthPrompts(net.prompts.text, num_tokens=1)


@pytest.mark.parametrize("size", [(24, 80), (13, 45)], ids=["upsampling", "downsampling"])
def test_the_fusion_s_1x1_before_its_resize_is_the_1x1_after_it(size):
    """The reordering the decoder relies on, against the order written out: resize, then 1x1."""
    torch.manual_seed(0)
    block = FusionBlock(8)
    path, skip = torch.randn(2, 8, 12, 40), torch.randn(2, 8, 12, 40)
    with torch.no_grad():
        fused = block.refine(path + block.skip(skip))
        resized = F.interpolate(fused, size=size, mode="bilinear", align_corners=False)
        expected = F.conv2d(resized, block.out.weight, block.out.bias)
        found = block(path, skip, size)
    torch.testing.assert_close(found, expected, atol=1e-5, rtol=0)


def test_the_decoder_at_scale_0_alone_is_its_scale_0_of_all():
    torch.manual_seed(0)
    decoder = DPTDecoder([12] * 4, features=16)
    levels = [torch.randn(1, 12, 5, 7) for _ in range(4)]
    with torch.no_grad():
        every, alone = decoder(levels, (64, 96)), decoder(levels, (64, 96), (0,))
    assert sorted(every) == [0, 1, 2, 3] and sorted(alone) == [0]
    assert {s: tuple(d.shape[-2:]) for s, d in every.items()} == {
        0: (64, 96), 1: (32, 48), 2: (16, 24), 3: (8, 12)
    }  # fmt: skip
    torch.testing.assert_close(alone[0], every[0], atol=0, rtol=0)


def test_an_untrained_net_starts_near_the_initial_disparity_at_every_scale():
    # A zero last bias would start every pixel at 0.5 (0.2 m), where stereo training from random
    # weights can stay (see INITIAL_DISPARITY).
    torch.manual_seed(0)
    with torch.no_grad():
        out = create_depth_net("hybrid_tiny").train()(_images())
    for s, disp in out.items():
        median = disp.median().item()
        assert INITIAL_DISPARITY / 2 < median < 2 * INITIAL_DISPARITY, (s, median)


def test_the_decoder_width_follows_the_decoder_unless_given():
    assert (
        create_depth_net("hybrid_tiny", decoder_features=24).decoder.heads[0].reduce.in_channels
        == 24
    )
    with pytest.raises(ConfigError, match=r"decoder_features=0: give an integer of 2 or more"):
        create_depth_net("hybrid_tiny", decoder_features=0)


@pytest.mark.slow
def test_full_size_hybrid_forward_at_640x192():
    net = create_depth_net("hybrid_rn50_vitb14").eval()
    with torch.no_grad():
        out = net(torch.rand(1, 3, 192, 640))
    assert {s: tuple(d.shape) for s, d in out.items()} == {
        0: (1, 1, 192, 640),
        1: (1, 1, 96, 320),
        2: (1, 1, 48, 160),
        3: (1, 1, 24, 80),
    }
    assert net.prompts.tokens.shape == (256, 512) and net.prompts().shape == (256, 1024)
    assert net.decoder.heads[0].reduce.in_channels == DECODER_FEATURES["hybrid"] == 128
