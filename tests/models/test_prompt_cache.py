"""The depth prompts' g across optimiser steps that leave the tokens untouched.

No autograd graph may outlive a backward: a training forward computes g afresh, and only a
forward without autograd (validation, inference) may reuse a cached g, which must still be that
of the current tokens and text tower whatever changed them.
"""

import copy

import pytest
import torch

from hybriddepth.models import create_depth_net


def _images(b=2, h=64, w=96, seed=0):
    return torch.rand(b, 3, h, w, generator=torch.Generator().manual_seed(seed))


def _loss(net, images):
    return sum(d.mean() for d in net(images).values())


def _fresh_g(net):
    """g computed from the current tokens, bypassing any cache."""
    prompts = net.prompts
    with torch.no_grad():
        g = prompts.text.encode_with_tokens(prompts.token_ids, prompts.placeholder, prompts.tokens)
    return torch.nn.functional.normalize(g, dim=-1)


def test_a_skipped_step_is_followed_by_a_normal_one():
    """A step dropped before the optimiser (NonFiniteGuard, a GradScaler overflow) leaves the
    tokens as they were; the next training forward must not reuse the freed graph."""
    net = create_depth_net("hybrid_tiny").train()
    optimizer = torch.optim.AdamW(net.parameters(), lr=1e-3)
    _loss(net, _images(seed=1)).backward()
    optimizer.zero_grad(set_to_none=True)  # the step is skipped: no optimizer.step()
    _loss(net, _images(seed=2)).backward()  # raised "backward through the graph a second time"
    optimizer.step()
    assert net.prompts.tokens.grad is not None


def test_a_grad_scaler_skip_on_an_inf_gradient_then_a_normal_step():
    net = create_depth_net("hybrid_tiny").train()
    optimizer = torch.optim.AdamW(net.parameters(), lr=1e-3)
    scaler = torch.amp.GradScaler("cpu", init_scale=2.0**4)
    tokens = net.prompts.tokens.detach().clone()
    scaler.scale(_loss(net, _images(seed=1))).backward()
    net.prompts.tokens.grad[0, 0] = float("inf")  # an overflow, as under 16-mixed
    scaler.step(optimizer)  # skipped
    scaler.update()
    assert torch.equal(net.prompts.tokens, tokens) and scaler.get_scale() == 2.0**3
    optimizer.zero_grad()
    scaler.scale(_loss(net, _images(seed=2))).backward()
    scaler.step(optimizer)
    scaler.update()
    assert not torch.equal(net.prompts.tokens, tokens)


def test_fused_adamw_steps_and_validation_sees_the_updated_tokens():
    """Fused AdamW updates the tokens without moving their version counter: the g used after
    its steps must still be that of the new tokens."""
    net = create_depth_net("hybrid_tiny").train()
    optimizer = torch.optim.AdamW(net.parameters(), lr=1e-2, fused=True)
    x = _images(1)
    for seed in (1, 2):
        optimizer.zero_grad()
        _loss(net, _images(seed=seed)).backward()
        optimizer.step()
        net.eval()
        with torch.no_grad():
            torch.testing.assert_close(net.prompts(), _fresh_g(net), rtol=0, atol=0)
            net(x)
        net.train()


def test_an_update_that_moves_no_version_counter_reaches_validation():
    """As fused optimisers on CUDA write the tokens: through ``.data``, which shares no version
    counter with the parameter."""
    net = create_depth_net("hybrid_tiny").train()
    _loss(net, _images(seed=1)).backward()
    with torch.no_grad():
        net.prompts.tokens.data.add_(net.prompts.tokens.grad, alpha=-10.0)
    net.eval()
    with torch.no_grad():
        torch.testing.assert_close(net.prompts(), _fresh_g(net), rtol=0, atol=0)
    net.train()
    _loss(net, _images(seed=2)).backward()


def test_deepcopy_after_a_training_forward():
    """EMA and SWA callbacks copy the net between steps."""
    net = create_depth_net("hybrid_tiny").train()
    _loss(net, _images()).backward()
    twin = copy.deepcopy(net)
    _loss(twin, _images(seed=3)).backward()
    assert twin.prompts.tokens.grad is not None


