"""Input embeddings of FSQ token ids, shared by the world models and the IDM.

An FSQ id is the mixed-radix number of its D digits (`wmplan.tokenizers.fsq`), so the
vocabulary has structure a plain lookup table ignores. Two embeddings (`token_embed`):

* "table": one learned row per id (`nn.Embed` over V + `extra` ids). Every code is learned
  on its own, so a code seen a few times in training gets a barely trained row: CompACT's
  64,000 codes at 16 tokens a frame are ~8 occurrences each in 30k frames.
* "digits": the sum of one learned row per (channel, level), ``sum_d E[offset_d + digit_d]``:
  sum(levels) rows (39 for (8, 8, 8, 5, 5, 5), 23 for the target tokenizer's (8, 5, 5, 5)).
  Codes that share digits share rows, so a code never seen in training still gets the
  embedding of its channels' values; the input counterpart of the factorised output head
  (`wmplan.world_models.fsq_head`). `extra` ids >= V (the world models' mask id) get their
  own rows.

Both are called as ``embed(ids)``: ids i32 [...] in [0, V + extra) -> dtype [..., C]. The
"table" kind is `nn.Embed` itself, so checkpoints of models trained before this option
restore unchanged.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from wmplan.tokenizers.fsq import FSQ

TOKEN_EMBEDS = ("table", "digits")
_init = nn.initializers.normal(stddev=0.02)


def check_token_embed(owner: str, kind: Any, levels: Any, vocab_size: int) -> None:
    """Raises ValueError naming ``{owner}.token_embed`` / ``{owner}.levels`` when `kind` is
    not one of TOKEN_EMBEDS or, for "digits", when prod(levels) != vocab_size."""
    if kind not in TOKEN_EMBEDS:
        raise ValueError(f"{owner}.token_embed must be one of {TOKEN_EMBEDS}; got {kind!r}")
    if kind != "digits":
        return
    if levels is None:
        raise ValueError(f"{owner}.levels must be given for token_embed='digits'")
    try:
        fsq = FSQ(tuple(levels))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{owner}.levels: {e}") from None
    if fsq.codebook_size != vocab_size:
        raise ValueError(
            f"{owner}.levels must satisfy prod(levels) == vocab_size for token_embed='digits'; "
            f"got prod({fsq.levels}) = {fsq.codebook_size}, vocab_size {vocab_size}"
        )


class DigitEmbed(nn.Module):
    """ids i32 [...] in [0, prod(levels) + extra) -> sum of per-(channel, level) rows
    `dtype` [..., features]; ids >= prod(levels) take row ``id - prod(levels)`` of `extra`."""

    levels: tuple[int, ...]
    features: int
    extra: int = 0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, ids: jax.Array) -> jax.Array:
        fsq = FSQ(tuple(self.levels))
        vocab = fsq.codebook_size
        table = self.param("digits", _init, (sum(fsq.levels), self.features), jnp.float32)
        ids = jnp.asarray(ids, jnp.int32)
        digits = fsq.indices_to_digits(jnp.minimum(ids, vocab - 1))  # i32 [..., D]
        x = jnp.take(table, digits + fsq.digit_offsets, axis=0).sum(axis=-2)  # f32 [..., C]
        if self.extra:
            special = self.param("extra", _init, (self.extra, self.features), jnp.float32)
            rows = jnp.take(special, jnp.clip(ids - vocab, 0, self.extra - 1), axis=0)
            x = jnp.where((ids >= vocab)[..., None], rows, x)
        return x.astype(self.dtype)


def token_embedding(
    kind: str,
    vocab_size: int,
    features: int,
    *,
    levels: tuple[int, ...] | None = None,
    extra: int = 0,
    dtype: Any = jnp.float32,
    name: str | None = None,
) -> nn.Module:
    """The embedding module of `kind` ("table" | "digits") over ``vocab_size + extra`` ids."""
    check_token_embed("token_embedding", kind, levels, vocab_size)
    if kind == "table":
        return nn.Embed(vocab_size + extra, features, embedding_init=_init, dtype=dtype, name=name)
    return DigitEmbed(tuple(levels), features, extra=extra, dtype=dtype, name=name)
