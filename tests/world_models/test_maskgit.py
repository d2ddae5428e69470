"""MaskGIT invariants with stubs whose answer is known: schedules and unmasking plans, exact
training-mask counts, the masked loss on a hand-computed example, and iterative decoding that
recovers a target, keeps known tokens, follows the plan step by step and compiles once."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmplan.world_models import categorical, maskgit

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


# -- categorical sampler (inverse CDF, 2 uniforms per position) -------------------------------
def _chi_square(samples: np.ndarray, probs: np.ndarray) -> tuple[float, int]:
    """Pearson statistic of integer `samples` against `probs` [V], over ids of positive mass."""
    counts = np.bincount(samples.ravel(), minlength=probs.size)
    keep = probs > 0
    assert counts[~keep].sum() == 0, "a zero-probability (-inf logit) id was sampled"
    expected = probs[keep] * samples.size
    return float(np.sum((counts[keep] - expected) ** 2 / expected)), int(keep.sum()) - 1


def _chi_bound(df: int) -> float:
    return df + 6.0 * math.sqrt(2.0 * df)  # ~6 sigma: the seeds are fixed, this is not flaky


_sample = jax.jit(categorical.sample_categorical)


@pytest.mark.parametrize("vocab", [5, 37, 1000])  # one block; padded blocks; many blocks
def test_sample_categorical_matches_softmax(vocab):
    rng = np.random.default_rng(vocab)
    logits = (2.0 * rng.standard_normal(vocab)).astype(np.float32)
    if vocab > 8:  # a sparse row: few finite ids spread over the blocks, first and last too
        finite = np.zeros(vocab, bool)
        finite[[0, 3, vocab // 3, vocab // 2 + 1, vocab - 2, vocab - 1]] = True
        logits[~finite] = -np.inf
    else:
        logits[2] = -np.inf
    draws = 20_000
    # Per-row temperatures in one call: 10k rows at T = 1, 10k at T = 0.5 (and all at T = 1,
    # which takes the shared-normaliser branch).
    temps = np.repeat(np.float32([1.0, 0.5]), draws // 2)
    batch = jnp.broadcast_to(jnp.asarray(logits), (draws, vocab))
    mixed = np.asarray(_sample(jax.random.key(11), batch, temps))
    ones = np.asarray(_sample(jax.random.key(12), batch, 1.0))
    assert mixed.dtype == np.int32 and mixed.shape == (draws,)
    for samples, temp in ((mixed[: draws // 2], 1.0), (mixed[draws // 2 :], 0.5), (ones, 1.0)):
        probs = np.asarray(jax.nn.softmax(jnp.asarray(logits) / temp), np.float64)
        stat, df = _chi_square(samples, probs)
        assert stat < _chi_bound(df), (temp, stat, df)
    # The test has power: the T = 0.5 draws do not pass for T = 1.
    stat, df = _chi_square(mixed[draws // 2 :], np.asarray(jax.nn.softmax(logits), np.float64))
    assert stat > 10 * _chi_bound(df)


def test_sample_categorical_greedy_rows_are_first_argmax():
    rng = np.random.default_rng(13)
    logits = rng.standard_normal((6, 300)).astype(np.float32)
    logits[1, [17, 250]] = 9.0  # a tie across blocks: the first index wins, as np.argmax
    logits[2, :] = -np.inf
    logits[2, 123] = -5.0
    temps = np.float32([0.0, 0.0, 0.0, 1.0, -1.0, 0.0])  # T <= 0 is greedy
    out = np.asarray(_sample(jax.random.key(14), logits, temps))
    greedy = temps <= 0
    np.testing.assert_array_equal(out[greedy], np.argmax(logits, -1)[greedy])
    assert out[1] == 17 and out[2] == 123


def test_sample_categorical_never_draws_neg_inf():
    # Uniforms at the edges of [0, 1): a naive inverse CDF lands on the -inf ids after the last
    # finite one (u * total rounding to the total) or before the first (u = 0).
    vocab = 100  # blocks of 16: ids 96..99 share a block with 12 padding ids
    logits = np.full((5, vocab), -np.inf, np.float32)
    logits[0, [40, 41]] = [0.0, -80.0]  # second id of mass ~e^-80: rounds away in sums
    logits[1, 97] = 3.0
    logits[2, [5, 60]] = [1e4, -1e4]
    logits[3, :50] = 0.0
    logits[4, 50:] = np.linspace(0.0, 1.0, 50)
    below_one = np.nextafter(np.float32(1.0), np.float32(0.0))
    for u in (0.0, 0.5, below_one):
        for temp in (1.0, 0.3, 7.0, 1e-42):  # 1/T overflows f32 for the last
            u_row = jnp.full((5,), u, jnp.float32)
            out, _ = categorical.categorical_from_uniforms(
                jnp.asarray(logits), jnp.full((5,), temp), u_row, u_row
            )
            out = np.asarray(out)
            assert np.all(np.isfinite(logits[np.arange(5), out])), (u, temp, out)
    key_out = np.asarray(_sample(jax.random.key(15), jnp.tile(jnp.asarray(logits), (400, 1)), 1.0))
    assert np.all(np.isfinite(np.tile(logits, (400, 1))[np.arange(2000), key_out]))


def test_decode_distribution_and_per_row_temperature():
    # One step from all-mask samples every position once: the tokens are categorical draws
    # from softmax(logits / T) with the mask id (0, inside the vocabulary) excluded, at each
    # row's own temperature; row 0 (T = 0) is the argmax whatever the key.
    mask_id, vocab, rows, n = 0, 6, 4000, 4
    logits = np.float32([3.0, 0.5, -1.0, 1.0, 0.0, -np.inf])
    table = jnp.broadcast_to(jnp.asarray(logits), (rows, n, vocab))
    temps = np.concatenate([[0.0], np.full(rows // 2 - 1, 1.0), np.full(rows // 2, 2.0)])

    @jax.jit
    def run(key):
        return maskgit.decode(
            key,
            lambda tok: table + 0.0 * tok[..., None],
            jnp.full((rows, n), mask_id, jnp.int32),
            mask_id=mask_id,
            num_steps=1,
            temperature=jnp.asarray(temps, jnp.float32),
            choice_temperature=0.0,
            return_state=True,
        )

    tokens, state = run(jax.random.key(16))
    tokens = np.asarray(tokens)
    assert np.all(tokens[0] == 3)  # argmax (1.0) once the mask id's 3.0 is excluded
    masked = logits.copy()
    masked[mask_id] = -np.inf
    for part, temp in ((tokens[1 : rows // 2], 1.0), (tokens[rows // 2 :], 2.0)):
        probs = np.asarray(jax.nn.softmax(jnp.asarray(masked) / temp), np.float64)
        stat, df = _chi_square(part, probs)
        assert stat < _chi_bound(df), (temp, stat, df)
    # Without choice noise the confidence is the untempered log-probability of the sample.
    logp = np.asarray(jax.nn.log_softmax(jnp.asarray(masked)))
    np.testing.assert_allclose(state.confidence, logp[tokens], rtol=1e-5, atol=1e-5)
