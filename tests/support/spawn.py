"""What Lightning's DDP launchers would start, caught before they start it.

The DDP runs of the tests fork (``ddp_fork``: the processes inherit the test's interpreter and
start in about a second, where spawned ones import torch, Lightning and the models anew, 15 to
35 s here). What spawning adds is that the trainer, the task and the data module are pickled to
the new interpreters; ``caught_spawn`` pickles what the first launch of a run would send (a
validation before training where the run has held-out data, else the training; the same
trainer, task and data either way) with plain pickle and back. multiprocessing's own pickler
also shares tensors rather than copying them, and refuses a non-leaf tensor that requires a
gradient, which plain pickle copies; the tasks hold none between steps.
"""

from __future__ import annotations

import pickle
from collections.abc import Iterator
from contextlib import contextmanager

import torch
from lightning.pytorch import LightningDataModule


class Spawned(Exception):
    """Raised in place of starting the processes, with what they would have received (through
    pickle and back): the trainer, the method each runs (``fit``'s or ``validate``'s) and its
    task and data module."""

    def __init__(self, payload: tuple):
        super().__init__("ddp_spawn would start its processes here")
        self.trainer, self.function, args, kwargs = payload
        self.task = args[0]
        self.datamodule = next(
            a for a in (*args, *kwargs.values()) if isinstance(a, LightningDataModule)
        )


@contextmanager
def caught_spawn(monkeypatch) -> Iterator[None]:
    """Within it, a ``ddp_spawn`` launch raises ``Spawned`` with its payload pickled and
    unpickled, instead of starting processes."""

    def start_processes(fn, args=(), nprocs=1, join=True, daemon=False, start_method="spawn"):
        assert start_method == "spawn", start_method
        trainer, function, function_args, function_kwargs = args[:4]  # then the result queue
        sent = pickle.dumps((trainer, function, function_args, function_kwargs))
        raise Spawned(pickle.loads(sent))

    with monkeypatch.context() as patch:
        patch.setattr(torch.multiprocessing, "start_processes", start_processes)
        yield


@contextmanager
def no_launch(monkeypatch) -> Iterator[None]:
    """Within it, any DDP launch (spawned, forked or the relaunched command line, which in a
    test would be pytest's) fails the test instead of starting processes."""
    from lightning.pytorch.strategies.launchers.subprocess_script import _SubprocessScriptLauncher

    def launch(*args, **kwargs):
        raise AssertionError("DDP started its processes")

    with monkeypatch.context() as patch:
        patch.setattr(torch.multiprocessing, "start_processes", launch)
        patch.setattr(_SubprocessScriptLauncher, "launch", launch)
        yield
