"""Shared transformer building blocks (Flax linen) for the tokenizers and world models.

What is here and where it comes from:

* `dot_product_attention`, `Attention`: multi-head attention (Vaswani et al. 2017) on
  `jax.nn.dot_product_attention`. We use that function rather than a hand-written einsum
  because (a) its XLA path already computes logits and softmax in float32 when the model runs in
  bfloat16, (b) the same call switches to cuDNN flash attention on H100 with
  ``implementation="cudnn"`` without touching callers, and (c) its boolean mask semantics
  (True = attend, broadcast to [B, heads, T, S]) are the ones every caller here needs. The
  default ``implementation=None`` is XLA on every backend (CPU tests, GPU), so results do not
  depend on the device kind unless a caller asks for cuDNN.
* `TransformerBlock`: pre-LN self-attention + MLP (ViT, Dosovitskiy et al. 2021).
* `CrossAttentionBlock`: self-attention among queries, cross-attention to a memory, MLP: the
  decoder block of DETR (Carion et al. 2020) / Perceiver (Jaegle et al. 2021) that CompACT's
  latent resampler stacks five of (CompACT Sec. E, Tab. 4).
* `AdaLNModulation`, `modulate`, `TimestepEmbedder`: adaLN-Zero conditioning of DiT
  (Peebles & Xie 2023).
* `MMDiTBlock`: the two-stream block of MM-DiT (Esser et al. 2024, "Scaling Rectified Flow
  Transformers", SD3 Sec. 4): each stream has its own adaLN, QKV, output projection and MLP;
  the attention runs jointly over the concatenated sequence. CompACT's D_compact is a stack of
  them (CompACT Sec. E, supplementary Fig. 2).
* `sincos_1d_pos_embed`, `sincos_2d_pos_embed`: fixed sine-cosine position embeddings (MAE).
* `patchify`, `unpatchify`: images <-> sequences of flattened patches.

Shapes: B batch, T query length, S key length, C model width, H heads.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

Dtype = Any

# ViT/DiT initialisers: xavier-uniform linear weights, zero biases.
_dense_init = nn.initializers.xavier_uniform()


def _broadcast_mask(mask: jax.Array | None) -> jax.Array | None:
    """Bool mask [T, S], [B, T, S] or [B, H, T, S] -> 4-D (broadcastable to [B, H, T, S])."""
    if mask is None:
        return None
    mask = jnp.asarray(mask)
    if mask.dtype != jnp.bool_:
        raise ValueError(f"mask must be a boolean array (True = attend); got dtype {mask.dtype}")
    if mask.ndim == 2:
        return mask[None, None]
    if mask.ndim == 3:
        return mask[:, None]
    if mask.ndim == 4:
        return mask
    raise ValueError(f"mask must have shape [T, S], [B, T, S] or [B, H, T, S]; got {mask.shape}")


ATTENTION_IMPLEMENTATIONS = ("xla", "cudnn")


def check_attention(owner: str, implementation: str, dtype: str) -> None:
    """Validates a config's `attention` field ("xla" | "cudnn") against its compute dtype:
    cuDNN's fused kernel takes half-precision inputs. `owner` names the config in errors."""
    if implementation not in ATTENTION_IMPLEMENTATIONS:
        raise ValueError(
            f"{owner}.attention must be one of {ATTENTION_IMPLEMENTATIONS}; got {implementation!r}"
        )
    if implementation == "cudnn" and dtype != "bfloat16":
        raise ValueError(
            f'{owner}.attention="cudnn" needs dtype="bfloat16" (cuDNN fused attention '
            f"takes half-precision inputs); got dtype={dtype!r}"
        )


def dot_product_attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    mask: jax.Array | None = None,
    *,
    implementation: str | None = None,
) -> jax.Array:
    """Scaled dot-product attention, softmax(q k^T / sqrt(Dh)) v, per head.

    Args:
      q: [B, T, H, Dh] queries.
      k: [B, S, H, Dh] keys (same dtype as q).
      v: [B, S, H, Dh] values.
      mask: optional bool [T, S], [B, T, S] or [B, H, T, S]; True = query t may attend to key
        s. A query row with no True entry gets a uniform average over all keys (XLA uses a
        large finite negative, not -inf), so callers should keep at least one key per row.
      implementation: None/"xla" (default, every backend) or "cudnn" (flash attention on GPU).

    Returns:
      [B, T, H, Dh] in q's dtype (logits and softmax are computed in float32).
    """
    return jax.nn.dot_product_attention(
        q, k, v, mask=_broadcast_mask(mask), implementation=implementation
    )


