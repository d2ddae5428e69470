"""DDPM on vectors: the squared-cosine schedule, closed-form noising, the epsilon loss and
ancestral sampling, with respaced (strided) sampling for fewer steps.

The action denoiser of CompACT's inverse dynamics model (Sec. F) is a DDPM (Ho et al. 2020)
with the squared-cosine schedule of Nichol & Dhariwal 2021 (improved DDPM, Sec. 3.2), after
Diffusion Policy (Chi et al. 2023). Everything here is a pure function of a `DDPMSchedule`
and an injected noise predictor `eps_fn(x_t, t) -> eps`, so it is tested with an analytic
(perfect) predictor.

Index convention (as diffusers): timesteps t = 0 .. T-1, `alpha_bars[t] = prod_{s<=t}
(1 - betas[s])`, and ``x_t = sqrt(alpha_bars[t]) x0 + sqrt(1 - alpha_bars[t]) eps``; t = 0 is
the least noisy step and t = T-1 is nearly pure noise.

Respacing (improved DDPM, Sec. 4): sampling with S < T steps uses the subsequence
tau_1 < ... < tau_S of the T timesteps (evenly strided, tau_1 = 0, tau_S = T-1) and the
schedule whose alpha_bars are ``alpha_bars[tau]``, i.e. betas ``1 - alpha_bars[tau_i] /
alpha_bars[tau_{i-1}]``; the noise predictor is still called with the original timestep
tau_i, so a model trained with T steps samples with any S <= T without retraining.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

__all__ = ["DDPMSchedule", "cosine_schedule", "loss", "q_sample", "respace", "sample"]

EpsFn = Callable[[jax.Array, jax.Array], jax.Array]  # (x_t f32 [B, ...], t i32 [B]) -> [B, ...]


@struct.dataclass
class DDPMSchedule:
    """A discrete noise schedule of T steps (all f32 [T])."""

    betas: jax.Array  # f32 [T] beta_t, the variance added by forward step t
    alphas: jax.Array  # f32 [T] 1 - beta_t
    alpha_bars: jax.Array  # f32 [T] prod_{s <= t} alpha_s, decreasing in (0, 1)

    @property
    def num_steps(self) -> int:
        """T (static: the arrays' length)."""
        return int(self.betas.shape[0])


def _check_steps(name: str, value, lo: int, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < lo:
        raise ValueError(f"{name} must be an int >= {lo}; got {value!r}")
    if hi is not None and value > hi:
        raise ValueError(f"{name} must be <= {hi} (the schedule's steps); got {value}")
    return int(value)


def cosine_alpha_bar(u: np.ndarray | float, s: float = 0.008) -> np.ndarray:
    """f(u) / f(0) with f(u) = cos^2((u + s) / (1 + s) * pi / 2), u = t / T in [0, 1]."""
    f = lambda v: np.cos((np.asarray(v, np.float64) + s) / (1 + s) * math.pi / 2) ** 2  # noqa: E731
    return f(u) / f(0.0)


def _from_betas(betas: np.ndarray) -> DDPMSchedule:
    betas = np.asarray(betas, np.float64)
    alphas = 1.0 - betas
    alpha_bars = np.cumprod(alphas)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return DDPMSchedule(betas=f32(betas), alphas=f32(alphas), alpha_bars=f32(alpha_bars))


def cosine_schedule(num_steps: int = 1000, *, s: float = 0.008, max_beta: float = 0.999):
    """The squared-cosine schedule (Nichol & Dhariwal 2021, Eq. 17; diffusers
    "squaredcos_cap_v2", the Diffusion Policy default).

    ``beta_t = min(1 - abar(t + 1) / abar(t), max_beta)`` with ``abar(t) = cosine_alpha_bar(t /
    T)``, t = 0 .. T-1, computed in float64 and stored as f32. The cap keeps the last beta
    below 1 (abar(T) = 0), so every alpha_bar is in (0, 1).

    Args:
      num_steps: T (>= 1).
      s: the small offset that keeps beta_0 from being vanishingly small (paper: 0.008).
      max_beta: the cap on each beta (paper: 0.999).

    Returns:
      The `DDPMSchedule` of T steps.
    """
    num_steps = _check_steps("num_steps", num_steps, 1)
    if not 0.0 < max_beta < 1.0:
        raise ValueError(f"max_beta must be in (0, 1); got {max_beta}")
    t = np.arange(num_steps, dtype=np.float64)
    abar = cosine_alpha_bar(t / num_steps, s)
    abar_next = cosine_alpha_bar((t + 1) / num_steps, s)
    return _from_betas(np.minimum(1.0 - abar_next / abar, max_beta))


def respace(schedule: DDPMSchedule, steps: int) -> tuple[DDPMSchedule, np.ndarray]:
    """The S-step schedule over evenly strided timesteps of `schedule` (see module docstring).

    Args:
      schedule: the training schedule of T steps (concrete arrays, not traced).
      steps: S in [1, T]; S = T returns an equal schedule and timesteps 0 .. T-1.

    Returns:
      `(respaced, timesteps)`: the S-step schedule and i32 [S] the original timesteps tau
      (increasing, tau_1 = 0, tau_S = T-1 when S > 1; tau = [T-1] when S = 1).
    """
    betas, timesteps = _respaced_betas(schedule, steps)
    return _from_betas(betas), timesteps


def _respaced_betas(schedule: DDPMSchedule, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """`respace` on the host: (f64 [S] betas, i32 [S] timesteps); numpy only, so it also
    works while the caller is being traced (the schedule itself must be concrete)."""
    num = schedule.num_steps
    steps = _check_steps("steps", steps, 1, num)
    if steps == 1:
        timesteps = np.array([num - 1], np.int64)
    else:
        timesteps = np.unique(np.round(np.linspace(0, num - 1, steps)).astype(np.int64))
    if timesteps.size != steps:  # cannot happen for steps <= T; guards the rounding
        raise ValueError(f"steps: {steps} strided timesteps of {num} are not distinct")
    betas = np.asarray(schedule.betas, np.float64)
    abar = np.cumprod(1.0 - betas)[timesteps]
    prev = np.concatenate([[1.0], abar[:-1]])
    return 1.0 - abar / prev, timesteps.astype(np.int32)


def _bcast(v: jax.Array, x: jax.Array) -> jax.Array:
    """Per-example coefficients [B] -> [B, 1, ..., 1] to broadcast against x [B, ...]."""
    return v.reshape(v.shape + (1,) * (x.ndim - v.ndim))


def q_sample(schedule: DDPMSchedule, x0: jax.Array, t: jax.Array, noise: jax.Array) -> jax.Array:
    """Forward noising in closed form: ``sqrt(abar_t) x0 + sqrt(1 - abar_t) noise``.

    Args:
      schedule: the noise schedule.
      x0: f32 [B, ...] clean samples.
      t: i32 [B] timesteps in [0, T).
      noise: f32 like x0, standard normal.

    Returns:
      x_t, f32 like x0.
    """
    abar = _bcast(schedule.alpha_bars[t], x0)
    return jnp.sqrt(abar) * x0 + jnp.sqrt(1.0 - abar) * noise


def loss(schedule: DDPMSchedule, eps_fn: EpsFn, key: jax.Array, x0: jax.Array) -> jax.Array:
    """The simple epsilon-prediction loss (Ho et al. 2020, Eq. 14): mean over the batch and
    dimensions of ``|eps - eps_fn(x_t, t)|^2`` with t ~ U{0 .. T-1}, eps ~ N(0, I).

    Args:
      schedule: the training schedule.
      eps_fn: the noise predictor `(x_t f32 [B, ...], t i32 [B]) -> f32 [B, ...]`.
      key: PRNG key (draws t and eps).
      x0: f32 [B, ...] clean samples.

    Returns:
      f32 [] the mean squared error.
    """
    k_t, k_eps = jax.random.split(key)
    t = jax.random.randint(k_t, (x0.shape[0],), 0, schedule.num_steps)
    noise = jax.random.normal(k_eps, x0.shape, jnp.float32)
    x_t = q_sample(schedule, x0, t, noise)
    return jnp.mean(jnp.square(eps_fn(x_t, t) - noise))


def sample(
    schedule: DDPMSchedule,
    eps_fn: EpsFn,
    key: jax.Array,
    shape: tuple[int, ...],
    *,
    steps: int | None = None,
    clip: float | None = None,
) -> jax.Array:
    """DDPM ancestral sampling (Ho et al. 2020, Alg. 2) in a `lax.fori_loop`.

    From x ~ N(0, I), for i = S-1 .. 0: predict eps at the original timestep tau_i, form
    ``x0_hat = (x - sqrt(1 - abar_i) eps) / sqrt(abar_i)`` (clipped to [-clip, clip] if
    `clip`), and draw x from the posterior q(x_{i-1} | x_i, x0_hat) (DDPM Eq. 7: mean
    ``c0 x0_hat + c1 x``, variance ``beta_i (1 - abar_{i-1}) / (1 - abar_i)``, zero at i = 0).
    Without clipping this is exactly the eps-form mean ``(x - beta_i / sqrt(1 - abar_i) eps) /
    sqrt(alpha_i)``. With a perfect predictor the last step returns x0 exactly.

    Args:
      schedule: the training schedule of T steps (concrete: respacing is done on the host).
      eps_fn: `(x f32 shape, t i32 [B]) -> f32 shape`, B = shape[0].
      key: PRNG key.
      shape: the samples' shape (static), e.g. (B, A).
      steps: S sampling steps (static) in [1, T]; None = T. S < T samples with the respaced
        schedule.
      clip: clip x0_hat to [-clip, clip] (Diffusion Policy clips normalised actions to 1).

    Returns:
      f32 `shape`, the samples x0.
    """
    shape = tuple(int(d) for d in shape)
    if not shape or any(d < 1 for d in shape):
        raise ValueError(f"shape must be a non-empty tuple of positive sizes; got {shape}")
    if clip is not None and not clip > 0:
        raise ValueError(f"clip must be None or > 0; got {clip}")
    num = schedule.num_steps
    steps = num if steps is None else _check_steps("steps", steps, 1, num)
    try:
        betas, timesteps = _respaced_betas(schedule, steps)
    except jax.errors.TracerArrayConversionError:
        raise ValueError(
            "schedule must be concrete (close over it; do not pass it through jit as an argument)"
        ) from None
    timesteps = jnp.asarray(timesteps)
    # Posterior q(x_{i-1} | x_i, x0) coefficients (DDPM Eq. 7), f32 [S], computed on the host
    # in float64 from the betas: 1 - abar in f32 loses ~3 digits near t = 0 (abar ~ 1 - 4e-5),
    # which would keep the last step's x0 coefficient from being exactly 1.
    abar = np.cumprod(1.0 - betas)
    one_minus = -np.expm1(np.cumsum(np.log1p(-betas)))  # 1 - abar, without cancellation
    abar_prev = np.concatenate([[1.0], abar[:-1]])
    one_minus_prev = np.concatenate([[0.0], one_minus[:-1]])
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    sqrt_abar, sqrt_one_minus = f32(np.sqrt(abar)), f32(np.sqrt(one_minus))
    coef_x0 = f32(np.sqrt(abar_prev) * betas / one_minus)
    coef_xt = f32(np.sqrt(1.0 - betas) * one_minus_prev / one_minus)
    std = f32(np.sqrt(betas * one_minus_prev / one_minus))  # std[0] = 0
    batch = shape[0]
    k_init, k_steps = jax.random.split(key)

    def body(j: int, x: jax.Array) -> jax.Array:
        i = steps - 1 - j
        t = jnp.full((batch,), timesteps[i], jnp.int32)
        eps = eps_fn(x, t)
        x0_hat = (x - sqrt_one_minus[i] * eps) / sqrt_abar[i]
        if clip is not None:
            x0_hat = jnp.clip(x0_hat, -clip, clip)
        z = jax.random.normal(jax.random.fold_in(k_steps, i), shape, jnp.float32)
        return coef_x0[i] * x0_hat + coef_xt[i] * x + std[i] * z

    x = jax.random.normal(k_init, shape, jnp.float32)
    return jax.lax.fori_loop(0, steps, body, x)
