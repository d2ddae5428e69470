"""Action scaling of the world models: each action channel divided by a fixed positive scale
before its embedding, so that the network sees about [-1, 1] whatever the task's units
(push moves <= 0.05 m a step, nav <= 0.3 m and 0.6 rad).

Adam moves each weight by about the learning rate whatever its gradient's size, so a first
layer fed inputs of size 0.05 changes its output ~20x more slowly than one fed inputs of
size 1: unscaled, a world model learns to use its actions later and less
(docs/world_models.md, "Longer training and action scaling"). `train_world_model` sets the
scale from the dataset's action bounds (`from_bounds`); it is saved with the run, so
inference uses the same one.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from typing import Any


def check_action_scale(owner: str, scale: Any, action_dim: int) -> tuple[float, ...] | None:
    """`scale` as a tuple of `action_dim` positive finite floats, or None; else a ValueError
    naming `owner`.action_scale."""
    if scale is None:
        return None
    values = tuple(scale) if isinstance(scale, list | tuple) else None
    ok = (
        values is not None
        and len(values) == action_dim
        and all(
            isinstance(v, numbers.Real) and not isinstance(v, bool) and 0 < v < math.inf
            for v in values
        )
    )
    if not ok:
        raise ValueError(
            f"{owner}.action_scale must be None or {action_dim} positive finite floats (one "
            f"per action channel); got {scale!r}"
        )
    return tuple(float(v) for v in values)


def from_bounds(low: Sequence[float], high: Sequence[float]) -> tuple[float, ...] | None:
    """max(|low_i|, |high_i|) per channel: the scale that maps the action box into [-1, 1].

    None when a channel's bound is zero or not finite (nothing sensible to divide by), so
    the model then sees raw actions."""
    if len(low) != len(high):
        raise ValueError(f"action bounds of different lengths: {len(low)} and {len(high)}")
    scale = tuple(max(abs(float(lo)), abs(float(hi))) for lo, hi in zip(low, high, strict=True))
    return scale if all(0 < s < math.inf for s in scale) else None