class Mlp(nn.Module):
    """Two-layer MLP, Dense(hidden) -> GELU -> Dense(out): [..., C] -> [..., out_dim or C]."""

    hidden_dim: int
    out_dim: int | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        out_dim = self.out_dim if self.out_dim is not None else x.shape[-1]
        x = nn.Dense(self.hidden_dim, dtype=self.dtype, kernel_init=_dense_init, name="fc1")(x)
        x = nn.gelu(x, approximate=True)
        return nn.Dense(out_dim, dtype=self.dtype, kernel_init=_dense_init, name="fc2")(x)


def _head_dim(dim: int, num_heads: int) -> int:
    if dim % num_heads:
        raise ValueError(f"model width {dim} must be divisible by num_heads={num_heads}")
    return dim // num_heads


class Attention(nn.Module):
    """Multi-head (self- or cross-) attention with an optional boolean mask.

    Attributes:
      num_heads: H; the width C of `x` must be divisible by it.
      qkv_bias: whether the q/k/v projections have biases.
      dtype: compute dtype (parameters stay float32).
      implementation: passed to `dot_product_attention` (None = XLA).
    """

    num_heads: int
    qkv_bias: bool = True
    dtype: Dtype = jnp.float32
    implementation: str | None = None

    @nn.compact
    def __call__(
        self,
        x: jax.Array,
        context: jax.Array | None = None,
        mask: jax.Array | None = None,
        *,
        kv_prefix: tuple[jax.Array, jax.Array] | None = None,
        return_kv: bool = False,
    ) -> jax.Array | tuple[jax.Array, tuple[jax.Array, jax.Array]]:
        """x [B, T, C], context [B, S, Cc] (default: x), mask bool (see above) -> [B, T, C].

        kv_prefix: keys and values [B, P, H, Dh] computed earlier (`return_kv`) for P more
        positions, attended before the S of `context` (the mask's columns are then P + S).
        return_kv: also return this call's own (k, v) [B, S, H, Dh] (without the prefix).
        """
        dim = x.shape[-1]
        hd = _head_dim(dim, self.num_heads)
        context = x if context is None else context

        def proj(name: str, inp: jax.Array) -> jax.Array:
            return nn.DenseGeneral(
                (self.num_heads, hd),
                use_bias=self.qkv_bias,
                dtype=self.dtype,
                kernel_init=_dense_init,
                name=name,
            )(inp)

        q, k, v = proj("query", x), proj("key", context), proj("value", context)
        own = (k, v)
        if kv_prefix is not None:
            k = jnp.concatenate([kv_prefix[0].astype(k.dtype), k], axis=1)  # [B, P + S, H, Dh]
            v = jnp.concatenate([kv_prefix[1].astype(v.dtype), v], axis=1)
        out = dot_product_attention(q, k, v, mask, implementation=self.implementation)
        out = nn.DenseGeneral(
            dim, axis=(-2, -1), dtype=self.dtype, kernel_init=_dense_init, name="out"
        )(out)
        return (out, own) if return_kv else out


