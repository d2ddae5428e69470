"""Masked generative token modelling (MaskGIT; Chang et al. 2022, "MaskGIT: Masked Generative
Image Transformer"), shared by the CompACT decoder and both world models (CompACT Sec. E,
"Masked generative modeling", and Sec. G: mask ratio drawn through the cosine schedule in
training; confidence-based iterative unmasking from a fully masked sequence at inference).

Pieces:

* `mask_schedule`: progress r in [0, 1] -> fraction of tokens still masked.
* Training: `sample_mask_ratio`, `random_mask`, `apply_mask`, `masked_cross_entropy`.
* Inference: `decode`, a `lax.fori_loop` over `DecodeState` that calls an injected
  ``tokens_to_logits(tokens int32 [B, N]) -> f32 [B, N, V]`` (as maskgit's
  ``libml/parallel_decode.py``); `mask_counts` is the per-step unmasking plan it follows.
  An optional ``sample_fn`` replaces the categorical sampler, for heads whose output is not
  one V-way softmax (e.g. the navigation world model's factorised per-FSQ-channel head).
* `sample_categorical` (from `categorical.py`, re-exported here): the default sampler, one
  categorical draw per position at a per-row temperature by a two-level inverse CDF (2
  uniforms per position, not V Gumbels).
* `cfg_logits`: classifier-free guidance on logits.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from wmplan.world_models.categorical import (
    categorical_from_uniforms,
    flat_random,
    sample_categorical,  # noqa: F401  (re-exported: the default sampler of `decode`)
)

SCHEDULES: tuple[str, ...] = ("cosine", "linear", "sqrt", "square")

TokensToLogits = Callable[[jax.Array], jax.Array]  # int32 [B, N] -> f32 [B, N, V]
# (key, tokens_to_logits output, temperature f32 [B]) -> (sampled int32 [B, N], logp f32 [B, N])
SampleFn = Callable[[jax.Array, Any, jax.Array], tuple[jax.Array, jax.Array]]


# -- input checks shared by the world models -------------------------------------------------
def check_token_ids(name: str, x, high: int, what: str = "token ids") -> None:
    """Raise ValueError naming `name` unless every id of `x` lies in [0, high).

    Checked only on concrete arrays (on the host, so it also works for a concrete array closed
    over inside a trace); traced values pass unchecked: no device->host sync inside jit.
    """
    if isinstance(x, jax.core.Tracer) or not getattr(x, "size", 0):
        return
    values = np.asarray(x)
    lo, hi = int(values.min()), int(values.max())
    if lo < 0 or hi >= high:
        raise ValueError(f"{name} must hold {what} in [0, {high}); got values in [{lo}, {hi}]")


# -- schedules ------------------------------------------------------------------------------
def mask_schedule(ratio: jax.Array | float, method: str = "cosine") -> jax.Array:
    """Masked fraction after progress `ratio` (MaskGIT's gamma; 1 at r=0, 0 at r=1).

    Args:
      ratio: f32 [...] progress r, clipped to [0, 1].
      method: "cosine" cos(pi/2 r) (MaskGIT and CompACT), "linear" 1 - r,
        "square" 1 - r^2, "sqrt" 1 - sqrt(r).

    Returns:
      f32 [...] in [0, 1], non-increasing in r.
    """
    r = jnp.clip(jnp.asarray(ratio, jnp.float32), 0.0, 1.0)
    if method == "cosine":
        return jnp.cos(0.5 * math.pi * r)
    if method == "linear":
        return 1.0 - r
    if method == "square":
        return 1.0 - r**2
    if method == "sqrt":
        return 1.0 - jnp.sqrt(r)
    raise ValueError(f"method must be one of {SCHEDULES}; got {method!r}")


def _next_mask_count(
    num_initial: jax.Array, prev: jax.Array, step: jax.Array | int, num_steps: int, method: str
) -> jax.Array:
    """Tokens left masked after 0-based `step`: int32 [...] from int32 [...] counts."""
    ratio = (jnp.asarray(step, jnp.float32) + 1.0) / num_steps
    scheduled = jnp.floor(num_initial.astype(jnp.float32) * mask_schedule(ratio, method))
    # Before the last step keep >= 1 masked (MaskGIT), but always commit >= 1 new token.
    is_last = jnp.asarray(step) >= num_steps - 1
    count = jnp.maximum(scheduled.astype(jnp.int32), jnp.where(is_last, 0, 1))
    count = jnp.maximum(jnp.minimum(count, prev - 1), 0)
    return jnp.where(is_last, 0, count).astype(jnp.int32)


def mask_counts(num_tokens: int | jax.Array, num_steps: int, method: str = "cosine") -> jax.Array:
    """How many tokens `decode` leaves masked after each step.

    With U = num_tokens initially masked and T = num_steps, the count after step t (0-based) is
    ``n_t = max(0, min(n_{t-1} - 1, max(1, floor(U * schedule((t + 1) / T)))))`` for t < T - 1,
    with n_{-1} = U, and n_{T-1} = 0: the schedule, but at least one token committed per step,
    at least one kept masked until the last step, none left after it. If T > U the tokens run
    out early and the remaining steps change nothing.

    Args:
      num_tokens: int or int32 [...] number of initially masked tokens U.
      num_steps: T, static int >= 1.
      method: schedule name (see `mask_schedule`).

    Returns:
      int32 [..., T] masked counts after each step (strictly decreasing while positive).
    """
    _check_num_steps(num_steps)
    mask_schedule(0.0, method)  # validates the name
    u = jnp.asarray(num_tokens, jnp.int32)

    def body(prev, step):
        n = _next_mask_count(u, prev, step, num_steps, method)
        return n, n

    _, counts = jax.lax.scan(body, u, jnp.arange(num_steps))  # int32 [T, ...]
    return jnp.moveaxis(counts, 0, -1)


def _check_num_steps(num_steps: int) -> None:
    if isinstance(num_steps, bool) or not isinstance(num_steps, numbers.Integral) or num_steps < 1:
        raise ValueError(f"num_steps must be a static int >= 1; got {num_steps!r}")


# -- training masks -------------------------------------------------------------------------
def sample_mask_ratio(
    key: jax.Array, shape: tuple[int, ...] = (), method: str = "cosine"
) -> jax.Array:
    """Mask ratios for training, as MaskGIT trains: r ~ U[0, 1), ratio = schedule(r).

    Args:
      key: PRNG key.
      shape: shape of the ratios, e.g. (B,) for one ratio per sequence.
      method: schedule name; with "cosine" (and "linear") the ratio lies in (0, 1].

    Returns:
      f32 `shape` mask ratios.
    """
    return mask_schedule(flat_random(jax.random.uniform, key, tuple(shape)), method)


def random_mask(key: jax.Array, shape: tuple[int, ...], ratio: jax.Array | float) -> jax.Array:
    """Mask a uniformly random subset of exactly ``clip(ceil(ratio * N), 1, N)`` tokens per row.

    The count is computed in float32 (so e.g. ratio 0.5 with N = 8 masks 4, ratio 0.51 masks
    5); at least one token is always masked, so every training row has a loss term.

    Args:
      key: PRNG key.
      shape: (..., N), e.g. (B, N).
      ratio: f32 broadcastable to shape[:-1], e.g. [B] from `sample_mask_ratio`.

    Returns:
      bool `shape`, True where masked.
    """
    shape = tuple(shape)
    if len(shape) < 1 or shape[-1] < 1:
        raise ValueError(f"shape must be (..., N) with N >= 1; got {shape}")
    n = shape[-1]
    ratio = jnp.broadcast_to(jnp.asarray(ratio, jnp.float32), shape[:-1])
    count = jnp.clip(jnp.ceil(ratio * n), 1, n).astype(jnp.int32)  # i32 [...]
    scores = flat_random(jax.random.uniform, key, shape)
    rank = jnp.argsort(jnp.argsort(scores, axis=-1), axis=-1)  # i32 shape, a permutation
    return rank < count[..., None]


def apply_mask(tokens: jax.Array, mask: jax.Array, mask_id: int) -> jax.Array:
    """Replace masked positions by `mask_id`: int [..., N], bool [..., N] -> int [..., N]."""
    tokens = jnp.asarray(tokens)
    return jnp.where(mask, jnp.asarray(mask_id, tokens.dtype), tokens)


def masked_cross_entropy(
    logits: jax.Array, targets: jax.Array, mask: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Cross-entropy and accuracy over masked positions only (the MaskGIT loss).

    Both are averaged over all masked positions of the batch pooled together (not per row),
    in float32; with no masked position both are 0 (and the gradient is 0), never NaN.

    Args:
      logits: f32/bf16 [..., N, V].
      targets: int [..., N] true tokens in [0, V).
      mask: bool [..., N], True where the loss counts (the masked inputs).

    Returns:
      (loss f32 [], accuracy f32 []): mean negative log-likelihood in nats, and the fraction
      of masked positions whose argmax equals the target.
    """
    logits = jnp.asarray(logits)
    if logits.ndim < 2 or logits.shape[:-1] != jnp.shape(targets):
        raise ValueError(
            f"logits must have shape [..., N, V] matching targets [..., N]; got logits "
            f"{logits.shape} and targets {jnp.shape(targets)}"
        )
    if jnp.shape(mask) != jnp.shape(targets):
        raise ValueError(
            f"mask must have the shape of targets {jnp.shape(targets)}; got {jnp.shape(mask)}"
        )
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    targets = jnp.asarray(targets).astype(jnp.int32)
    nll = -jnp.take_along_axis(logp, targets[..., None], axis=-1)[..., 0]  # f32 [..., N]
    weight = jnp.asarray(mask).astype(jnp.float32)
    denom = jnp.maximum(jnp.sum(weight), 1.0)
    loss = jnp.sum(nll * weight) / denom
    correct = (jnp.argmax(logits, axis=-1) == targets).astype(jnp.float32)
    return loss, jnp.sum(correct * weight) / denom


def cfg_logits(
    cond_logits: jax.Array, uncond_logits: jax.Array, scale: jax.Array | float
) -> jax.Array:
    """Classifier-free guidance: ``uncond + scale * (cond - uncond)`` (scale 1 = conditional).

    Args:
      cond_logits, uncond_logits: f32 [..., V] (same shape).
      scale: f32 scalar or broadcastable to the logits (traced; sweeps do not recompile).

    Returns:
      f32 [..., V] guided logits.
    """
    return uncond_logits + scale * (cond_logits - uncond_logits)


# -- iterative decoding ---------------------------------------------------------------------
@struct.dataclass
class DecodeState:
    """Loop state of `decode` (one `lax.fori_loop` iteration per decoding step)."""

    tokens: jax.Array  # int32 [B, N]  current tokens; mask_id where still masked
    confidence: jax.Array  # f32 [B, N]  confidence of the last step's samples; +inf on tokens
    #                        that were already known before that step
    num_masked: jax.Array  # int32 [B]  tokens still masked (== sum(tokens == mask_id, -1))
    step: jax.Array  # int32 []  decoding steps done


def _rank(x: jax.Array) -> jax.Array:
    """Ascending rank of each entry along the last axis (a permutation of 0..N-1)."""
    return jnp.argsort(jnp.argsort(x, axis=-1), axis=-1)


def decode(
    key: jax.Array,
    tokens_to_logits: TokensToLogits,
    init_tokens: jax.Array,
    *,
    mask_id: int,
    num_steps: int,
    temperature: float | jax.Array = 1.0,
    method: str = "cosine",
    choice_temperature: float | jax.Array = 4.5,
    return_state: bool = False,
    sample_fn: SampleFn | None = None,
) -> jax.Array | tuple[jax.Array, DecodeState]:
    """Confidence-based parallel decoding (MaskGIT Sec. 3.2).

    Each step t = 0..T-1: ``logits = tokens_to_logits(tokens)``; sample every position
    from ``softmax(logits / temperature)`` (`sample_categorical`: argmax at 0; the law of
    Gumbel-max ``argmax(logits + temperature * g)`` at 2 uniforms per position instead of V
    Gumbels); the confidence of a newly sampled token is its log-probability under the
    untempered logits plus ``choice_temperature * (1 - (t + 1) / T) * g'`` (fresh Gumbel
    noise, annealed to 0 as in maskgit's code); already-known tokens get +inf; then the
    ``mask_counts(U, T, method)[t]`` least confident positions (U = initially masked count of
    the row) are re-masked. Tokens not equal to `mask_id` in `init_tokens` are never changed,
    and after the last step no `mask_id` remains.

    If ``0 <= mask_id < V`` the logit of `mask_id` is set to -inf before sampling, so the
    model can never emit the mask token.

    Runs under `jax.jit` (one `lax.fori_loop`); `tokens_to_logits` may close over traced
    values, e.g. attention keys/values of the history computed once outside the loop.

    Args:
      key: PRNG key.
      tokens_to_logits: int32 [B, N] -> f32 [B, N, V].
      init_tokens: int [B, N]: `mask_id` where unknown (all masked = unconditional), known
        tokens elsewhere.
      mask_id: static int id of the mask token.
      num_steps: T, static int >= 1.
      temperature: sampling temperature, f32 scalar or [B] (traced; 0 = greedy argmax).
      method: schedule name (static; see `mask_schedule`).
      choice_temperature: scale of the Gumbel noise on confidences, f32 scalar or [B]
        (traced; MaskGIT's default 4.5).
      return_state: also return the final `DecodeState` (static).
      sample_fn: optional custom sampler (static callable), ``sample_fn(key, out,
        temperature f32 [B]) -> (sampled int32 [B, N], logp f32 [B, N])``, where ``out`` is
        whatever `tokens_to_logits` returns (any pytree), ``sampled`` are draws at that
        temperature and ``logp`` their untempered log-probabilities (the confidence before
        the annealed Gumbel noise). It must never return `mask_id`. None (default) is the
        categorical sampler described above, with `tokens_to_logits` returning [B, N, V].

    Returns:
      tokens int32 [B, N]; with return_state, (tokens, final DecodeState).
    """
    _check_num_steps(num_steps)
    mask_schedule(0.0, method)  # validates the name
    if isinstance(mask_id, bool) or not isinstance(mask_id, numbers.Integral):
        raise ValueError(f"mask_id must be a static int; got {mask_id!r}")
    init_tokens = jnp.asarray(init_tokens)
    if init_tokens.ndim != 2 or not jnp.issubdtype(init_tokens.dtype, jnp.integer):
        raise ValueError(
            f"init_tokens must be an integer array [B, N]; got {init_tokens.dtype} "
            f"{init_tokens.shape}"
        )
    init_tokens = init_tokens.astype(jnp.int32)
    batch, num_tokens = init_tokens.shape

    def per_row(name: str, value: jax.Array | float) -> jax.Array:
        value = jnp.asarray(value, jnp.float32)
        if value.ndim == 0:
            return jnp.broadcast_to(value, (batch,))
        if value.shape != (batch,):
            raise ValueError(
                f"{name} must be a scalar or have shape [B] = ({batch},); got {value.shape}"
            )
        return value

    temperature = per_row("temperature", temperature)  # f32 [B]
    choice_temperature = per_row("choice_temperature", choice_temperature)  # f32 [B]
    num_initial = jnp.sum(init_tokens == mask_id, axis=-1).astype(jnp.int32)  # i32 [B]

    # One key per step, split once: every threefry call site costs compile time on CPU.
    step_keys = jax.random.split(key, num_steps)

    def categorical(step: jax.Array, state: DecodeState, unknown: jax.Array):
        """-> sampled i32 [B, N] (known tokens kept), logp f32 [B, N], noise f32 [B, N]."""
        logits = jnp.asarray(tokens_to_logits(state.tokens)).astype(jnp.float32)
        if logits.ndim != 3 or logits.shape[:2] != (batch, num_tokens):
            raise ValueError(
                f"tokens_to_logits must map tokens [B, N] = [{batch}, {num_tokens}] to "
                f"logits [B, N, V]; got {logits.shape}"
            )
        vocab = logits.shape[-1]
        if 0 <= mask_id < vocab:
            logits = logits.at[..., mask_id].set(-jnp.inf)

        # O(B N) noise, one threefry call: two uniforms for the sample, one for the Gumbel
        # noise of the confidence (as jax.random.gumbel: -log(-log(u)), u in [tiny, 1)).
        u = flat_random(
            partial(jax.random.uniform, minval=jnp.finfo(jnp.float32).tiny, maxval=1.0),
            step_keys[step],
            (3, batch, num_tokens),
        )
        temp = jnp.broadcast_to(temperature[:, None], (batch, num_tokens))
        sampled, logsumexp = categorical_from_uniforms(logits, temp, u[0], u[1])
        sampled = jnp.where(unknown, sampled, state.tokens)  # i32 [B, N]

        safe = jnp.clip(sampled, 0, vocab - 1)  # known ids may lie outside [0, V)
        picked = jnp.take_along_axis(logits, safe[..., None], axis=-1)[..., 0]  # f32 [B, N]
        logp = picked - logsumexp  # log_softmax at the sample only, not [B, N, V]
        return sampled, logp, -jnp.log(-jnp.log(u[2]))

    def custom(step: jax.Array, state: DecodeState, unknown: jax.Array):
        """The same triple from `sample_fn`, with its own key for the confidence noise."""
        key_sample, key_noise = jax.random.split(step_keys[step])
        sampled, logp = sample_fn(key_sample, tokens_to_logits(state.tokens), temperature)
        if jnp.shape(sampled) != (batch, num_tokens) or jnp.shape(logp) != (batch, num_tokens):
            raise ValueError(
                f"sample_fn must return (sampled, logp) of shape [B, N] = [{batch}, "
                f"{num_tokens}]; got {jnp.shape(sampled)} and {jnp.shape(logp)}"
            )
        sampled = jnp.where(unknown, jnp.asarray(sampled).astype(jnp.int32), state.tokens)
        noise = flat_random(jax.random.gumbel, key_noise, (batch, num_tokens))
        return sampled, jnp.asarray(logp).astype(jnp.float32), noise

    def body(step: jax.Array, state: DecodeState) -> DecodeState:
        unknown = state.tokens == mask_id  # bool [B, N]
        sample = categorical if sample_fn is None else custom
        sampled, logp, noise = sample(step, state, unknown)  # i32, f32, f32 [B, N]
        ratio = (step.astype(jnp.float32) + 1.0) / num_steps
        noise_scale = choice_temperature * (1.0 - ratio)  # f32 [B]
        confidence = logp + noise_scale[:, None] * noise
        # A NaN (all-(-inf) logits row) must not sort above the known tokens' +inf.
        confidence = jnp.where(jnp.isnan(confidence), -jnp.inf, confidence)
        confidence = jnp.where(unknown, confidence, jnp.inf)

        num_masked = _next_mask_count(num_initial, state.num_masked, step, num_steps, method)
        # num_masked < number of unknown positions, and those are the only finite confidences,
        # so only newly sampled tokens are ever re-masked.
        remask = _rank(confidence) < num_masked[:, None]
        tokens = jnp.where(remask, mask_id, sampled).astype(jnp.int32)
        return DecodeState(
            tokens=tokens, confidence=confidence, num_masked=num_masked, step=step + 1
        )

    init_state = DecodeState(
        tokens=init_tokens,
        confidence=jnp.where(init_tokens == mask_id, -jnp.inf, jnp.inf),
        num_masked=num_initial,
        step=jnp.zeros((), jnp.int32),
    )
    state = jax.lax.fori_loop(0, num_steps, body, init_state)
    return (state.tokens, state) if return_state else state.tokens
