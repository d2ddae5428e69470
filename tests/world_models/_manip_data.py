"""Inputs shared by the manipulation world-model tests (test_manip.py, test_manip_factorized.py),
sized from the model under test."""

import jax
import jax.numpy as jnp

from wmplan.world_models.manip import ManipWorldModel


def random_inputs(wm: ManipWorldModel, batch: int, key: jax.Array):
    """(context i32 [B, tau, N], actions f32 [B, H, A], partly masked future i32 [B, H, N])."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    tau, h, n, v = wm.context, wm.horizon, wm.num_tokens, wm.vocab_size
    context = jax.random.randint(k1, (batch, tau, n), 0, v)
    actions = jax.random.normal(k2, (batch, h, wm.action_dim))
    future = jax.random.randint(k3, (batch, h, n), 0, v)
    future = jnp.where(jax.random.bernoulli(k4, 0.5, future.shape), wm.mask_id, future)
    return context, actions, future


def shift_batch(wm: ManipWorldModel, key: jax.Array, batch: int) -> dict[str, jax.Array]:
    """Frames z_{k+1} = (z_k + o_k) mod V with o_k in {0, 1, 2, 3}; action a_k = (cos, sin) of
    o_k pi / 2 (the model's action_dim must be 2). The first frame is uniform; the second
    context frame is shifted by a random o."""
    tau, h, n, v = wm.context, wm.horizon, wm.num_tokens, wm.vocab_size
    k_first, k_offset = jax.random.split(key)
    first = jax.random.randint(k_first, (batch, n), 0, v)
    offsets = jax.random.randint(k_offset, (batch, tau - 1 + h), 0, 4)
    shift = jnp.concatenate([jnp.zeros((batch, 1), jnp.int32), jnp.cumsum(offsets, 1)], 1)
    frames = (first[:, None] + shift[:, :, None]) % v  # [B, tau + H, N]
    angle = offsets[:, tau - 1 :] * (jnp.pi / 2)  # the H offsets the actions drive
    actions = jnp.stack([jnp.cos(angle), jnp.sin(angle)], -1)  # [B, H, 2]
    return {"context": frames[:, :tau], "actions": actions, "future": frames[:, tau:]}
