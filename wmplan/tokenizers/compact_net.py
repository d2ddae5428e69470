"""The Flax modules of the CompACT tokenizer: `LatentResampler` (N learnable queries
cross-attending to patch features), `CompactEncoder` (E_compact: ViT backbone + resampler) and
`CompactDecoder` (D_compact, the two-stream masked MM-DiT).

The architecture is described in wmplan/tokenizers/compact.py's docstring; `CompactTokenizer`
there wraps these modules and re-exports these names.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from wmplan.nn.layers import AdaLNModulation, CrossAttentionBlock, MMDiTBlock, TimestepEmbedder
from wmplan.tokenizers.backbones import ViT

_init = nn.initializers.normal(stddev=0.02)


class LatentResampler(nn.Module):
    """N learnable queries cross-attending to patch features (DETR / Perceiver decoder).

    features [B, P, C_in] -> unbounded latents f32 [B, N, num_channels] (FSQ is applied by the
    caller, in float32). `num_positions` > 0 adds a learned position embedding [P, dim] to the
    projected features (for inputs without one of their own, such as a code grid; P must
    equal it); 0 (the ViT's patch features, which have one) adds none.
    """

    num_tokens: int
    dim: int
    depth: int
    num_heads: int
    mlp_dim: int
    num_channels: int
    dtype: Any = jnp.float32
    attention: str = "xla"  # `dot_product_attention`'s implementation: "xla" | "cudnn"
    num_positions: int = 0

    @nn.compact
    def __call__(self, features: jax.Array) -> jax.Array:
        memory = nn.Dense(self.dim, dtype=self.dtype, name="input_proj")(features)
        if self.num_positions:
            pos = self.param("pos_embed", _init, (self.num_positions, self.dim), jnp.float32)
            memory = memory + pos.astype(self.dtype)  # [B, P, dim]
        queries = self.param("queries", _init, (self.num_tokens, self.dim), jnp.float32)
        x = jnp.broadcast_to(queries.astype(self.dtype), (features.shape[0], *queries.shape))
        for i in range(self.depth):
            x = CrossAttentionBlock(
                self.num_heads,
                self.mlp_dim,
                dtype=self.dtype,
                implementation=self.attention,
                name=f"block_{i}",
            )(x, memory)
        x = nn.LayerNorm(dtype=self.dtype, name="norm_out")(x)
        return nn.Dense(self.num_channels, dtype=jnp.float32, name="to_codes")(
            x.astype(jnp.float32)
        )


class CompactEncoder(nn.Module):
    """E_compact: images f32 [B, H, W, 3] in [0, 1] (through the ViT `backbone`) or, with
    backbone None, features f32 [B, P, C] (the target tokenizer's codes) -> unbounded latents
    f32 [B, N, D]."""

    backbone: ViT | None
    resampler: LatentResampler

    def __call__(self, inputs: jax.Array) -> jax.Array:
        features = inputs if self.backbone is None else self.backbone(inputs)
        return self.resampler(features)


class CompactDecoder(nn.Module):
    """D_compact, the two-stream masked MM-DiT.

    (codes f32 [B, N, D], target_inputs i32 [B, M] with mask id V, drop bool [B]) -> target
    logits f32 [B, M, V]. `drop` replaces the compact stream by the learned null embedding.
    """

    num_tokens: int
    num_target_tokens: int
    target_vocab: int
    dim: int
    depth: int
    num_heads: int
    mlp_dim: int
    mask_ratio_cond: bool = True
    qk_norm: bool = True
    dtype: Any = jnp.float32
    attention: str = "xla"  # `dot_product_attention`'s implementation: "xla" | "cudnn"

    @nn.compact
    def __call__(self, codes: jax.Array, target_inputs: jax.Array, drop: jax.Array) -> jax.Array:
        n, m, dim = self.num_tokens, self.num_target_tokens, self.dim
        z = nn.Dense(dim, dtype=self.dtype, name="compact_embed")(codes.astype(self.dtype))
        z = z + self.param("compact_pos", _init, (n, dim), jnp.float32).astype(self.dtype)
        null = self.param("null_compact", _init, (n, dim), jnp.float32).astype(self.dtype)
        z = jnp.where(drop[:, None, None], null[None], z)  # [B, N, C]

        x = nn.Embed(
            self.target_vocab + 1, dim, embedding_init=_init, dtype=self.dtype, name="target_embed"
        )(target_inputs)
        x = x + self.param("target_pos", _init, (m, dim), jnp.float32).astype(self.dtype)

        if self.mask_ratio_cond:
            ratio = jnp.mean((target_inputs == self.target_vocab).astype(jnp.float32), axis=-1)
            cond = TimestepEmbedder(dim, dtype=self.dtype, name="ratio_embed")(ratio)
        else:
            cond = jnp.zeros((codes.shape[0], dim), self.dtype)
        for i in range(self.depth):
            z, x = MMDiTBlock(
                self.num_heads,
                self.mlp_dim,
                a_pre_only=i == self.depth - 1,
                qk_norm=self.qk_norm,
                dtype=self.dtype,
                implementation=self.attention,
                name=f"block_{i}",
            )(z, x, cond)

        shift, scale = AdaLNModulation(2, dim, self.dtype, name="final_mod")(cond)
        x = nn.LayerNorm(use_scale=False, use_bias=False, dtype=self.dtype, name="norm_out")(x)
        x = x * (1.0 + scale) + shift
        logits = nn.Dense(
            self.target_vocab, dtype=self.dtype, kernel_init=nn.initializers.zeros, name="head"
        )(x)
        return logits.astype(jnp.float32)
