"""Finite Scalar Quantization (FSQ; Mentzer et al. 2024, "Finite Scalar Quantization: VQ-VAE
Made Simple") and the latent distance CompACT plans with (CompACT Sec. E and Sec. H, Eq. 3).

FSQ bounds each of D latent channels and rounds it to one of L_d equally spaced levels, so the
codebook is implicit: a code is a point of the grid prod_d {levels of channel d} and its index
is the mixed-radix number whose digits are the per-channel level indices (channel 0 is the
least significant digit). CompACT uses levels (8, 8, 8, 5, 5, 5), i.e. 64,000 codes (~2^16).

Conventions (for levels L_d, half_width_d = L_d // 2):

* codes are f32 in [-1, 1]: ``digit_d / half_width_d - 1`` for digit_d in {0, ..., L_d - 1};
  for even L the grid is asymmetric (L = 8: -1, -0.75, ..., 0.75), for odd L symmetric
  (L = 5: -1, -0.5, 0, 0.5, 1).
* indices are int32 in [0, prod L_d): ``sum_d digit_d * prod_{e<d} L_e``.

`bound` follows the paper's Appendix A formula in its atanh form (as in the widely used
vector-quantize-pytorch port): ``tanh(z + shift) * half_l - offset`` with
``half_l = (L - 1) * (1 + eps) / 2``; the (1 + eps) widening makes the extreme levels
reachable with finite z. The original listing writes ``(1 - eps)`` and ``tan``; both round to
the same L levels.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

DEFAULT_LEVELS: tuple[int, ...] = (8, 8, 8, 5, 5, 5)

_INT32_MAX = 2**31 - 1


def _round_ste(x: jax.Array) -> jax.Array:
    """Round to the nearest integer with a straight-through (identity) gradient."""
    return x + jax.lax.stop_gradient(jnp.round(x) - x)


def _validate_levels(levels: object) -> tuple[int, ...]:
    expected = "a non-empty sequence of ints >= 2, e.g. (8, 8, 8, 5, 5, 5)"
    if isinstance(levels, str | bytes) or not isinstance(levels, Sequence | np.ndarray):
        raise ValueError(f"levels must be {expected}; got {levels!r}")
    levels = list(levels)
    if not levels:
        raise ValueError(f"levels must be {expected}; got an empty sequence")
    for level in levels:
        if isinstance(level, bool | np.bool_) or not isinstance(level, numbers.Integral):
            raise ValueError(f"levels must be {expected}; got element {level!r} in {levels!r}")
        if level < 2:
            raise ValueError(f"levels must be {expected}; got element {level!r} < 2")
    levels = tuple(int(level) for level in levels)
    if math.prod(levels) > _INT32_MAX:
        raise ValueError(
            f"levels must give a codebook that fits int32 indices; prod({levels}) = "
            f"{math.prod(levels)} > {_INT32_MAX}"
        )
    return levels


def _check_last_axis(name: str, x: jax.Array, size: int, what: str) -> None:
    if x.ndim < 1 or x.shape[-1] != size:
        raise ValueError(f"{name} must have shape [..., {size}] ({what}); got {x.shape}")


def _usage_from_counts(counts: jax.Array, size: int) -> dict[str, jax.Array]:
    """Usage metrics of a histogram f32 [..., size] over its last axis -> dict of f32 [...]."""
    total = jnp.sum(counts, axis=-1, keepdims=True)
    p = counts / jnp.maximum(total, 1.0)
    # 0 log 0 = 0; the where keeps the gradient-free log finite.
    entropy = -jnp.sum(jnp.where(p > 0, p * jnp.log(jnp.where(p > 0, p, 1.0)), 0.0), axis=-1)
    return {
        "entropy": entropy,
        "entropy_ratio": entropy / math.log(size),
        "effective_count": jnp.exp(entropy),
        "used_fraction": jnp.sum(counts > 0, axis=-1).astype(jnp.float32) / size,
    }


def codebook_usage(indices: jax.Array, codebook_size: int) -> dict[str, jax.Array]:
    """Empirical codebook usage of a batch of token indices.

    Args:
      indices: int [...] token indices in [0, codebook_size) (any shape; all entries pooled).
        Out-of-range entries are not counted.
      codebook_size: K, static Python int >= 2.

    Returns:
      dict of f32 scalars: ``entropy`` H of the empirical code distribution (nats),
      ``entropy_ratio`` H / log K (1 = uniform over the whole codebook, 0 = one code),
      ``effective_count`` exp(H) (the number of equally used codes with that entropy),
      ``used_fraction`` (number of codes seen at least once) / K.
    """
    if not isinstance(codebook_size, numbers.Integral) or codebook_size < 2:
        raise ValueError(f"codebook_size must be a static int >= 2; got {codebook_size!r}")
    indices = jnp.asarray(indices)
    if not jnp.issubdtype(indices.dtype, jnp.integer):
        raise ValueError(f"indices must be an integer array; got dtype {indices.dtype}")
    flat = indices.reshape(-1).astype(jnp.int32)
    valid = (flat >= 0) & (flat < codebook_size)
    counts = jnp.bincount(
        jnp.where(valid, flat, 0), weights=valid.astype(jnp.float32), length=int(codebook_size)
    )
    return _usage_from_counts(counts, int(codebook_size))


@dataclasses.dataclass(frozen=True)
class FSQ:
    """Finite scalar quantizer with the implicit codebook prod(levels).

    Frozen and hashable, so it can be a static argument of `jax.jit` or a field of a Flax
    module. All methods are pure jnp functions (jittable, vmappable).

    Attributes:
      levels: number of levels per channel, ints >= 2; D = len(levels) channels.
      eps: widening of the bound so that the extreme levels are reachable (paper: 1e-3).
    """

    levels: Sequence[int] = DEFAULT_LEVELS
    eps: float = 1e-3

    def __post_init__(self):
        object.__setattr__(self, "levels", _validate_levels(self.levels))
        if not (isinstance(self.eps, numbers.Real) and 0.0 <= float(self.eps) < 1.0):
            raise ValueError(f"eps must be a float in [0, 1); got {self.eps!r}")

    # -- static facts about the grid ---------------------------------------------------
    @property
    def num_channels(self) -> int:
        """D, the number of code channels."""
        return len(self.levels)

    @property
    def codebook_size(self) -> int:
        """K = prod(levels) (64,000 for the default levels)."""
        return math.prod(self.levels)

    @property
    def _levels_np(self) -> np.ndarray:
        return np.asarray(self.levels, np.int32)  # i32 [D]

    @property
    def _basis(self) -> np.ndarray:
        # Mixed-radix place values: channel 0 is the least significant digit.
        return np.concatenate([[1], np.cumprod(self.levels[:-1])]).astype(np.int32)  # i32 [D]

    @property
    def digit_offsets(self) -> np.ndarray:
        """i32 [D]: where channel d's L_d levels start in a flat sum(levels) vector (the
        factorised world-model head's logits, the digit embedding's rows)."""
        return np.concatenate([[0], np.cumsum(self.levels[:-1])]).astype(np.int32)

    @property
    def _half_width(self) -> np.ndarray:
        return (self._levels_np // 2).astype(np.float32)  # f32 [D]

    @property
    def implicit_codebook(self) -> jax.Array:
        """Every code in index order: f32 [K, D] (row k = indices_to_codes(k))."""
        return self.indices_to_codes(jnp.arange(self.codebook_size, dtype=jnp.int32))

    # -- quantization ------------------------------------------------------------------
    def bound(self, z: jax.Array) -> jax.Array:
        """Squash latents so that rounding yields exactly L levels per channel.

        Args:
          z: f32/bf16 [..., D] unbounded latents.

        Returns:
          f32 [..., D]: ``tanh(z + shift) * half_l - offset`` per channel, in
          (-half_l - offset, half_l - offset); rounds to {-(L//2), ..., (L-1) - L//2}.
        """
        _check_last_axis("z", jnp.asarray(z), self.num_channels, "one value per FSQ channel")
        z = jnp.asarray(z).astype(jnp.float32)
        levels = self._levels_np.astype(np.float64)
        half_l = (levels - 1.0) * (1.0 + self.eps) / 2.0
        offset = np.where(self._levels_np % 2 == 0, 0.5, 0.0)
        shift = np.arctanh(offset / half_l)
        return jnp.tanh(z + shift.astype(np.float32)) * half_l.astype(np.float32) - offset.astype(
            np.float32
        )

    def quantize(self, z: jax.Array) -> jax.Array:
        """Quantize latents to the FSQ grid with a straight-through gradient.

        Computed in float32 whatever the input dtype: in bf16 the bound's outputs near a
        rounding boundary would collapse onto the wrong level.

        Args:
          z: f32/bf16 [..., D] unbounded latents.

        Returns:
          codes f32 [..., D] in [-1, 1], on the grid ``k / (L // 2)``. The gradient w.r.t. z is
          that of ``bound(z) / (L // 2)`` (rounding passes gradients straight through).
        """
        return _round_ste(self.bound(z)) / self._half_width

    def usage_entropy(self, z: jax.Array, *, temperature: float = 1.0) -> jax.Array:
        """Per-position batch usage of the FSQ levels, a differentiable anti-collapse measure.

        Each bounded latent gets a soft assignment over its channel's L levels,
        ``p = softmax(-(bound(z) - level)^2 / temperature)``; averaging p over the batch
        axis gives, for every token position and channel, how the batch spreads over the
        levels. The result is the mean over positions and channels of that distribution's
        entropy divided by log L: 1 when every level is used equally often at every
        position, 0 when the whole batch maps to one level (a collapsed encoder).

        Args:
          z: f32 [B, ..., D] unbounded latents (axis 0 is the batch).
          temperature: softness of the assignment in squared level units.

        Returns:
          f32 [] in [0, 1].
        """
        z = jnp.asarray(z)
        _check_last_axis("z", z, self.num_channels, "one value per FSQ channel")
        bounded = self.bound(z)  # f32 [B, ..., D] in level units
        ratios = []
        for d, levels in enumerate(self.levels):
            centers = jnp.arange(levels, dtype=jnp.float32) - levels // 2  # f32 [L]
            logits = -jnp.square(bounded[..., d, None] - centers) / temperature  # [B, ..., L]
            marginal = jnp.mean(jax.nn.softmax(logits, axis=-1), axis=0)  # f32 [..., L]
            entropy = -jnp.sum(marginal * jnp.log(marginal + 1e-9), axis=-1)
            ratios.append(jnp.mean(entropy) / np.log(levels))
        return jnp.mean(jnp.stack(ratios))

    def codes_to_indices(self, codes: jax.Array) -> jax.Array:
        """Map grid codes to their codebook indices (mixed radix).

        Args:
          codes: f32 [..., D] codes on the FSQ grid (e.g. from `quantize`); off-grid values
            are rounded to the nearest level and clipped to the channel's range.

        Returns:
          int32 [...] indices in [0, codebook_size).
        """
        codes = jnp.asarray(codes)
        _check_last_axis("codes", codes, self.num_channels, "one value per FSQ channel")
        hw = self._half_width
        # round() guards against inexact grids such as L = 6 (codes k / 3).
        digits = jnp.round(codes.astype(jnp.float32) * hw + hw).astype(jnp.int32)
        digits = jnp.clip(digits, 0, self._levels_np - 1)
        return jnp.sum(digits * self._basis, axis=-1, dtype=jnp.int32)

    def indices_to_digits(self, indices: jax.Array) -> jax.Array:
        """Per-channel level digits of indices: int [...] -> int32 [..., D] in [0, L_d)."""
        indices = jnp.asarray(indices)
        if not jnp.issubdtype(indices.dtype, jnp.integer):
            raise ValueError(f"indices must be an integer array; got dtype {indices.dtype}")
        idx = indices.astype(jnp.int32)[..., None]
        return (idx // self._basis) % self._levels_np

    def indices_to_codes(self, indices: jax.Array) -> jax.Array:
        """FSQ^-1: map codebook indices back to their grid codes.

        Args:
          indices: int [...] indices in [0, codebook_size).

        Returns:
          codes f32 [..., D] in [-1, 1].
        """
        hw = self._half_width
        return (self.indices_to_digits(indices).astype(jnp.float32) - hw) / hw

    def encode(self, z: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Quantize and index in one call: z [..., D] -> (codes f32 [..., D], indices i32 [...])."""
        codes = self.quantize(z)
        return codes, self.codes_to_indices(codes)

    # -- latent distance (CompACT Eq. 3) -------------------------------------------------
    def distance(self, idx_a: jax.Array, idx_b: jax.Array, ord: int = 1) -> jax.Array:
        """Distance between token sequences in FSQ code space (CompACT Eq. 3).

        Per token n: ``d_n = || FSQ^-1(a_n) - FSQ^-1(b_n) ||_ord`` over the D code channels
        (ord=1: sum of absolute differences, Eq. 3; ord=2: Euclidean norm, not squared, as the
        public CompACT code uses). The sequence distance is the mean of d_n over the token axis:
        ``distance = (1 / N) sum_n d_n``.

        Args:
          idx_a: int [..., N] token indices.
          idx_b: int [..., N] token indices; leading axes broadcast against idx_a, e.g. a
            population [P, N] against a goal [N] gives [P].
          ord: 1 or 2.

        Returns:
          f32 [...] (the broadcast leading shape); 0 for identical sequences, symmetric.
        """
        if ord not in (1, 2) or isinstance(ord, bool):
            raise ValueError(f"ord must be 1 or 2; got {ord!r}")
        idx_a, idx_b = jnp.asarray(idx_a), jnp.asarray(idx_b)
        for name, idx in (("idx_a", idx_a), ("idx_b", idx_b)):
            if idx.ndim < 1 or not jnp.issubdtype(idx.dtype, jnp.integer):
                raise ValueError(f"{name} must be an integer array [..., N]; got {idx.dtype}")
        if idx_a.shape[-1] != idx_b.shape[-1]:
            raise ValueError(
                f"idx_a and idx_b must have the same number of tokens N on the last axis; got "
                f"{idx_a.shape} and {idx_b.shape}"
            )
        diff = self.indices_to_codes(idx_a) - self.indices_to_codes(idx_b)  # f32 [..., N, D]
        if ord == 1:
            per_token = jnp.sum(jnp.abs(diff), axis=-1)
        else:
            per_token = jnp.sqrt(jnp.sum(jnp.square(diff), axis=-1))
        return jnp.mean(per_token, axis=-1)

    # -- usage metrics -----------------------------------------------------------------
    def codebook_usage(self, indices: jax.Array) -> dict[str, jax.Array]:
        """`codebook_usage(indices, self.codebook_size)`: dict of f32 scalars."""
        return codebook_usage(indices, self.codebook_size)

    def channel_usage(self, indices: jax.Array) -> dict[str, jax.Array]:
        """Usage of each FSQ channel's levels, from the level digits of the indices.

        Args:
          indices: int [...] indices in [0, codebook_size) (all entries pooled).

        Returns:
          dict with the keys of `codebook_usage`, each f32 [D]: channel d's metrics over its
          L_d levels (``entropy_ratio`` = H_d / log L_d, ``used_fraction`` = levels used / L_d).
        """
        digits = self.indices_to_digits(indices).reshape(-1, self.num_channels)  # i32 [M, D]
        per_channel = []
        for d, level in enumerate(self.levels):  # D is static and small
            counts = jnp.bincount(digits[:, d], length=level).astype(jnp.float32)
            per_channel.append(_usage_from_counts(counts, level))
        return {k: jnp.stack([m[k] for m in per_channel]) for k in per_channel[0]}


def distance(
    idx_a: jax.Array,
    idx_b: jax.Array,
    ord: int = 1,
    *,
    levels: Sequence[int] = DEFAULT_LEVELS,
) -> jax.Array:
    """Module-level `FSQ(levels).distance(idx_a, idx_b, ord)` (CompACT Eq. 3); f32 [...]."""
    return FSQ(tuple(levels)).distance(idx_a, idx_b, ord=ord)
