"""The Flax network of the navigation world model: `NavCDiT` (`history_kv`, the cached
history keys/values, `condition`, the adaLN modulations of a frame, and `conditioned_logits`),
its `CDiTBlock`, the cross-attention helper that serves B = Bh * M queries from one history
cache, and the `HistoryCache` and `FrameCondition` containers.

The architecture is described in wmplan/world_models/nav.py's docstring; `NavWorldModel`
there wraps this network and re-exports these names.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct
from jax import lax

from wmplan.nn.layers import (
    AdaLNModulation,
    Attention,
    Mlp,
    dot_product_attention,
    modulate,
    timestep_embedding,
)
from wmplan.nn.token_embed import token_embedding

_init = nn.initializers.normal(stddev=0.02)
_dense_init = nn.initializers.xavier_uniform()
_TIME_FEATURES = 256


@struct.dataclass
class HistoryCache:
    """Per-layer cross-attention keys/values of a history window (S = tau * N): one array a
    layer (slicing a stacked [L, ...] array would copy it for every read), heads-major (the
    layout both attention matmuls read without a copy: batch dims Bh, H leading)."""

    k: tuple[jax.Array, ...]  # L x f32/bf16 [Bh, H, S, Dh]
    v: tuple[jax.Array, ...]  # L x f32/bf16 [Bh, H, S, Dh]
    hint: jax.Array | None = None  # f32/bf16 [Bh, N, C]: the last frame's input (last_frame_hint)

    @property
    def batch(self) -> int:
        """Bh, the number of history rows."""
        return self.k[0].shape[0]


@struct.dataclass
class FrameCondition:
    """The adaLN modulations of one frame's prediction (`NavCDiT.condition`): per block its
    9 shifts, scales and gates (shifts and scales [B, 1, C], gates [B, N, C]), and the final
    layer's shift and scale [B, 1, C]."""

    blocks: tuple[tuple[jax.Array, ...], ...]  # L x 9 x [B, 1 | N, C]
    final: tuple[jax.Array, jax.Array]  # 2 x [B, 1, C]


def _attend_heads_major(q: jax.Array, k: jax.Array, v: jax.Array) -> jax.Array:
    """softmax(q k^T / sqrt(Dh)) v for q [B, T, H, Dh] and a heads-major k, v [B, H, S, Dh]
    -> [B, T, H, Dh]; logits and softmax in float32 (bf16 inputs multiply at bf16 into f32),
    as `jax.nn.dot_product_attention`'s XLA path computes them.

    With K/V in `jax.nn.dot_product_attention`'s [B, S, H, Dh] the batched matmuls need
    (B, H) leading, and XLA re-lays both out on every call: 2 copies of the cache a layer and
    unmasking iteration (12 of [240, 6, 64, 32] f32 a `small` iteration at the CEM batch, a
    fifth of the bytes its kernels write, CPU compile). Cached heads-major, one array a
    layer, they are read as they are; only the T-token query and output are transposed.
    """
    precision = lax.DotAlgorithmPreset.BF16_BF16_F32 if q.dtype == jnp.bfloat16 else None
    logits = jnp.einsum(
        "bthd,bhsd->bhts", q, k, precision=precision, preferred_element_type=jnp.float32
    )  # f32 [B, H, T, S]
    probs = jax.nn.softmax(logits * (q.shape[-1] ** -0.5), axis=-1).astype(v.dtype)
    return jnp.einsum("bhts,bhsd->bthd", probs, v)


