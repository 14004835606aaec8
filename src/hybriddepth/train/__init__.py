"""Self-supervised training on Lightning: the task (networks + losses), the data module, the run."""

from hybriddepth.train.data import KittiDataModule
from hybriddepth.train.run import train
from hybriddepth.train.task import SelfSupervisedDepthTask

__all__ = ["KittiDataModule", "SelfSupervisedDepthTask", "train"]
