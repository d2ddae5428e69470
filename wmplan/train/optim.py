"""Optimizer config and construction: AdamW, linear warmup + cosine decay, global-norm clipping.

The recipe the tokenizer, world-model and IDM trainers share (the usual ViT/DiT recipe, e.g.
big_vision's `adamw` + `warmup_cosine`):

    lr(s) = lr * (s + 1) / warmup_steps                                  s < warmup_steps
    lr(s) = end + (lr - end) * (1 + cos(pi * t)) / 2,                    s >= warmup_steps
            t = min((s - warmup_steps) / (total_steps - warmup_steps), 1),  end = lr * min_lr_ratio

where `s` is the 0-based index of the update. Warmup starts at `lr / warmup_steps` rather than
0 so that the first update is not wasted. `schedule="constant"` keeps the warmup and then
holds `lr`.

Weight decay (decoupled, AdamW) is applied only to parameters with `ndim >= 2` (kernels,
embedding tables); biases, LayerNorm/RMSNorm scales and other 1-D (or scalar) parameters are
masked off, as in the GPT-2/ViT recipes. `decay_mask` is the mask.

Clipping uses the global norm of the raw gradients, before Adam's scaling. `global_norm`
computes it as one reduction over the leaves concatenated: XLA makes a per-leaf sum of squares
one kernel a leaf (446 of the 3,115 kernels of a CompACT-16 training step, counted for an
H100), which the host launches one by one; `clip_by_global_norm` is optax's with that norm.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, Literal

import jax
import jax.numpy as jnp
import optax

__all__ = [
    "OptimConfig",
    "clip_by_global_norm",
    "decay_mask",
    "global_norm",
    "make_optimizer",
    "make_schedule",
]


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """AdamW + schedule + clipping settings (all plain numbers, so `dataclasses.asdict` is JSON).

    Attributes:
        lr: peak learning rate.
        b1, b2, eps: Adam moments' decay rates and epsilon.
        weight_decay: decoupled weight decay coefficient (multiplied by the current lr, as in
            `optax.adamw`), applied to >= 2-D parameters only.
        warmup_steps: linear warmup length in updates (0: none).
        total_steps: schedule length in updates (the cosine reaches `lr * min_lr_ratio` here).
            This is the schedule's length, not where a given `fit` call stops: an interrupted
            run and its resumption must use the same value to continue exactly.
        grad_clip: global-norm clipping threshold; `None` disables clipping.
        schedule: "cosine" or "constant" (after warmup).
        min_lr_ratio: final lr of the cosine as a fraction of `lr`.
        ema_decay: decay of a parameter EMA kept in the train state; `None` keeps none.
            Not part of the optax transformation; `fit` reads it.
    """

    lr: float = 1e-4
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    weight_decay: float = 0.01
    warmup_steps: int = 0
    total_steps: int = 100_000
    grad_clip: float | None = 1.0
    schedule: Literal["cosine", "constant"] = "cosine"
    min_lr_ratio: float = 0.0
    ema_decay: float | None = None

    def __post_init__(self):
        def check(name: str, ok: bool, expected: str) -> None:
            if not ok:
                raise ValueError(
                    f"OptimConfig.{name}: expected {expected}, got {getattr(self, name)!r}"
                )

        def is_int(x: Any) -> bool:
            return isinstance(x, int) and not isinstance(x, bool)

        check("lr", self.lr > 0 and math.isfinite(self.lr), "a finite number > 0")
        check("b1", 0.0 <= self.b1 < 1.0, "0 <= b1 < 1")
        check("b2", 0.0 <= self.b2 < 1.0, "0 <= b2 < 1")
        check("eps", self.eps >= 0.0, ">= 0")
        check("weight_decay", self.weight_decay >= 0.0, ">= 0")
        check("warmup_steps", is_int(self.warmup_steps) and self.warmup_steps >= 0, "an int >= 0")
        check("total_steps", is_int(self.total_steps) and self.total_steps >= 1, "an int >= 1")
        check(
            "warmup_steps",
            self.warmup_steps <= self.total_steps,
            f"<= total_steps ({self.total_steps})",
        )
        check("grad_clip", self.grad_clip is None or self.grad_clip > 0, "None or > 0")
        check("schedule", self.schedule in ("cosine", "constant"), '"cosine" or "constant"')
        check("min_lr_ratio", 0.0 <= self.min_lr_ratio <= 1.0, "0 <= min_lr_ratio <= 1")
        check(
            "ema_decay",
            self.ema_decay is None or 0.0 <= self.ema_decay < 1.0,
            "None or 0 <= ema_decay < 1",
        )


def make_schedule(cfg: OptimConfig) -> optax.Schedule:
    """The learning rate as a function of the 0-based update index (see the module docstring).

    Args:
        cfg: the optimizer config.

    Returns:
        `schedule(count) -> f32 []`, jittable; `count` is an int (array) [].
    """
    peak = cfg.lr
    end = cfg.lr * cfg.min_lr_ratio
    warmup = cfg.warmup_steps
    decay = max(cfg.total_steps - warmup, 1)

    def schedule(count):
        s = jnp.asarray(count, jnp.float32)
        warm = peak * (s + 1.0) / max(warmup, 1)
        if cfg.schedule == "constant":
            after = jnp.full_like(s, peak)
        else:
            t = jnp.clip((s - warmup) / decay, 0.0, 1.0)
            after = end + (peak - end) * 0.5 * (1.0 + jnp.cos(jnp.pi * t))
        return jnp.where(s < warmup, warm, after)

    return schedule


def global_norm(tree: Any, *, squared: bool = False, fused: bool = True) -> jax.Array:
    """The l2 norm of every leaf of `tree` together, f32 [] (the square with `squared`).

    `fused`: one reduction over the leaves raveled and concatenated in f32, so the compiled
    program has a few kernels for it however many leaves there are (XLA splits a fusion of
    more than ~100 operands) instead of one a leaf; the same value as `optax.tree.norm` up to
    the order of the additions. With leaves sharded over devices (FSDP) the concatenation
    gathers every leaf onto every device, so `fit` passes `fused=False` there: one sum of
    squares a leaf (`optax.tree.norm`). An empty tree has norm 0.
    """
    if not fused:
        total = optax.tree.norm(tree, squared=True).astype(jnp.float32)
    else:
        leaves = [jnp.ravel(x).astype(jnp.float32) for x in jax.tree.leaves(tree)]
        if not leaves:
            return jnp.zeros((), jnp.float32)
        total = jnp.sum(jnp.square(jnp.concatenate(leaves)))
    return total if squared else jnp.sqrt(total)


def clip_by_global_norm(max_norm: float, *, fused: bool = True) -> optax.GradientTransformation:
    """`optax.clip_by_global_norm(max_norm)` with `global_norm(..., fused=fused)`; the same
    (empty) state, so checkpoints do not depend on `fused`.

    Updates whose global norm is below `max_norm` pass unchanged; the others are scaled by
    `max_norm / norm`, as optax does (the norm masked before the division, so the unused
    branch stays finite under differentiation).
    """

    def update_fn(updates, state, params=None):
        del params
        squared = global_norm(updates, squared=True, fused=fused)
        trigger = squared < max_norm**2
        norm = jnp.sqrt(jnp.where(trigger, 1.0, squared))
        clip = lambda t: jax.lax.select(trigger, t, (t / norm.astype(t.dtype)) * max_norm)  # noqa: E731
        return jax.tree.map(clip, updates), state

    return optax.GradientTransformation(optax.init_empty_state, update_fn)


def decay_mask(params: Any) -> Any:
    """Which parameters get weight decay: True for leaves with `ndim >= 2`.

    Args:
        params: a pytree of arrays (or `ShapeDtypeStruct`s).

    Returns:
        A pytree of Python bools with the structure of `params`.
    """
    return jax.tree.map(lambda p: jnp.ndim(p) >= 2, params)


def make_optimizer(
    cfg: OptimConfig, trainable: Callable[[Any], Any] | None = None, *, fused_norm: bool = True
) -> optax.GradientTransformation:
    """AdamW with `make_schedule(cfg)`, decay masked to >= 2-D params, global-norm clipping.

    Args:
        cfg: the optimizer config.
        trainable: params -> pytree of bools; False leaves get zero updates.
        fused_norm: the clipping norm as one reduction (`global_norm`'s `fused`; False for
            parameters sharded over devices). The state is the same either way.

    Returns:
        An optax transformation. Its `update` needs `params` (for weight decay):
        `tx.update(grads, opt_state, params)`.
    """
    if not isinstance(cfg, OptimConfig):
        raise ValueError(f"cfg: expected an OptimConfig, got {type(cfg).__name__}")
    adamw = optax.adamw(
        learning_rate=make_schedule(cfg),
        b1=cfg.b1,
        b2=cfg.b2,
        eps=cfg.eps,
        weight_decay=cfg.weight_decay,
        mask=decay_mask,
    )
    tx = (
        adamw
        if cfg.grad_clip is None
        else optax.chain(clip_by_global_norm(cfg.grad_clip, fused=fused_norm), adamw)
    )
    if trainable is None:
        return tx
    # Frozen leaves get zero updates (optax.masked alone would pass their gradients through).
    labels = lambda params: jax.tree.map(lambda t: "train" if t else "freeze", trainable(params))  # noqa: E731
    return optax.multi_transform({"train": tx, "freeze": optax.set_to_zero()}, labels)