def test_validation_in_the_middle_of_an_epoch_uses_the_current_tokens():
    net = create_depth_net("hybrid_tiny").train()
    optimizer = torch.optim.AdamW(net.parameters(), lr=1e-2)
    x = _images(1)
    seen = []
    for seed in (1, 2, 3):
        optimizer.zero_grad()
        _loss(net, _images(seed=seed)).backward()
        optimizer.step()
        net.eval()  # a validation pass mid-epoch, as Lightning's val_check_interval runs one
        with torch.no_grad():
            g = net.prompts()
            torch.testing.assert_close(g, _fresh_g(net), rtol=0, atol=0)
            seen.append(g.clone())
            net(x)
        net.train()
    assert not torch.equal(seen[0], seen[1]) and not torch.equal(seen[1], seen[2])


def test_text_tower_changes_reach_the_cached_g():
    """With the authors' trainable text parts, an in-place change of the text tower (an
    optimiser step, a load) must invalidate the cache too."""
    net = create_depth_net("hybrid_tiny", text_trainable="authors").eval()
    with torch.no_grad():
        before = net.prompts().clone()
        net.prompts.text.ln_final.bias.add_(torch.randn_like(net.prompts.text.ln_final.bias))
        after = net.prompts()
    torch.testing.assert_close(after, _fresh_g(net), rtol=0, atol=0)
    assert not torch.allclose(before, after)


def test_load_state_dict_reaches_the_cached_g():
    net = create_depth_net("hybrid_tiny").eval()
    other = create_depth_net("hybrid_tiny").eval()
    with torch.no_grad():
        other.prompts.tokens.normal_()
        net.prompts()  # cache the old g
        net.load_state_dict(other.state_dict())
        torch.testing.assert_close(net.prompts(), _fresh_g(other), rtol=0, atol=0)


def test_no_graph_is_cached_by_a_training_forward():
    net = create_depth_net("hybrid_tiny").train()
    net(_images())
    cached = net.prompts._cache
    assert cached is None or cached.grad_fn is None


@pytest.mark.parametrize("dtype", [torch.bfloat16])
def test_a_g_cached_under_autocast_is_not_reused_outside_it(dtype):
    net = create_depth_net("hybrid_tiny").eval()
    with torch.no_grad():
        with torch.autocast("cpu", dtype=dtype):
            net.prompts()
        assert net.prompts().dtype == torch.float32


def test_computed_once_shares_one_g_within_and_none_after():
    """A step that runs the net on several images (Mono-ViFI's) shares one g within the block;
    leaving it, even by an exception, drops that g, so the next step's forward computes its own
    from the updated tokens and frees nothing twice."""
    net = create_depth_net("hybrid_tiny").train()
    prompts = net.prompts
    optimizer = torch.optim.AdamW(net.parameters(), lr=1e-2)
    with prompts.computed_once():
        g = prompts()
        with prompts.computed_once():  # nested: the outer block's g
            assert prompts() is g
        assert prompts() is g and g.requires_grad
        loss = _loss(net, _images(seed=1)) + _loss(net, _images(seed=2))
    loss.backward()
    optimizer.step()
    after = prompts()
    assert after is not g
    with prompts.computed_once():  # the next step's block: its own g
        assert prompts() is not g
    torch.testing.assert_close(after.detach(), _fresh_g(net), atol=1e-6, rtol=0)
    assert not torch.allclose(after.detach(), g.detach(), atol=1e-6)
    with pytest.raises(RuntimeError, match="stop"), prompts.computed_once():
        inside = prompts()
        raise RuntimeError("stop")
    with prompts.computed_once():
        assert prompts() is not inside
    _loss(net, _images(seed=3)).backward()  # a graph of its own, not the block's freed one


def test_computed_once_keeps_one_g_per_autograd_and_autocast_mode():
    """A first call without autograd (or under autocast) must not hand its g to a later call
    that trains: the tokens would silently get no gradient."""
    net = create_depth_net("hybrid_tiny").train()
    prompts = net.prompts
    with prompts.computed_once():
        with torch.no_grad():
            frozen = prompts()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = prompts()
        g = prompts()
        assert not frozen.requires_grad and g.requires_grad and g is not frozen
        assert low.dtype == torch.bfloat16 and g.dtype == torch.float32
        assert prompts() is g and torch.no_grad()(prompts)() is frozen
    g.sum().backward()
    assert prompts.tokens.grad is not None and prompts.tokens.grad.abs().sum() > 0
