"""Output heads of the token world models over an FSQ vocabulary (CompACT Sec. G; FSQ:
Mentzer et al. 2024), shared by the navigation and manipulation world models.

A token id of an FSQ codebook with levels (L_1, ..., L_D) is the mixed-radix number of its D
digits (`FSQ.indices_to_digits`), V = prod(L_d). Two heads map a position's features to a
distribution over the V ids:

* "full": one Dense to V logits, the exact V-way softmax (64,000 ids for CompACT's
  (8, 8, 8, 5, 5, 5)); the network's output is the logits f32 [..., V].
* "factorized": one softmax per FSQ channel, sum(L_d) logits (39 for CompACT's levels) and
  log p(token) = sum_d log p_d(digit_d); the channels are independent given the features.
  The flat network output f32 [..., sum(L_d)] is gathered into padded per-channel logits
  f32 [..., D, Lmax] (channel d's levels in [..., d, :L_d], the padding at `NEG`).

`OutputHead` holds the static tables of one head and the head-dependent pieces a world model
needs: `out_dim` (the network's output width), `logits` (network output -> the head's logits),
`log_probs` (joint log-probabilities f32 [..., V], either head), `token_log_prob`,
`cross_entropy` (the masked MaskGIT loss and accuracy) and `sample_fn` (the sampler
`maskgit.decode` takes; None = its categorical sampler). `check_config` validates a config's
`head` / `levels` / `vocab_size` fields for either world model's config class.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wmplan.tokenizers.fsq import FSQ
from wmplan.world_models import maskgit

HEADS = ("full", "factorized")
NEG = -1e9  # logit of the padding levels of the factorised head (finite: no 0 * inf NaNs)


def check_config(owner: str, head: Any, levels: Any, vocab_size: int) -> tuple[int, ...]:
    """Validates the head fields of config class `owner` ("NavConfig", "ManipConfig").

    Args:
      owner: the config class name, used in the error messages (``f"{owner}.head ..."``).
      head: one of `HEADS`.
      levels: FSQ levels of the tokens (any levels `FSQ` accepts; for "factorized" their
        product must be `vocab_size`).
      vocab_size: V.

    Returns:
      The levels as `FSQ` normalises them (a tuple of ints), to store on the config.

    Raises:
      ValueError: naming ``{owner}.head`` or ``{owner}.levels``.
    """
    if head not in HEADS:
        raise ValueError(f"{owner}.head must be one of {HEADS}; got {head!r}")
    try:
        fsq = FSQ(tuple(levels))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{owner}.levels: {e}") from None
    if head == "factorized" and fsq.codebook_size != vocab_size:
        raise ValueError(
            f"{owner}.levels must satisfy prod(levels) == vocab_size for the factorized "
            f"head; got prod({fsq.levels}) = {fsq.codebook_size}, vocab_size "
            f"{vocab_size}"
        )
    return fsq.levels


class OutputHead:
    """One output head ("full" or "factorized") over the FSQ vocabulary of `levels`.

    Shapes: V = `vocab_size`, D = len(levels), Lmax = max(levels); `...` is any leading shape
    (e.g. [B, N] or [B, H, N]). The logits of the head are f32 [..., V] ("full") or the
    per-channel f32 [..., D, Lmax] ("factorized", padding at `NEG`). Static tables only (host
    numpy): an `OutputHead` is not a pytree and holds no arrays of the model.
    """

    def __init__(self, kind: str, levels: tuple[int, ...], vocab_size: int):
        if kind not in HEADS:
            raise ValueError(f"head must be one of {HEADS}; got {kind!r}")
        self.kind = kind
        self.vocab_size = vocab_size
        self.fsq = FSQ(levels)
        levels = np.asarray(self.fsq.levels)
        # Flat sum(levels) head outputs -> padded [D, Lmax] (static gather tables).
        lmax = int(levels.max())
        offsets = self.fsq.digit_offsets  # i32 [D]
        level_idx = np.arange(lmax)[None, :]
        self._valid = level_idx < levels[:, None]  # bool [D, Lmax]
        self._gather = np.where(self._valid, offsets[:, None] + level_idx, 0)  # i32 [D, Lmax]
        self._basis = np.concatenate([[1], np.cumprod(levels[:-1])]).astype(np.int32)  # [D]
        self._flat_dim = int(levels.sum())

    @property
    def factorized(self) -> bool:
        return self.kind == "factorized"

    @property
    def out_dim(self) -> int:
        """Width of the network's output layer: V ("full") or sum(levels) ("factorized")."""
        return self._flat_dim if self.factorized else self.vocab_size

    def logits(self, out: jax.Array) -> jax.Array:
        """Network output f32 [..., out_dim] -> the head's logits (see the class docstring)."""
        return self.channel_logits(out) if self.factorized else out

    def channel_logits(self, flat: jax.Array) -> jax.Array:
        """f32 [..., sum(levels)] -> padded per-channel logits f32 [..., D, Lmax]."""
        return jnp.where(self._valid, flat[..., self._gather], NEG)

    def log_probs(self, logits: jax.Array) -> jax.Array:
        """Joint log-probabilities f32 [..., V] from the head's logits.

        For the factorised head, log p(token) = sum_d log_softmax(channel d)[digit_d].
        Materialises V per token: meant for small V, tests and analysis, not the planner.
        """
        if not self.factorized:
            return jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
        logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)  # [..., D, Lmax]
        digits = self.fsq.indices_to_digits(jnp.arange(self.vocab_size))  # i32 [V, D]
        channels = jnp.arange(self.fsq.num_channels)
        return jnp.sum(logp[..., channels, digits], axis=-1)  # [..., V]

    def token_log_prob(self, logits: jax.Array, tokens: jax.Array) -> jax.Array:
        """log p(tokens) f32 [...] from the head's logits and tokens int [...] in [0, V),
        without materialising V for the factorised head."""
        logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
        tokens = jnp.asarray(tokens).astype(jnp.int32)
        if not self.factorized:
            return jnp.take_along_axis(logp, tokens[..., None], axis=-1)[..., 0]
        digits = self.fsq.indices_to_digits(tokens)  # i32 [..., D]
        return jnp.sum(jnp.take_along_axis(logp, digits[..., None], axis=-1)[..., 0], axis=-1)

    def cross_entropy(
        self, logits: jax.Array, targets: jax.Array, mask: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        """(loss f32 [], accuracy f32 []) over the masked positions, token-level for both heads.

        Args:
          logits: the head's logits for targets [...].
          targets: int [...] true tokens in [0, V).
          mask: bool [...], True where the loss counts.

        Returns:
          Mean NLL in nats per masked token and the fraction of masked tokens predicted right
          (the argmax; for the factorised head, every channel's argmax), both pooled over the
          batch (`maskgit.masked_cross_entropy` for the full head); 0 with no masked token.
        """
        if not self.factorized:
            return maskgit.masked_cross_entropy(logits, targets, mask)
        nll = -self.token_log_prob(logits, targets)  # f32 [...]
        digits = self.fsq.indices_to_digits(targets)  # i32 [..., D]
        correct = jnp.all(jnp.argmax(logits, axis=-1) == digits, axis=-1)  # bool [...]
        weight = mask.astype(jnp.float32)
        denom = jnp.maximum(jnp.sum(weight), 1.0)
        return jnp.sum(nll * weight) / denom, jnp.sum(correct * weight) / denom

    def sample_factorized(
        self, key: jax.Array, logits: jax.Array, temperature: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        """`maskgit.decode` sampler: per-channel logits f32 [B, N, D, Lmax], temperature f32
        [B] -> (tokens i32 [B, N], log p(tokens) f32 [B, N]); the channels are independent
        given the inputs, so sampling each (Gumbel-max at the temperature) samples the joint."""
        gumbel = jax.random.gumbel(key, (logits.size,)).reshape(logits.shape)
        digits = jnp.argmax(logits + temperature[:, None, None, None] * gumbel, axis=-1)
        tokens = jnp.sum(digits.astype(jnp.int32) * self._basis, axis=-1)
        return tokens, self.token_log_prob(logits, tokens)

    @property
    def sample_fn(self) -> maskgit.SampleFn | None:
        """The `sample_fn` of `maskgit.decode`: None (its categorical sampler) for the full
        head, `sample_factorized` for the factorised one."""
        return self.sample_factorized if self.factorized else None
