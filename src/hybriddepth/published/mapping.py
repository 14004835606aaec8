"""Key maps from a published layout to one of our nets, checked both ways.

A ``KeyMap`` renames source keys by full-match regular expressions and drops only the keys it
names, each with the reason (unused by the published forward). Every other source key must land
exactly once, and every key of the target net must be filled with the right shape: anything else
stops with the keys listed. What was dropped is reported, never silent.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import torch

from hybriddepth.errors import CheckpointError
from hybriddepth.models.weights import listing, shapes, state_mismatch

State = dict[str, torch.Tensor]


@dataclass(frozen=True)
class KeyMap:
    """``renames``: (source pattern, target template) pairs, the first full match wins;
    ``dropped``: (source pattern, why) pairs; ``prepare``: a function of the whole source state
    run first (e.g. stacking per-token tensors into one), documented where it is defined."""

    renames: tuple[tuple[str, str], ...]
    dropped: tuple[tuple[str, str], ...] = ()
    prepare: Callable[[State], State] | None = field(default=None, compare=False)

    def apply(
        self, source: State, expected: Mapping[str, tuple[int, ...]], what: str
    ) -> tuple[State, dict[str, str]]:
        """``source`` in the target's layout, and the dropped keys with why; a key with no
        place, two keys for one place, or a target key unfilled or mis-shaped stops here."""
        source = self.prepare(source) if self.prepare else dict(source)
        out: State = {}
        dropped: dict[str, str] = {}
        unplaced = []
        for key, value in source.items():
            why = next((w for p, w in self.dropped if re.fullmatch(p, key)), None)
            if why is not None:
                dropped[key] = why
                continue
            match = next(((m, t) for p, t in self.renames if (m := re.fullmatch(p, key))), None)
            if match is None:
                unplaced.append(key)
                continue
            target = match[0].expand(match[1])
            if target in out:
                raise CheckpointError(f"{what}: two source keys land on {target!r}")
            out[target] = value
        problems = []
        if unplaced:
            problems.append(f"{len(unplaced)} keys with no place in our net: {listing(unplaced)}")
        mismatch = state_mismatch(expected, shapes(out))
        if mismatch:
            problems.append(mismatch)
        if problems:
            raise CheckpointError(
                f"{what}: not the published layout this format reads: "
                + "; ".join(problems)
                + ". Check --format, and that the files are the published ones, unmodified"
            )
        return out, dropped
