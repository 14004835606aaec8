"""The random state training keeps: what validation draws is put back (``RandomState``)."""

import random

import torch

from hybriddepth.train.faults import RandomState


def _draws() -> tuple[list[float], float]:
    return torch.rand(3).tolist(), random.random()


def test_a_checkpoint_written_during_a_validation_holds_the_state_it_started_from():
    """An interrupt in a validation checkpoints the state training goes on from, whatever the
    validation drew; after it, the generators are back there and checkpoints hold the current
    state again."""
    keeper, outside = RandomState(), RandomState().state_dict()  # the worker's, put back after
    try:
        torch.default_generator.manual_seed(5)  # the CPU's alone: no lazy CUDA seed left behind
        random.seed(5)
        keeper.on_validation_start(None, None)
        expected = _draws()
        torch.rand(7), random.random()  # what the validation draws
        saved = keeper.state_dict()
        keeper.on_validation_end(None, None)
        assert _draws() == expected
        keeper.load_state_dict(saved)  # as on resume
        assert _draws() == expected
        now = RandomState().state_dict()
        later = keeper.state_dict()  # training's current state, not the validation's start
        assert torch.equal(later["torch"], now["torch"]) and later["python"] == now["python"]
        keeper.on_validation_end(None, None)  # an end without a start changes nothing
        assert torch.equal(RandomState().state_dict()["torch"], now["torch"])
    finally:
        keeper.load_state_dict(outside)
