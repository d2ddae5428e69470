"""MaskGIT invariants with stubs whose answer is known: schedules and unmasking plans, exact
training-mask counts, the masked loss on a hand-computed example, and iterative decoding that
recovers a target, keeps known tokens, follows the plan step by step and compiles once."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmplan.world_models import maskgit

_B, _N, _V = 2, 8, 5
_MASK = _V  # mask id outside the vocabulary, as the world models use


def _target_stub(target: jax.Array):
    """tokens_to_logits putting all probability on `target` int32 [B, N], whatever the input."""
    logits = jnp.where(jax.nn.one_hot(target, _V) > 0, 0.0, -jnp.inf)  # f32 [B, N, V]
    return lambda tokens: logits + 0.0 * tokens[..., None]


# Jitted once per static configuration: eager dispatch compiles every op separately.
_counts = jax.jit(maskgit.mask_counts, static_argnums=(1, 2))


def test_schedules():
    @jax.jit
    def all_schedules(r, key):
        return {m: maskgit.mask_schedule(r, m) for m in maskgit.SCHEDULES}, (
            maskgit.sample_mask_ratio(key, (256,))
        )

    r = jnp.array([0.0, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0])
    g, ratio = all_schedules(r, jax.random.key(0))
    for method in maskgit.SCHEDULES:
        np.testing.assert_allclose(np.asarray(g[method])[[0, -1]], [1.0, 0.0], atol=1e-6)
        assert np.all(np.diff(np.asarray(g[method])) <= 1e-7)
    np.testing.assert_allclose(g["cosine"][3], math.cos(math.pi / 4), rtol=1e-6)
    np.testing.assert_allclose(g["linear"][2], 0.75, rtol=1e-6)
    np.testing.assert_allclose(g["square"][3], 0.75, rtol=1e-6)
    np.testing.assert_allclose(g["sqrt"][2], 0.5, rtol=1e-6)
    with pytest.raises(ValueError, match="method"):
        maskgit.mask_schedule(0.5, "exp")
    # Training ratios lie in (0, 1] (CompACT Sec. E).
    assert ratio.shape == (256,) and float(ratio.min()) > 0.0 and float(ratio.max()) <= 1.0


def test_mask_counts_hand_computed():
    # U = 16, T = 4, cosine: floor(16 cos(pi/8)) = 14, floor(16 cos(pi/4)) = 11,
    # floor(16 cos(3 pi/8)) = 6, then 0. A row with nothing masked stays at 0.
    np.testing.assert_array_equal(
        _counts(jnp.array([16, 0]), 4, "cosine"), [[14, 11, 6, 0], [0, 0, 0, 0]]
    )
    np.testing.assert_array_equal(_counts(8, 4, "linear"), [6, 4, 2, 0])
    # More steps than tokens: floor(3 * 0.951) = 2, then one per step, then no-ops.
    np.testing.assert_array_equal(_counts(3, 5, "cosine"), [2, 1, 0, 0, 0])
    np.testing.assert_array_equal(_counts(5, 1, "cosine"), [0])


@pytest.mark.parametrize("method", maskgit.SCHEDULES)
def test_mask_counts_invariants(method):
    u = np.array([1, 2, 8, 64])
    for t in (4, 12):
        n = np.asarray(_counts(u, t, method))  # [4, t]
        prev = np.concatenate([u[:, None], n[:, :-1]], axis=1)
        assert n.shape == (4, t) and np.all(n[:, -1] == 0) and np.all(n >= 0)
        # >= 1 token committed per step while any is masked; >= 1 kept until the last step.
        assert np.all((n <= prev - 1) | (prev == 0))
        assert np.all((n[:, :-1] >= 1) | (prev[:, :-1] <= 1))


def test_random_mask_exact_counts():
    @jax.jit
    def masks(key, ratio):  # one compile, one random call
        mask = maskgit.random_mask(key, (64, _N), ratio)
        tokens = jnp.broadcast_to(jnp.arange(_N), (64, _N))
        return mask, maskgit.apply_mask(tokens, mask, _MASK)

    ratio = np.random.default_rng(2).uniform(0.0, 1.0, 64).astype(np.float32)
    # clip(ceil(ratio * 8), 1, 8) = 1, 2, 3 (2.4 -> 3), 4, 8.
    ratio[:5] = [0.0, 0.25, 0.3, 0.5, 1.0]
    mask, masked = masks(jax.random.key(3), ratio)
    assert mask.dtype == jnp.bool_ and mask.shape == (64, _N)
    np.testing.assert_array_equal(mask.sum(-1)[:5], [1, 2, 3, 4, 8])
    expected = np.clip(np.ceil(ratio * np.float32(_N)), 1, _N)
    np.testing.assert_array_equal(mask.sum(-1), expected)
    # Positions are random: the rows do not all mask the same positions.
    assert len({tuple(row) for row in np.asarray(mask)}) > 8
    np.testing.assert_array_equal(masked, np.where(mask, _MASK, np.arange(_N)))


def test_masked_cross_entropy_hand_computed():
    loss_fn = jax.jit(jax.value_and_grad(maskgit.masked_cross_entropy, has_aux=True))
    # Positions 0, 1: logits (log 3, 0) -> p = (3/4, 1/4). Target 0: nll log(4/3), correct;
    # target 1: nll log 4, wrong. Position 2 is unmasked and would cost ~100 nats.
    logits = jnp.array([[[math.log(3), 0.0], [math.log(3), 0.0], [0.0, 100.0]]])
    targets = jnp.array([[0, 1, 0]])
    mask = jnp.array([[True, True, False]])
    (loss, acc), grad = loss_fn(logits, targets, mask)
    np.testing.assert_allclose(loss, math.log(16 / 3) / 2, rtol=1e-6)
    np.testing.assert_allclose(acc, 0.5)
    assert np.all(np.asarray(grad)[0, 2] == 0)  # unmasked positions get no gradient
    other = logits.at[0, 2].set(jnp.array([7.0, -3.0]))
    (loss_other, _), _ = loss_fn(other, targets.at[0, 2].set(1), mask)
    np.testing.assert_allclose(loss_other, loss, rtol=1e-6)
    (loss0, acc0), grad0 = loss_fn(logits, targets, jnp.zeros_like(mask))
    assert float(loss0) == 0.0 and float(acc0) == 0.0 and np.all(np.asarray(grad0) == 0)


def test_cfg_logits():
    cond, uncond = jnp.array([1.0, 3.0]), jnp.array([0.0, 1.0])
    np.testing.assert_allclose(maskgit.cfg_logits(cond, uncond, 0.0), uncond)
    np.testing.assert_allclose(maskgit.cfg_logits(cond, uncond, 1.0), cond)
    np.testing.assert_allclose(maskgit.cfg_logits(cond, uncond, 2.0), [2.0, 5.0])


def _decoder(tokens_to_logits, init, num_steps):
    """decode jitted with everything static but the key and the two temperatures."""
    return jax.jit(
        lambda key, temp, choice: maskgit.decode(
            key,
            tokens_to_logits,
            init,
            mask_id=_MASK,
            num_steps=num_steps,
            temperature=temp,
            choice_temperature=choice,
            return_state=True,
        )
    )


@pytest.mark.parametrize("num_steps", [1, 12])
def test_decode_recovers_target_and_compiles_once(num_steps):
    target = jnp.asarray(np.random.default_rng(4).integers(0, _V, (_B, _N)), jnp.int32)
    init = jnp.full((_B, _N), _MASK, jnp.int32)
    f = _decoder(_target_stub(target), init, num_steps)
    # Temperatures are traced: a sweep reuses one executable.
    for temp, choice in ((1.0, 4.5), (0.3, 0.0), (0.0, 1.0)):
        tokens, state = f(jax.random.key(5), temp, choice)
        assert tokens.dtype == jnp.int32 and tokens.shape == (_B, _N)
        np.testing.assert_array_equal(tokens, target)
        assert int(state.step) == num_steps
        np.testing.assert_array_equal(state.num_masked, [0, 0])
    if hasattr(f, "_cache_size"):
        assert f._cache_size() == 1


def test_decode_follows_plan_and_keeps_known_tokens():
    # Row 0 fully masked (U = 8); row 1 has 3 known tokens (U = 5).
    known = jnp.array([[_MASK] * _N, [_MASK, 2, _MASK, _MASK, 4, _MASK, 0, _MASK]], jnp.int32)
    table = jnp.asarray(np.random.default_rng(6).standard_normal((_B, _N, _V)), jnp.float32)
    seen = []

    def tokens_to_logits(tokens):
        # Record how many tokens are masked at the input of every step.
        jax.debug.callback(
            lambda c: seen.append(np.asarray(c)), jnp.sum(tokens == _MASK, -1), ordered=True
        )
        return table + 0.0 * tokens[..., None]

    num_steps = 4
    tokens, state = _decoder(tokens_to_logits, known, num_steps)(jax.random.key(7), 1.0, 4.5)
    jax.effects_barrier()
    plan = np.asarray(_counts(jnp.array([8, 5]), num_steps, "cosine"))  # [B, T]
    expected_inputs = np.concatenate([[[8, 5]], plan[:, :-1].T])  # [T, B]: U, n_0, ..., n_T-2
    np.testing.assert_array_equal(np.stack(seen), expected_inputs)
    is_known = np.asarray(known) != _MASK
    np.testing.assert_array_equal(np.asarray(tokens)[is_known], np.asarray(known)[is_known])
    assert np.all(np.asarray(tokens) != _MASK)
    assert np.all(np.asarray(tokens) < _V) and np.all(np.asarray(tokens) >= 0)
    assert np.all(np.isposinf(np.asarray(state.confidence)[is_known]))


def test_decode_greedy_is_argmax_and_never_emits_mask():
    # mask_id inside the vocabulary and the stub's favourite: decode must suppress it, so
    # greedy decoding gives the argmax over the other ids, whatever the choice noise.
    mask_id = 0
    table = np.random.default_rng(8).standard_normal((_B, _N, _V)).astype(np.float32)
    table[..., mask_id] = 50.0
    expected = 1 + np.argmax(table[..., 1:], axis=-1)
    init = jnp.full((_B, _N), mask_id, jnp.int32)

    @jax.jit
    def run(key, params):
        cached = 2.0 * params  # computed once, outside the loop, closed over by the callable
        return maskgit.decode(
            key,
            lambda tok: cached + 0.0 * tok[..., None],
            init,
            mask_id=mask_id,
            num_steps=3,
            temperature=0.0,
        )

    for seed in (9, 10):
        np.testing.assert_array_equal(run(jax.random.key(seed), table), expected)


def test_decode_bad_arguments():
    init = jnp.full((_B, _N), _MASK, jnp.int32)
    stub = _target_stub(jnp.zeros((_B, _N), jnp.int32))
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="num_steps"):
        maskgit.decode(key, stub, init, mask_id=_MASK, num_steps=0)
    with pytest.raises(ValueError, match="init_tokens"):
        maskgit.decode(key, stub, init[0], mask_id=_MASK, num_steps=2)
    with pytest.raises(ValueError, match="temperature"):
        maskgit.decode(key, stub, init, mask_id=_MASK, num_steps=2, temperature=jnp.ones(3))
    with pytest.raises(ValueError, match="tokens_to_logits"):
        maskgit.decode(key, lambda t: jnp.zeros((_B, _V)), init, mask_id=_MASK, num_steps=2)