class TransformerBlock(nn.Module):
    """Pre-LN transformer block: x + Attn(LN(x)); x + MLP(LN(x)). [B, T, C] -> [B, T, C]."""

    num_heads: int
    mlp_dim: int
    dtype: Dtype = jnp.float32
    implementation: str | None = None

    @nn.compact
    def __call__(
        self,
        x: jax.Array,
        mask: jax.Array | None = None,
        *,
        kv_prefix: tuple[jax.Array, jax.Array] | None = None,
        return_kv: bool = False,
    ) -> jax.Array | tuple[jax.Array, tuple[jax.Array, jax.Array]]:
        """x [B, T, C] -> [B, T, C]; `kv_prefix` and `return_kv` as in `Attention` (a prefix
        of positions whose keys and values were computed by an earlier call)."""
        h = nn.LayerNorm(dtype=self.dtype, name="norm1")(x)
        attn = Attention(
            self.num_heads, dtype=self.dtype, implementation=self.implementation, name="attn"
        )(h, mask=mask, kv_prefix=kv_prefix, return_kv=return_kv)
        attn, kv = attn if return_kv else (attn, None)
        x = x + attn
        h = nn.LayerNorm(dtype=self.dtype, name="norm2")(x)
        x = x + Mlp(self.mlp_dim, dtype=self.dtype, name="mlp")(h)
        return (x, kv) if return_kv else x


class CrossAttentionBlock(nn.Module):
    """Pre-LN decoder block (DETR / Perceiver): self-attn, cross-attn to memory, MLP.

    x [B, T, C] (queries), memory [B, S, C] -> [B, T, C]:
    ``x += SelfAttn(LN(x)); x += CrossAttn(LN(x), LN(memory)); x += MLP(LN(x))``.
    """

    num_heads: int
    mlp_dim: int
    dtype: Dtype = jnp.float32
    implementation: str | None = None

    @nn.compact
    def __call__(
        self, x: jax.Array, memory: jax.Array, memory_mask: jax.Array | None = None
    ) -> jax.Array:
        """memory_mask: optional bool [B, T, S] (or broadcastable) for the cross-attention."""
        kw = dict(dtype=self.dtype, implementation=self.implementation)
        h = nn.LayerNorm(dtype=self.dtype, name="norm1")(x)
        x = x + Attention(self.num_heads, name="self_attn", **kw)(h)
        h = nn.LayerNorm(dtype=self.dtype, name="norm2")(x)
        mem = nn.LayerNorm(dtype=self.dtype, name="norm_memory")(memory)
        x = x + Attention(self.num_heads, name="cross_attn", **kw)(h, mem, memory_mask)
        h = nn.LayerNorm(dtype=self.dtype, name="norm3")(x)
        return x + Mlp(self.mlp_dim, dtype=self.dtype, name="mlp")(h)


def cast_dense_weights(params: Any, dtype: Any) -> Any:
    """`params` with every dense layer's and embedding's weights (`kernel`, its `bias`,
    `embedding`) in `dtype`; norms' scales and biases and free parameters keep theirs.

    Flax's Dense, DenseGeneral and Embed cast those weights to their compute `dtype` on
    every call, so a model applied to the result computes the same values; cast once before
    a decoding loop, a bfloat16 model stops converting its float32 weights in every
    iteration. LayerNorm's scale multiplies in float32, so it is left as it is (casting it
    would round it). A no-op for float32.
    """
    dtype = jnp.dtype(dtype)
    if dtype == jnp.float32:
        return params

    def cast(tree):
        if not isinstance(tree, Mapping):
            return tree
        dense = "kernel" in tree or "embedding" in tree
        return {
            k: v.astype(dtype) if dense and k in ("kernel", "bias", "embedding") else cast(v)
            for k, v in tree.items()
        }

    return cast(params)


# -- adaLN conditioning (DiT) ---------------------------------------------------------------


def modulate(x: jax.Array, shift: jax.Array, scale: jax.Array) -> jax.Array:
    """adaLN modulation ``x * (1 + scale) + shift``; x [B, T, C], shift/scale [B, 1, C]."""
    return x * (1.0 + scale) + shift


class AdaLNModulation(nn.Module):
    """adaLN-Zero: SiLU -> Dense(num_chunks * C) with zero init, split into chunks.

    cond [B, Cc] -> tuple of `num_chunks` arrays [B, 1, C]. Zero init makes every modulated
    residual branch start as the identity (gates = 0), the DiT recipe for stable training.
    """

    num_chunks: int
    dim: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, cond: jax.Array) -> tuple[jax.Array, ...]:
        out = nn.Dense(
            self.num_chunks * self.dim,
            dtype=self.dtype,
            kernel_init=nn.initializers.zeros,
            name="proj",
        )(nn.silu(cond))
        return tuple(jnp.split(out[:, None, :], self.num_chunks, axis=-1))


