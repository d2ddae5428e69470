"""The Flax network of the manipulation world model: `BlockCausalTransformer` and the layout
of its interleaved sequence [context, a, M(z), a, M(z), ...]: `sequence_length`, the causal
level of each position (`_levels`), `block_causal_mask` and the frame / token / type ids
(`_position_ids`, token types `CONTEXT`, `ACTION`, `FUTURE`).

The architecture is described in wmplan/world_models/manip.py's docstring; `ManipWorldModel`
there wraps this network and re-exports these names.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from wmplan.nn.layers import AdaLNModulation, TransformerBlock, modulate
from wmplan.nn.token_embed import token_embedding

_init = nn.initializers.normal(stddev=0.02)

# Token types of the interleaved sequence (rows of the type embedding).
CONTEXT, ACTION, FUTURE = 0, 1, 2


# -- sequence layout ---------------------------------------------------------------------------


def sequence_length(context: int, horizon: int, num_tokens: int) -> int:
    """L = tau N + H (N + 1): context frames, then one action token + N tokens per frame."""
    return context * num_tokens + horizon * (num_tokens + 1)


def _levels(context: int, horizon: int, num_tokens: int) -> np.ndarray:
    """Causal level of each position, int [L]: context 0, action a_{t+i-1} 2i - 1, frame
    t+i 2i (i = 1..H). A query may attend to a key iff level(key) <= level(query)."""
    frame = np.repeat(2 * np.arange(1, horizon + 1), num_tokens + 1)  # [H (N + 1)]
    frame[:: num_tokens + 1] -= 1  # the action token leading each frame block
    return np.concatenate([np.zeros(context * num_tokens, np.int64), frame])


def block_causal_mask(context: int, horizon: int, num_tokens: int) -> np.ndarray:
    """Block-causal attention mask of the interleaved sequence (CompACT Sec. G.2, Fig. 5).

    Args:
      context: tau context frames.
      horizon: H future frames.
      num_tokens: N tokens per frame.

    Returns:
      bool [L, L], L = `sequence_length(context, horizon, num_tokens)`; True where query row
      may attend to key column: context tokens see the context; action a_{t+i-1} sees the
      context, frames < t+i, actions up to itself; frame t+i sees everything up to and
      including its own frame (so also a_{t+i-1}). The mask for h < H is the top-left
      [L_h, L_h] block of the mask for H.
    """
    level = _levels(context, horizon, num_tokens)
    return level[None, :] <= level[:, None]


def _position_ids(context: int, horizon: int, num_tokens: int) -> tuple[np.ndarray, ...]:
    """(frame index, token index, type) of each position, int32 [L] each.

    Frames are numbered 0..tau-1 (context) and tau..tau+H-1 (future); an action token takes the
    index of the frame it predicts and token index N.
    """
    n = num_tokens
    ctx_frame = np.repeat(np.arange(context), n)
    ctx_token = np.tile(np.arange(n), context)
    fut_frame = np.repeat(context + np.arange(horizon), n + 1)
    fut_token = np.tile(np.concatenate([[n], np.arange(n)]), horizon)
    fut_type = np.tile(np.array([ACTION] + [FUTURE] * n), horizon)
    frame = np.concatenate([ctx_frame, fut_frame])
    token = np.concatenate([ctx_token, fut_token])
    kind = np.concatenate([np.full(context * n, CONTEXT), fut_type])
    return tuple(a.astype(np.int32) for a in (frame, token, kind))


# -- module ------------------------------------------------------------------------------------


class BlockCausalTransformer(nn.Module):
    """(context i32 [B, tau, N], actions f32 [B, h, A], future i32 [B, h, N]) -> head outputs
    f32 [B, h, N, out_dim] for any 1 <= h <= max_horizon (the sequence, mask and position ids
    are built for h, a prefix of the max_horizon layout). out_dim: V (None, the default; the
    full head's logits) or sum(levels) (the factorised head's flat per-channel logits).

    The context's positions attend only to the context, so their keys and values do not
    depend on the actions or the future tokens: ``net.apply(params, context)`` (actions and
    future left out) returns them, a tuple of `depth` (k, v) pairs [B, tau N, H, Dh], and
    ``net.apply(params, context, actions, future, context_kv=that)`` runs only the future's
    positions against them (MaskGIT's iterations over one window share one context pass).
    """

    num_tokens: int
    vocab_size: int
    context: int
    max_horizon: int
    dim: int
    depth: int
    num_heads: int
    mlp_dim: int
    dtype: Any = jnp.float32
    out_dim: int | None = None
    token_embed: str = "table"
    levels: tuple[int, ...] | None = None
    action_scale: tuple[float, ...] | None = None  # the actions are divided by it (ManipConfig)

    @nn.compact
    def __call__(
        self,
        context: jax.Array,
        actions: jax.Array | None = None,
        future: jax.Array | None = None,
        context_kv: tuple[tuple[jax.Array, jax.Array], ...] | None = None,
    ) -> jax.Array | tuple[tuple[jax.Array, jax.Array], ...]:
        b, tau, n, c = context.shape[0], self.context, self.num_tokens, self.dim
        embed = token_embedding(  # ids in [0, V]: V is the mask id
            self.token_embed, self.vocab_size, c, levels=self.levels, extra=1, dtype=self.dtype,
            name="token_embed",
        )  # fmt: skip
        h = 1 if future is None else future.shape[1]
        frame_ids, token_ids, type_ids = _position_ids(tau, h, n)  # static int32 [L]
        tables = {
            "frame_pos": tau + self.max_horizon,
            "token_pos": n + 1,
            "type_embed": 3,
        }
        pos = [  # three tables [L, C], added one by one as the model was trained
            self.param(name, _init, (rows, c), jnp.float32)[ids].astype(self.dtype)
            for (name, rows), ids in zip(
                tables.items(), (frame_ids, token_ids, type_ids), strict=True
            )
        ]

        def add_pos(x: jax.Array, start: int) -> jax.Array:  # positions start.. of the layout
            for table in pos:
                x = x + table[None, start : start + x.shape[1]]
            return x

        blocks = [
            TransformerBlock(self.num_heads, self.mlp_dim, dtype=self.dtype, name=f"block_{i}")
            for i in range(self.depth)
        ]
        if future is None:  # the context's keys and values, layer by layer
            x = add_pos(embed(context.reshape(b, tau * n)), 0)  # [B, tau N, C]
            kvs = []
            for block in blocks:  # context sees all of the context: no mask
                x, kv = block(x, return_kv=True)
                kvs.append(kv)
            return tuple(kvs)

        if self.action_scale is not None:
            actions = actions / jnp.asarray(self.action_scale, jnp.float32)  # ~[-1, 1]
        act = nn.Dense(c, dtype=self.dtype, name="action_embed")(actions.astype(self.dtype))
        fut = embed(future)  # [B, h, N, C]
        x = jnp.concatenate([act[:, :, None], fut], axis=2).reshape(b, h * (n + 1), c)
        mask = jnp.asarray(block_causal_mask(tau, h, n))  # bool [L, L]
        if context_kv is None:  # the whole sequence
            ctx = embed(context.reshape(b, tau * n))  # [B, tau N, C]
            x = add_pos(jnp.concatenate([ctx, x], axis=1), 0)  # [B, L, C]
            for block in blocks:
                x = block(x, mask)
            x = x[:, tau * n :]
        else:  # the future's rows only, attending to the cached context first
            x = add_pos(x, tau * n)  # [B, h (N + 1), C]
            for block, kv in zip(blocks, context_kv, strict=True):
                x = block(x, mask[tau * n :], kv_prefix=kv)
        x = nn.LayerNorm(dtype=self.dtype, name="norm_out")(x)

        body = x.reshape(b * h, n + 1, c)
        cond, feats = body[:, 0], body[:, 1:]  # [B h, C] action outputs, [B h, N, C] frames
        shift, scale = AdaLNModulation(2, c, self.dtype, name="head_mod")(cond)
        feats = nn.LayerNorm(use_scale=False, use_bias=False, dtype=self.dtype, name="head_norm")(
            feats
        )
        out_dim = self.vocab_size if self.out_dim is None else self.out_dim
        logits = nn.Dense(out_dim, dtype=self.dtype, name="head")(modulate(feats, shift, scale))
        return logits.reshape(b, h, n, out_dim).astype(jnp.float32)