def _cross_attention(
    q: jax.Array, k: jax.Array, v: jax.Array, implementation: str | None = None
) -> jax.Array:
    """q [Bq, T, H, Dh] to heads-major k, v [Bk, H, S, Dh] with Bq = Bk * M (row b * M + m
    reads row b) -> [Bq, T, H, Dh].

    The M query rows that share a history are folded into the query axis, [Bk, M * T, ...]:
    exact (cross-attention has no mask across queries) and K/V are never copied.
    `implementation="cudnn"` runs cuDNN's fused kernel, which takes [B, S, H, Dh] K/V.
    """
    bq, t, h, d = q.shape
    bk = k.shape[0]
    if bq != bk:
        q = q.reshape(bk, (bq // bk) * t, h, d)
    if implementation in (None, "xla"):
        out = _attend_heads_major(q, k, v)
    else:
        k, v = jnp.swapaxes(k, 1, 2), jnp.swapaxes(v, 1, 2)  # [Bk, S, H, Dh]
        out = dot_product_attention(q, k, v, implementation=implementation)
    return out.reshape(bq, t, h, d)


class CDiTBlock(nn.Module):
    """adaLN-Zero self-attention, cross-attention to the history, FFN (nav.py's docstring).

    `history_kv(h [Bh, S, C]) -> (k, v) [Bh, H, S, Dh]` (heads-major, `HistoryCache`);
    `modulations(cond [B, C], N)` -> its 9 adaLN chunks (`FrameCondition.blocks`);
    `__call__(x [B, N, C], mods, k, v) -> [B, N, C]` with B a multiple of Bh.
    """

    dim: int
    num_heads: int
    mlp_dim: int
    dtype: Any = jnp.float32
    attention: str = "xla"  # `dot_product_attention`'s implementation: "xla" | "cudnn"

    def setup(self):
        hd = self.dim // self.num_heads
        dense = dict(dtype=self.dtype, kernel_init=_dense_init)
        self.modulation = AdaLNModulation(9, self.dim, self.dtype)
        self.norm = nn.LayerNorm(use_scale=False, use_bias=False, dtype=self.dtype)
        self.self_attn = Attention(self.num_heads, dtype=self.dtype, implementation=self.attention)
        self.cross_query = nn.DenseGeneral((self.num_heads, hd), **dense)
        self.history_norm = nn.LayerNorm(dtype=self.dtype)
        self.history_proj = nn.DenseGeneral((2, self.num_heads, hd), **dense)
        self.cross_out = nn.DenseGeneral(self.dim, axis=(-2, -1), **dense)
        self.mlp = Mlp(self.mlp_dim, dtype=self.dtype)

    def history_kv(self, h: jax.Array) -> tuple[jax.Array, jax.Array]:
        kv = self.history_proj(self.history_norm(h))  # [Bh, S, 2, H, Dh]
        kv = jnp.transpose(kv, (2, 0, 3, 1, 4))  # [2, Bh, H, S, Dh], once per history
        return kv[0], kv[1]

    def modulations(self, cond: jax.Array, num_tokens: int) -> tuple[jax.Array, ...]:
        """cond [B, C] -> the block's 9 adaLN chunks: shifts and scales [B, 1, C], the 3
        gates broadcast to [B, N, C]. Stored broadcast, a gate is read by the fused
        multiply-add after its matmul; kept [B, 1, C], it cost the GPU program one broadcast
        kernel a gate, layer and unmasking iteration (36 of an iteration's 367 at `paper`)."""
        mods = self.modulation(cond)
        return tuple(
            jnp.broadcast_to(m, (m.shape[0], num_tokens, m.shape[-1])) if i % 3 == 2 else m
            for i, m in enumerate(mods)
        )

    def __call__(
        self, x: jax.Array, mods: tuple[jax.Array, ...], k: jax.Array, v: jax.Array
    ) -> jax.Array:
        s_sa, c_sa, g_sa, s_ca, c_ca, g_ca, s_ff, c_ff, g_ff = mods
        x = x + g_sa * self.self_attn(modulate(self.norm(x), s_sa, c_sa))
        q = self.cross_query(modulate(self.norm(x), s_ca, c_ca))  # [B, N, H, Dh]
        x = x + g_ca * self.cross_out(_cross_attention(q, k, v, self.attention))
        return x + g_ff * self.mlp(modulate(self.norm(x), s_ff, c_ff))


class NavCDiT(nn.Module):
    """The network: `history_kv` (the cache), `condition` (the modulations of a frame) and
    `conditioned_logits` (one unmasking iteration); `future_logits` and `__call__` chain them.

    history i32 [Bh, tau, N], tokens i32 [B, N], action f32 [B, A], rel_time f32 [B]
    -> f32 [B, N, out_dim] (ids in [0, vocab_size]; vocab_size is the mask id).
    """

    num_tokens: int
    context: int
    vocab_size: int
    out_dim: int
    dim: int
    depth: int
    num_heads: int
    mlp_dim: int
    dtype: Any = jnp.float32
    attention: str = "xla"
    last_frame_hint: bool = False
    token_embed_kind: str = "table"
    levels: tuple[int, ...] | None = None
    action_scale: tuple[float, ...] | None = None  # the action is divided by it (NavConfig)

    def setup(self):
        dim, dtype = self.dim, self.dtype
        self.token_embed = token_embedding(  # ids in [0, V]: V is the mask id
            self.token_embed_kind, self.vocab_size, dim, levels=self.levels, extra=1, dtype=dtype
        )
        if self.last_frame_hint:  # zero-initialised: the model starts as the one without
            self.hint_proj = nn.Dense(dim, dtype=dtype, kernel_init=nn.initializers.zeros)
        self.token_pos = self.param("token_pos", _init, (self.num_tokens, dim), jnp.float32)
        # Frames 0..tau-1 are the history (oldest first), frame tau the predicted one.
        self.frame_pos = self.param("frame_pos", _init, (self.context + 1, dim), jnp.float32)
        self.action_embed = Mlp(dim, dim, dtype=dtype)
        self.time_embed = Mlp(dim, dim, dtype=dtype)
        self.blocks = [
            CDiTBlock(dim, self.num_heads, self.mlp_dim, dtype, self.attention)
            for _ in range(self.depth)
        ]
        self.final_modulation = AdaLNModulation(2, dim, dtype)
        self.final_norm = nn.LayerNorm(use_scale=False, use_bias=False, dtype=dtype)
        self.head = nn.Dense(self.out_dim, dtype=dtype, kernel_init=nn.initializers.zeros)

    def history_kv(
        self, history: jax.Array
    ) -> tuple[tuple[jax.Array, ...], tuple[jax.Array, ...], jax.Array | None]:
        """history i32 [Bh, tau, N] -> (k, v, hint): k and v L arrays [Bh, H, tau * N, Dh];
        hint [Bh, N, C] (the last frame's contribution to the future's input) or None."""
        bh, tau, n = history.shape
        embedded = self.token_embed(history)  # [Bh, tau, N, C]
        pos = self.token_pos[None, :] + self.frame_pos[:tau, None]  # f32 [tau, N, C]
        h = (embedded + pos.astype(self.dtype)).reshape(bh, tau * n, self.dim)
        kvs = [block.history_kv(h) for block in self.blocks]
        hint = self.hint_proj(embedded[:, -1]) if self.last_frame_hint else None
        return tuple(k for k, _ in kvs), tuple(v for _, v in kvs), hint

    def condition(self, action: jax.Array, rel_time: jax.Array) -> FrameCondition:
        """action f32 [B, A], rel_time f32 [B] -> every adaLN modulation of the network.

        They depend on the action and the time step alone, so a frame's unmasking
        iterations share them (`NavWorldModel.step_from_cache` computes them once a frame).
        """
        time = timestep_embedding(rel_time, _TIME_FEATURES).astype(self.dtype)
        if self.action_scale is not None:
            action = action / jnp.asarray(self.action_scale, jnp.float32)  # ~[-1, 1]
        cond = self.action_embed(action.astype(self.dtype)) + self.time_embed(time)  # [B, C]
        blocks = tuple(block.modulations(cond, self.num_tokens) for block in self.blocks)
        return FrameCondition(blocks=blocks, final=self.final_modulation(cond))

    def conditioned_logits(
        self,
        tokens: jax.Array,
        cond: FrameCondition,
        k: tuple[jax.Array, ...],
        v: tuple[jax.Array, ...],
        hint: jax.Array | None = None,
    ) -> jax.Array:
        """tokens i32 [B, N], a `condition` of B rows, k/v L x [Bh, H, S, Dh], hint [Bh, N, C]
        or None -> logits (row b * M + m reads history row b, B = Bh * M)."""
        pos = self.token_pos + self.frame_pos[self.context]  # f32 [N, C]
        x = self.token_embed(tokens) + pos.astype(self.dtype)  # [B, N, C]
        if hint is not None:
            b, n, c = x.shape
            x = (x.reshape(hint.shape[0], -1, n, c) + hint[:, None]).reshape(b, n, c)
        for i, block in enumerate(self.blocks):
            x = block(x, cond.blocks[i], k[i], v[i])
        shift, scale = cond.final
        x = modulate(self.final_norm(x), shift, scale)
        return self.head(x).astype(jnp.float32)

    def future_logits(
        self,
        tokens: jax.Array,
        action: jax.Array,
        rel_time: jax.Array,
        k: tuple[jax.Array, ...],
        v: tuple[jax.Array, ...],
        hint: jax.Array | None = None,
    ) -> jax.Array:
        """tokens i32 [B, N], action f32 [B, A], rel_time f32 [B], k/v L x [Bh, H, S, Dh],
        hint [Bh, N, C] or None."""
        return self.conditioned_logits(tokens, self.condition(action, rel_time), k, v, hint)

    def __call__(self, history, tokens, action, rel_time):
        return self.future_logits(tokens, action, rel_time, *self.history_kv(history))
