"""Comparing a weights file with the model it is meant for, before loading it."""

from __future__ import annotations

from collections.abc import Collection, Mapping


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
        problems.append(f"{len(missing)} missing keys, first {missing[0]!r}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected keys, first {unexpected[0]!r}")
    if misshaped:
        k = misshaped[0]
        problems.append(
            f"{len(misshaped)} mis-shaped keys, first {k!r}: {tuple(found[k])} in the file, "
            f"{tuple(expected[k])} in the model"
        )
    return "; ".join(problems) or None


def shapes(state: Mapping) -> dict[str, tuple[int, ...]]:
    """Key -> shape of a state dict's tensors."""
    return {k: tuple(v.shape) for k, v in state.items() if hasattr(v, "shape")}
