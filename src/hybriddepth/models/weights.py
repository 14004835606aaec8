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
