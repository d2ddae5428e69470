"""Categorical sampling over large vocabularies, used by `maskgit.decode` and the world
models' heads.

* `sample_categorical`: one draw per position from ``softmax(logits / T)`` (argmax at T <= 0)
  by a two-level inverse CDF: 2 uniforms per position, not V Gumbels.
* `categorical_from_uniforms`: the same given its uniforms, plus the untempered logsumexp
  (what `maskgit.decode` needs for its confidences).
* `flat_random`: iid noise drawn flat and reshaped.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp


def flat_random(sample: Callable, key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    """Draw iid noise flat and reshape: multi-axis threefry draws compile ~4x slower on CPU."""
    return sample(key, (math.prod(shape),)).reshape(shape)


def _block_size(vocab: int) -> int:
    """Block width of the two-level inverse CDF: the power of two at or above sqrt(V)."""
    return 1 << max(0, math.ceil(math.log2(math.sqrt(vocab))))


def _inverse_cdf(mass: jax.Array, u: jax.Array) -> jax.Array:
    """Index of the first entry whose cumulative mass exceeds ``u * total``, along the last axis.

    Entries of zero mass are never chosen (their cumulative mass is treated as -inf), also when
    float rounding pushes ``u * total`` up to the total (then the entry reaching the total is).
    A row of zero mass gives 0.

    Args:
      mass: f32 [..., K] unnormalised probabilities >= 0.
      u: f32 [...] uniforms in [0, 1).

    Returns:
      int32 [...] indices in [0, K).
    """
    cdf = jnp.where(mass > 0, jnp.cumsum(mass, axis=-1), -jnp.inf)
    total = jnp.max(cdf, axis=-1, keepdims=True)
    hit = (cdf > u[..., None] * total) | (cdf >= total)
    return jnp.argmax(hit, axis=-1).astype(jnp.int32)


def categorical_from_uniforms(
    logits: jax.Array, temperature: jax.Array, u_block: jax.Array, u_within: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """`sample_categorical` given its two uniforms f32 [...] in [0, 1), plus the untempered
    ``logsumexp(logits)`` f32 [...] (the normaliser of the confidences' log-probabilities).

    The vocabulary is cut into blocks of `_block_size` ids: a block is drawn by the inverse CDF
    of the block masses (u_block), then an id inside it by the inverse CDF of its entries
    (u_within). The two draws are independent, so the result is exactly categorical, and the
    float32 cumulative sums run over ~sqrt(V) terms, not V (less rounding of small masses).
    Greedy rows (T <= 0) take the first argmax, found block-wise too. Passes over the full
    [..., V] logits: one max, one exp-and-sum per block (a second one for the untempered
    normaliser, skipped at run time when every row has T == 1 or T <= 0); no [..., V]
    intermediate is kept, only the chosen blocks are re-read.
    """
    vocab = logits.shape[-1]
    lead = logits.shape[:-1]
    hot = temperature > 0  # bool [...]
    # 1/T for sampled rows (>= tiny: no inf * 0); 1 for greedy rows (no -inf * 0), unused.
    inv_t = 1.0 / jnp.where(hot, jnp.maximum(temperature, jnp.finfo(jnp.float32).tiny), 1.0)

    block = _block_size(vocab)
    num_blocks = -(-vocab // block)
    pad = num_blocks * block - vocab
    if pad:
        logits_p = jnp.pad(logits, [(0, 0)] * len(lead) + [(0, pad)], constant_values=-jnp.inf)
    else:
        logits_p = logits
    blocks = logits_p.reshape(*lead, num_blocks, block)  # f32 [..., nb, bs]
    block_max = jnp.max(blocks, axis=-1)  # f32 [..., nb]
    peak = jnp.max(block_max, axis=-1)
    peak = jnp.where(jnp.isfinite(peak), peak, 0.0)  # all -inf row: weights 0, not NaN

    def pick(index):  # block index i32 [...] -> its logits f32 [..., bs]
        return jnp.take_along_axis(blocks, index[..., None, None], axis=-2)[..., 0, :]

    def weights(x, scale):  # exp((x - peak) * scale) in [0, 1]; x f32 [..., nb, bs]
        return jnp.exp((x - peak[..., None, None]) * scale[..., None, None])

    # XLA's argmax over V is ~10x slower than a max on CPU: first max block, then inside it.
    greedy_block = jnp.argmax(block_max, axis=-1).astype(jnp.int32)
    greedy = greedy_block * block + jnp.argmax(pick(greedy_block), axis=-1).astype(jnp.int32)

    def shared(_):  # every row at T == 1 (or greedy): the sampling weights are untempered
        mass = jnp.sum(weights(blocks, jnp.ones_like(inv_t)), axis=-1)
        return mass, mass

    def separate(_):
        tempered = jnp.sum(weights(blocks, inv_t), axis=-1)
        return tempered, jnp.sum(weights(blocks, jnp.ones_like(inv_t)), axis=-1)

    untempered = jnp.all((temperature == 1.0) | ~hot)
    block_mass, plain_mass = jax.lax.cond(untempered, shared, separate, None)  # f32 [..., nb]
    logsumexp = peak + jnp.log(jnp.sum(plain_mass, axis=-1))

    chosen_block = _inverse_cdf(block_mass, u_block)  # i32 [...]
    chosen = pick(chosen_block)
    within = _inverse_cdf(jnp.exp((chosen - peak[..., None]) * inv_t[..., None]), u_within)
    sampled = jnp.minimum(chosen_block * block + within, vocab - 1)
    # Belt and braces: a -inf logit is never returned while a finite one exists.
    picked = jnp.take_along_axis(logits, sampled[..., None], axis=-1)[..., 0]
    sampled = jnp.where(picked > -jnp.inf, sampled, greedy)
    return jnp.where(hot, sampled, greedy), logsumexp


def sample_categorical(
    key: jax.Array, logits: jax.Array, temperature: jax.Array | float = 1.0
) -> jax.Array:
    """One draw per position from ``softmax(logits / temperature)``; argmax where T <= 0.

    Costs 2 uniform draws per position (not V Gumbels as Gumbel-max would): a two-level
    inverse CDF over blocks of ~sqrt(V) ids (see `categorical_from_uniforms`). Ids whose
    logit is -inf are never drawn (unless the whole row is -inf; then id 0). The
    distribution is that of ``argmax(logits + T * gumbel)`` up to float32 rounding; the
    draws for a given key differ from it.

    Args:
      key: PRNG key.
      logits: f32 [..., V].
      temperature: f32 broadcastable to ``logits.shape[:-1]`` (traced; 0 = greedy argmax).

    Returns:
      int32 [...] ids in [0, V).
    """
    logits = jnp.asarray(logits).astype(jnp.float32)
    lead = logits.shape[:-1]
    temperature = jnp.broadcast_to(jnp.asarray(temperature, jnp.float32), lead)
    u = flat_random(jax.random.uniform, key, (2, *lead))
    return categorical_from_uniforms(logits, temperature, u[0], u[1])[0]
