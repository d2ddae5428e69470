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

Clipping uses the global norm of the raw gradients, before Adam's scaling.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, Literal

import jax
import jax.numpy as jnp
import optax

__all__ = ["OptimConfig", "decay_mask", "make_optimizer", "make_schedule"]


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


def decay_mask(params: Any) -> Any:
    """Which parameters get weight decay: True for leaves with `ndim >= 2`.

    Args:
        params: a pytree of arrays (or `ShapeDtypeStruct`s).

    Returns:
        A pytree of Python bools with the structure of `params`.
    """
    return jax.tree.map(lambda p: jnp.ndim(p) >= 2, params)


def make_optimizer(
    cfg: OptimConfig, trainable: Callable[[Any], Any] | None = None
) -> optax.GradientTransformation:
    """AdamW with `make_schedule(cfg)`, decay masked to >= 2-D params, global-norm clipping.

    Args:
        cfg: the optimizer config.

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
        else optax.chain(optax.clip_by_global_norm(cfg.grad_clip), adamw)
    )
    if trainable is None:
        return tx
    # Frozen leaves get zero updates (optax.masked alone would pass their gradients through).
    labels = lambda params: jax.tree.map(lambda t: "train" if t else "freeze", trainable(params))  # noqa: E731
    return optax.multi_transform({"train": tx, "freeze": optax.set_to_zero()}, labels)
