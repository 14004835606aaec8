"""Weights files of published towers and trunks: reading them without unpickling, and comparing
them with the model they are meant for before loading them."""

from __future__ import annotations

import os
from collections.abc import Collection, Mapping
from pathlib import Path

import safetensors.torch
import torch
from torch import nn

from hybriddepth.errors import ConfigError


def state_mismatch(
    expected: Mapping[str, tuple[int, ...]],
    found: Mapping[str, tuple[int, ...]],
    allow_unexpected: bool = False,
    any_shape: Collection[str] = (),
) -> str | None:
    """Why tensors of shapes ``found`` would not fill a model of shapes ``expected`` (key ->
    shape), or None when they fit. ``any_shape`` keys may differ in shape (e.g. a first
    convolution a loader adapts); ``allow_unexpected`` tolerates extra keys (e.g. a classifier)."""
    missing = [k for k in expected if k not in found]
    unexpected = [] if allow_unexpected else [k for k in found if k not in expected]
    misshaped = [
        k
        for k in expected
        if k in found and k not in any_shape and tuple(found[k]) != tuple(expected[k])
    ]
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing keys: {_listing(missing)}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected keys: {_listing(unexpected)}")
    if misshaped:
        shown = [
            f"{k!r} {tuple(found[k])} in the file, {tuple(expected[k])} in the model"
            for k in misshaped[:MAX_LISTED]
        ]
        problems.append(f"{len(misshaped)} mis-shaped keys: {_listing(misshaped, shown)}")
    return "; ".join(problems) or None


MAX_LISTED = 5  # keys named per kind of problem


def _listing(keys: list[str], shown: list[str] | None = None) -> str:
    shown = shown or [repr(k) for k in keys[:MAX_LISTED]]
    more = f" (and {len(keys) - len(shown)} more)" if len(keys) > len(shown) else ""
    return ", ".join(shown) + more


def shapes(state: Mapping) -> dict[str, tuple[int, ...]]:
    """Key -> shape of a state dict's tensors."""
    return {k: tuple(v.shape) for k, v in state.items() if hasattr(v, "shape")}


WeightsPath = str | os.PathLike[str]

_WEIGHTS_SUFFIXES = (".safetensors", ".pt", ".pth", ".bin")


def is_weights_path(weights: WeightsPath) -> bool:
    """Whether a weights value names a file rather than a library tag."""
    if isinstance(weights, os.PathLike):
        return True
    return weights.endswith(_WEIGHTS_SUFFIXES) or "/" in weights or os.sep in weights


def read_state_dict(path: Path, hint: str) -> dict[str, torch.Tensor]:
    """A flat {name: tensor} dict from a safetensors file or a plain torch state dict."""
    if not path.is_file():
        raise ConfigError(f"weights file {path} does not exist; {hint}")
    try:
        if path.suffix == ".safetensors":
            state = safetensors.torch.load_file(str(path))
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # each format fails in its own way on a corrupt or foreign file
        raise ConfigError(
            f"cannot read weights file {path} ({type(err).__name__}): it must be a safetensors "
            f"file or a plain torch state dict (pickled objects and TorchScript archives are "
            f"refused, never unpickled); {hint}"
        ) from err
    if not isinstance(state, Mapping) or not all(
        isinstance(value, torch.Tensor) for value in state.values()
    ):
        raise ConfigError(f"weights file {path} does not hold a flat state dict of tensors; {hint}")
    return dict(state)


def load_weights_file(model: nn.Module, path: Path, hint: str) -> None:
    """Strict load of a weights file, refused with the first key that does not fit."""
    state = read_state_dict(path, hint)
    problem = state_mismatch(shapes(model.state_dict()), shapes(state))
    if problem:
        raise ConfigError(
            f"weights file {path} does not fit {type(model).__name__} ({problem}): "
            f"it holds another architecture; {hint}"
        )
    model.load_state_dict(state, strict=True)


# What a tower subtracts from and divides its [0, 1] input by: CLIP's own statistics (its
