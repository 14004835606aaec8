"""The learning-rate schedules' warm-up, against mmcv's "linear" warm-up computed by hand."""

from __future__ import annotations

import pytest
import torch

from hybriddepth.config import OptimConfig
from hybriddepth.train.task import build_optimizers


def test_the_warm_up_ramps_each_step_and_the_step_schedule_still_decays_each_epoch():
    """As Lightning steps them: the warm-up after each optimiser step, StepLR at each epoch's
    end. mmcv: ``lr = regular * (1 - (1 - t / W) * (1 - ratio))`` for step ``t < W``."""
    weight = torch.nn.Parameter(torch.zeros(1))
    optim = OptimConfig(
        optimizer="adamw", lr=1e-3, lr_step_epochs=2, lr_gamma=0.5, warmup_steps=4, warmup_ratio=0.1
    )
    optimizers, schedules = build_optimizers([weight], optim)
    (optimizer,) = optimizers
    assert [s["interval"] for s in schedules] == ["epoch", "step"]
    per_epoch, step = 3, 0
    for epoch in range(5):
        for _ in range(per_epoch):
            regular = 1e-3 * 0.5 ** (epoch // 2)
            ramp = 1 - (1 - step / 4) * (1 - 0.1) if step < 4 else 1.0
            assert optimizer.param_groups[0]["lr"] == pytest.approx(regular * ramp, rel=1e-9), step
            optimizer.step()
            schedules[1]["scheduler"].step()
            step += 1
        schedules[0]["scheduler"].step()


def test_without_a_warm_up_the_schedule_is_one_dict_as_before():
    built = build_optimizers([torch.nn.Parameter(torch.zeros(1))], OptimConfig(lr=1e-3))
    assert built["lr_scheduler"]["interval"] == "epoch"
    assert built["optimizer"].param_groups[0]["lr"] == 1e-3
