"""The train state: one pytree of arrays that a train step maps to the next one.

`TrainState` holds only arrays (and `None` for a disabled EMA), never the optimizer. The
optax `GradientTransformation` is passed into `apply_gradients`/`train_step` instead of being
stored as a static field, for three reasons:

* orbax saves and restores the state as a plain pytree: a checkpoint restores into
  `jax.eval_shape(...)` of the same construction with nothing to re-attach afterwards;
* the treedef does not carry a Python closure, so two states built by two calls of
  `make_optimizer` (e.g. before and after a restart) have equal treedefs and hit the same jit
  cache / AOT executable;
* sharding specs (a later issue) map over the state leaf for leaf.

The optimizer is rebuilt from its config (`wmplan.train.optim.OptimConfig`), so the config is
the thing to save beside the checkpoint, and it is (see `wmplan.train.checkpoint`).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

__all__ = ["TrainState"]


@struct.dataclass
class TrainState:
    """Parameters, optimizer state and randomness of one training run.

    Attributes:
        step: i32 [] number of updates applied so far; update `s` (0-based) turns a state
            with `step == s` into one with `step == s + 1`.
        params: the model parameters (any pytree of arrays).
        opt_state: the optax state of the transformation that built it.
        rng: a typed PRNG key [] (`jax.random.key`). It never changes: the key of update `s`
            is `jax.random.fold_in(rng, s)`, so randomness depends on the step only and a
            resumed run draws the same dropout/masking keys as an uninterrupted one.
        ema_params: an exponential moving average of `params` (same tree), or `None` when
            disabled.
    """

    step: jax.Array  # i32 []
    params: Any
    opt_state: optax.OptState
    rng: jax.Array  # key<fry> []
    ema_params: Any = None

    @classmethod
    def create(
        cls,
        params: Any,
        tx: optax.GradientTransformation,
        rng: jax.Array,
        ema: bool = False,
    ) -> TrainState:
        """Builds the step-0 state.

        Args:
            params: the initial parameters.
            tx: the optimizer; only `tx.init(params)` is stored.
            rng: a PRNG key; a typed key (`jax.random.key`) or a legacy uint32 [2] key
                (`jax.random.PRNGKey`), which is wrapped into a typed key.
            ema: keep `ema_params`, initialised to a copy of `params`.

        Returns:
            The state with `step == 0`.
        """
        rng = jnp.asarray(rng) if not isinstance(rng, jax.Array) else rng
        if not jnp.issubdtype(rng.dtype, jax.dtypes.prng_key):
            if rng.shape != (2,) or rng.dtype != jnp.uint32:
                raise ValueError(
                    f"rng: expected a typed PRNG key or a uint32 [2] key, got "
                    f"{rng.dtype} {rng.shape}"
                )
            rng = jax.random.wrap_key_data(rng)
        if rng.shape != ():
            raise ValueError(f"rng: expected a single key (shape ()), got shape {rng.shape}")
        ema_params = jax.tree.map(jnp.array, params) if ema else None
        return cls(
            step=jnp.zeros((), jnp.int32),
            params=params,
            opt_state=tx.init(params),
            rng=rng,
            ema_params=ema_params,
        )

    def step_key(self) -> jax.Array:
        """The PRNG key of the update this state is about to take: `fold_in(rng, step)`."""
        return jax.random.fold_in(self.rng, self.step)

    def apply_gradients(
        self,
        grads: Any,
        tx: optax.GradientTransformation,
        *,
        ema_decay: float | jax.Array = 0.999,
    ) -> TrainState:
        """Applies one optimizer update.

        Args:
            grads: gradients, same tree as `params`.
            tx: the transformation that built `opt_state` (AdamW from `make_optimizer`, which
                needs `params` for weight decay; they are passed).
            ema_decay: decay of the parameter EMA, `ema <- d * ema + (1 - d) * new_params`;
                traced, so changing it does not recompile. Ignored when `ema_params is None`.

        Returns:
            The state with `step + 1`, new `params`, `opt_state` and (if kept) `ema_params`.
        """
        updates, opt_state = tx.update(grads, self.opt_state, self.params)
        params = optax.apply_updates(self.params, updates)
        ema_params = self.ema_params
        if ema_params is not None:
            d = jnp.asarray(ema_decay, jnp.float32)
            ema_params = jax.tree.map(
                lambda e, p: (d * e + (1.0 - d) * p).astype(e.dtype), ema_params, params
            )
        return self.replace(
            step=self.step + 1,
            params=params,
            opt_state=opt_state,
            ema_params=ema_params,
        )
