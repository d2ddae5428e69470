"""DDPM: the squared-cosine schedule's values, closed-form noising against the forward chain,
respacing, and sampling with a perfect noise predictor (which must return x0)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmplan.policies import ddpm

_T, _B, _A = 1000, 4, 3


@pytest.fixture(scope="module")
def schedule():
    return ddpm.cosine_schedule(_T)


def test_cosine_schedule_matches_the_squared_cosine_formula(schedule):
    abar = np.asarray(schedule.alpha_bars, np.float64)
    assert schedule.num_steps == _T
    assert schedule.betas.dtype == jnp.float32 and schedule.betas.shape == (_T,)
    assert np.all(abar > 0) and np.all(abar < 1)
    assert np.all(np.diff(abar) < 0)
    np.testing.assert_allclose(schedule.alphas, 1.0 - np.asarray(schedule.betas), atol=1e-7)
    np.testing.assert_allclose(abar, np.cumprod(np.asarray(schedule.alphas, np.float64)), 1e-5)
    # alpha_bar_t = f((t + 1) / T) / f(0), f(u) = cos^2((u + s) / (1 + s) pi / 2), s = 0.008
    # (t = 0 is the first noising step); the cap (beta <= 0.999) only binds at t = T - 1.
    f = lambda u: math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    for t in (0, 99, 499, 899, 998):
        assert abar[t] == pytest.approx(f((t + 1) / _T) / f(0.0), rel=1e-4)
    assert abar[499] == pytest.approx(0.4938, abs=1e-3)  # ~ cos^2(pi / 4) near the middle
    betas = np.asarray(schedule.betas)
    assert betas[-1] == pytest.approx(0.999) and np.all(betas <= 0.999 + 1e-7)
    assert np.all(np.diff(betas) > 0)  # beta grows monotonically


def test_q_sample_matches_the_forward_chain(schedule):
    # Iterating x_t = sqrt(alpha_t) x_{t-1} + sqrt(beta_t) z from x0 gives, exactly in
    # distribution, sqrt(abar_t) x0 + sqrt(1 - abar_t) eps: check mean and std over 10k chains.
    x0 = jnp.array([1.5, -0.5, 0.0])
    t_end, chains = 150, 10_000

    def step(x, inp):
        beta, key = inp
        z = jax.random.normal(key, x.shape)
        return jnp.sqrt(1.0 - beta) * x + jnp.sqrt(beta) * z, None

    keys = jax.random.split(jax.random.key(0), t_end + 1)
    x, _ = jax.lax.scan(
        step, jnp.broadcast_to(x0, (chains, 3)), (schedule.betas[: t_end + 1], keys)
    )
    abar = float(schedule.alpha_bars[t_end])
    noise = jax.random.normal(jax.random.key(1), (chains, 3))
    closed = ddpm.q_sample(
        schedule, jnp.broadcast_to(x0, (chains, 3)), jnp.full((chains,), t_end), noise
    )
    for sample in (x, closed):
        np.testing.assert_allclose(sample.mean(0), math.sqrt(abar) * x0, atol=0.03)
        np.testing.assert_allclose(sample.std(0), math.sqrt(1 - abar), atol=0.02)
    # And exactly, for given noise: the closed form's coefficients.
    t = jnp.array([0, 10, 500, _T - 1])
    x0b, eps = jnp.ones((4, 2)), jnp.full((4, 2), 2.0)
    abar_t = np.asarray(schedule.alpha_bars)[t][:, None]
    want = np.broadcast_to(np.sqrt(abar_t) * 1.0 + np.sqrt(1.0 - abar_t) * 2.0, (4, 2))
    np.testing.assert_allclose(ddpm.q_sample(schedule, x0b, t, eps), want, rtol=1e-5)


def test_respace_keeps_alpha_bars_on_the_strided_timesteps(schedule):
    sched, tau = ddpm.respace(schedule, 50)
    assert tau.shape == (50,) and tau[0] == 0 and tau[-1] == _T - 1 and np.all(np.diff(tau) > 0)
    np.testing.assert_allclose(sched.alpha_bars, np.asarray(schedule.alpha_bars)[tau], rtol=1e-4)
    full, tau_full = ddpm.respace(schedule, _T)
    np.testing.assert_array_equal(tau_full, np.arange(_T))
    np.testing.assert_allclose(full.betas, schedule.betas, rtol=1e-4, atol=1e-7)
    with pytest.raises(ValueError, match="steps"):
        ddpm.respace(schedule, _T + 1)
    with pytest.raises(ValueError, match="steps"):
        ddpm.sample(schedule, lambda x, t: x, jax.random.key(0), (2, 2), steps=0)
    with pytest.raises(ValueError, match="num_steps"):
        ddpm.cosine_schedule(0)


def _perfect_eps(schedule, x0):
    def eps_fn(x, t):
        abar = schedule.alpha_bars[t][:, None]
        return (x - jnp.sqrt(abar) * x0) / jnp.sqrt(1.0 - abar)

    return eps_fn


# One step from t = T-1 divides by sqrt(abar_{T-1}) ~ 5e-5: the f32 rounding of the perfect
# predictor's eps (~1e-7 relative) becomes ~2e-3 in x0. From t <= 999 in many steps the last
# step starts at t = 0 (abar ~ 1) and is exact to ~1e-6.
@pytest.mark.parametrize(("steps", "atol"), [(None, 1e-4), (50, 1e-4), (7, 1e-4), (1, 5e-3)])
def test_sampling_with_a_perfect_predictor_recovers_x0(schedule, steps, atol):
    x0 = jax.random.uniform(jax.random.key(3), (_B, _A), minval=-1.0, maxval=1.0)
    fn = jax.jit(
        lambda key: ddpm.sample(schedule, _perfect_eps(schedule, x0), key, (_B, _A), steps=steps)
    )
    out = fn(jax.random.key(4))
    assert out.shape == (_B, _A) and out.dtype == jnp.float32
    np.testing.assert_allclose(out, x0, atol=atol)
    clipped = ddpm.sample(
        schedule, _perfect_eps(schedule, x0), jax.random.key(5), (_B, _A), steps=steps, clip=1.0
    )
    np.testing.assert_allclose(clipped, x0, atol=atol)


def test_loss_is_zero_for_the_true_noise_and_about_one_for_zero(schedule):
    # eps_fn = 0 predicts nothing: the loss is E|eps|^2 = 1. A predictor that sees x0 is exact.
    x0 = jax.random.normal(jax.random.key(6), (512, _A))
    zero = ddpm.loss(schedule, lambda x, t: jnp.zeros_like(x), jax.random.key(7), x0)
    assert float(zero) == pytest.approx(1.0, abs=0.05)
    exact = ddpm.loss(schedule, _perfect_eps(schedule, x0), jax.random.key(7), x0)
    assert float(exact) < 1e-6