def timestep_embedding(t: jax.Array, dim: int, max_period: float = 10_000.0) -> jax.Array:
    """Sinusoidal features of scalars (DiT): t f32 [B] -> f32 [B, dim] ([cos | sin])."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = jnp.asarray(t, jnp.float32)[:, None] * freqs[None]
    emb = jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)
    if dim % 2:
        emb = jnp.concatenate([emb, jnp.zeros_like(emb[:, :1])], axis=-1)
    return emb


class TimestepEmbedder(nn.Module):
    """Scalar in [0, 1] (diffusion time or MaskGIT mask ratio) -> f32 [B, dim] (DiT).

    The scalar is scaled by 1000 before the sinusoidal features, as DiT does for its timestep
    index, so that [0, 1] spans many periods of the high frequencies.
    """

    dim: int
    freq_dim: int = 256
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, t: jax.Array) -> jax.Array:
        x = timestep_embedding(1000.0 * t, self.freq_dim)
        x = nn.Dense(self.dim, dtype=self.dtype, name="fc1")(x)
        return nn.Dense(self.dim, dtype=self.dtype, name="fc2")(nn.silu(x))


# -- MM-DiT (SD3) ----------------------------------------------------------------------------


class MMDiTBlock(nn.Module):
    """Two-stream MM-DiT block with joint attention (SD3 Sec. 4, Fig. 2b).

    Streams "a" (context; CompACT: the compact tokens z) and "b" (CompACT: the target tokens
    z^psi) each have their own adaLN-Zero modulation, LayerNorms, QKV projection, per-head
    RMS q/k norm (SD3 Sec. 5.3.2), output projection and MLP; attention runs once over the
    concatenated sequence [a; b], so information flows both ways. Parameter names are prefixed
    `a_` / `b_` so the two streams' weights are visibly separate in the tree.

    Attributes:
      num_heads: H.
      mlp_dim: MLP hidden width (both streams).
      a_pre_only: if True (the last block, as in SD3), stream a only contributes keys and
        values and is returned unchanged: its output would never be read.
      qk_norm: RMS-normalise queries and keys per head before the dot product.
    """

    num_heads: int
    mlp_dim: int
    a_pre_only: bool = False
    qk_norm: bool = True
    dtype: Dtype = jnp.float32
    implementation: str | None = None

    def _qkv(self, stream: str, x: jax.Array, shift, scale, need_q: bool = True):
        dim = x.shape[-1]
        hd = _head_dim(dim, self.num_heads)
        h = nn.LayerNorm(use_scale=False, use_bias=False, dtype=self.dtype, name=f"{stream}_norm1")
        h = modulate(h(x), shift, scale)
        qkv = nn.DenseGeneral(
            (3, self.num_heads, hd), dtype=self.dtype, kernel_init=_dense_init, name=f"{stream}_qkv"
        )(h)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]  # [B, T, H, Dh] each
        if self.qk_norm:
            if need_q:
                q = nn.RMSNorm(dtype=self.dtype, name=f"{stream}_q_norm")(q)
            k = nn.RMSNorm(dtype=self.dtype, name=f"{stream}_k_norm")(k)
        return q, k, v

    def _post(self, stream: str, x: jax.Array, attn: jax.Array, mods) -> jax.Array:
        _, _, gate_msa, shift_mlp, scale_mlp, gate_mlp = mods
        x = x + gate_msa * nn.DenseGeneral(
            x.shape[-1],
            axis=(-2, -1),
            dtype=self.dtype,
            kernel_init=_dense_init,
            name=f"{stream}_out",
        )(attn)
        h = nn.LayerNorm(use_scale=False, use_bias=False, dtype=self.dtype, name=f"{stream}_norm2")
        h = modulate(h(x), shift_mlp, scale_mlp)
        return x + gate_mlp * Mlp(self.mlp_dim, dtype=self.dtype, name=f"{stream}_mlp")(h)

    @nn.compact
    def __call__(self, a: jax.Array, b: jax.Array, cond: jax.Array) -> tuple[jax.Array, jax.Array]:
        """a [B, Na, C], b [B, Nb, C], cond [B, Cc] -> (a' [B, Na, C], b' [B, Nb, C])."""
        dim = b.shape[-1]
        n_a = a.shape[1]
        mods_a = AdaLNModulation(2 if self.a_pre_only else 6, dim, self.dtype, name="a_mod")(cond)
        mods_b = AdaLNModulation(6, dim, self.dtype, name="b_mod")(cond)
        qa, ka, va = self._qkv("a", a, mods_a[0], mods_a[1], need_q=not self.a_pre_only)
        qb, kb, vb = self._qkv("b", b, mods_b[0], mods_b[1])
        if self.a_pre_only:
            # Only stream b's queries are needed; stream a still provides keys and values.
            q = qb
        else:
            q = jnp.concatenate([qa, qb], axis=1)
        k = jnp.concatenate([ka, kb], axis=1)
        v = jnp.concatenate([va, vb], axis=1)
        out = dot_product_attention(q, k, v, implementation=self.implementation)
        if self.a_pre_only:
            return a, self._post("b", b, out, mods_b)
        a = self._post("a", a, out[:, :n_a], mods_a)
        b = self._post("b", b, out[:, n_a:], mods_b)
        return a, b


# -- position embeddings and patches ---------------------------------------------------------


def sincos_1d_pos_embed(dim: int, positions: np.ndarray | jax.Array) -> np.ndarray:
    """Fixed 1-D sine-cosine embedding (MAE): positions [L] -> f32 [L, dim] = [sin | cos].

    Channel i < dim/2 is sin(pos * omega_i), channel dim/2 + i is cos(pos * omega_i), with
    omega_i = 10000^(-i / (dim/2)). At position 0: dim/2 zeros then dim/2 ones.
    """
    if dim % 2:
        raise ValueError(f"dim must be even for a sine-cosine embedding; got {dim}")
    omega = 1.0 / 10_000.0 ** (np.arange(dim // 2, dtype=np.float64) / (dim // 2))
    out = np.asarray(positions, np.float64).reshape(-1)[:, None] * omega[None]
    return np.concatenate([np.sin(out), np.cos(out)], axis=1).astype(np.float32)


def sincos_2d_pos_embed(dim: int, grid_h: int, grid_w: int) -> np.ndarray:
    """Fixed 2-D sine-cosine embedding (MAE) of a row-major grid -> f32 [grid_h * grid_w, dim].

    The first dim/2 channels embed the row index, the last dim/2 the column index, each with
    `sincos_1d_pos_embed`; so position (0, 0) is [0]*dim/4 + [1]*dim/4 + [0]*dim/4 + [1]*dim/4.
    """
    if dim % 4:
        raise ValueError(f"dim must be divisible by 4 for a 2-D sine-cosine embedding; got {dim}")
    rows, cols = np.meshgrid(np.arange(grid_h), np.arange(grid_w), indexing="ij")
    emb_h = sincos_1d_pos_embed(dim // 2, rows.reshape(-1))
    emb_w = sincos_1d_pos_embed(dim // 2, cols.reshape(-1))
    return np.concatenate([emb_h, emb_w], axis=1)


def patchify(images: jax.Array, patch_size: int) -> jax.Array:
    """[B, H, W, C] -> [B, (H/p)(W/p), p*p*C], patches row-major, pixels (row, col, chan)."""
    b, h, w, c = images.shape
    p = patch_size
    if h % p or w % p:
        raise ValueError(f"images of size {h}x{w} are not divisible by patch_size={p}")
    x = images.reshape(b, h // p, p, w // p, p, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, (h // p) * (w // p), p * p * c)


def unpatchify(x: jax.Array, patch_size: int, height: int, width: int) -> jax.Array:
    """Inverse of `patchify`: [B, (H/p)(W/p), p*p*C] -> [B, H, W, C]."""
    b, n, d = x.shape
    p = patch_size
    gh, gw = height // p, width // p
    if gh * gw != n or d % (p * p):
        raise ValueError(f"cannot unpatchify {x.shape} into {height}x{width} with patch {p}")
    c = d // (p * p)
    x = x.reshape(b, gh, gw, p, p, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, height, width, c)
