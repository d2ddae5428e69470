"""FSQ invariants: exact round trips on the implicit codebook, grid membership, the
straight-through gradient, dtype robustness, CompACT's latent distance and usage metrics."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmplan.tokenizers import fsq as fsq_lib
from wmplan.tokenizers.fsq import FSQ

# Default (even and odd), plus L = 2 (smallest), L = 6 (inexact grid k / 3) and odd L = 7.
_LEVEL_SETS = [(8, 8, 8, 5, 5, 5), (2, 6, 7)]

# Jitted once per quantizer and shape: eager dispatch compiles every op separately and would
# dominate the run time on a small CPU.
_jit_q = functools.partial(jax.jit, static_argnums=0)


@_jit_q
def _round_trip(q: FSQ, idx: jax.Array, z: jax.Array):
    codes = q.indices_to_codes(idx)
    back = q.codes_to_indices(codes)
    return codes, back, q.indices_to_codes(back), q.quantize(z)


@_jit_q
def _encode(q: FSQ, z: jax.Array):
    return q.encode(z)


@functools.partial(jax.jit, static_argnums=(0, 3))
def _distance(q: FSQ, a: jax.Array, b: jax.Array, order: int):
    return q.distance(a, b, ord=order), q.distance(b, a, ord=order)


def _z_for_codes(q: FSQ, codes: np.ndarray) -> np.ndarray:
    """Latents whose bound lands exactly on the given codes (inverse of the bound), f32."""
    levels = np.asarray(q.levels, np.float64)
    half_l = (levels - 1) * (1 + q.eps) / 2
    offset = np.where(np.asarray(q.levels) % 2 == 0, 0.5, 0.0)
    shift = np.arctanh(offset / half_l)
    target = np.asarray(codes, np.float64) * (np.asarray(q.levels) // 2)  # integer levels
    return (np.arctanh((target + offset) / half_l) - shift).astype(np.float32)


def test_default_codebook():
    q = FSQ()
    assert q.levels == (8, 8, 8, 5, 5, 5)
    assert q.codebook_size == 64_000
    assert q.num_channels == 6
    assert hash(q) == hash(FSQ([8, 8, 8, 5, 5, 5])) and q == FSQ([8, 8, 8, 5, 5, 5])


@pytest.mark.parametrize("levels", _LEVEL_SETS)
def test_every_index_round_trips(levels):
    q = FSQ(levels)
    idx = np.arange(q.codebook_size, dtype=np.int32)
    # Python-side inverse of the bound for every grid point, so quantize must hit each code.
    z = _z_for_codes(q, np.asarray(q.implicit_codebook))
    codes, back, codes_again, quantized = _round_trip(q, idx, z)
    assert codes.dtype == jnp.float32 and codes.shape == (q.codebook_size, len(levels))
    assert back.dtype == jnp.int32
    np.testing.assert_array_equal(back, idx)  # indices -> codes -> indices
    np.testing.assert_array_equal(codes_again, codes)  # codes -> indices -> codes
    assert len(np.unique(np.asarray(codes), axis=0)) == q.codebook_size  # a bijection
    assert float(codes.min()) == -1.0 and float(codes.max()) <= 1.0
    # Every grid point is reachable (the eps widening keeps the extremes' latents finite).
    assert np.all(np.isfinite(z))
    np.testing.assert_array_equal(quantized, codes)


def test_levels_3_4_hand_written():
    # L=3: half_width 1, codes {-1, 0, 1}; L=4: half_width 2, codes {-1, -0.5, 0, 0.5}.
    # Mixed radix with channel 0 least significant: index = d0 + 3 * d1.
    q = FSQ((3, 4))
    assert q.codebook_size == 12
    expected = np.array(
        [
            [-1, -1], [0, -1], [1, -1],
            [-1, -0.5], [0, -0.5], [1, -0.5],
            [-1, 0], [0, 0], [1, 0],
            [-1, 0.5], [0, 0.5], [1, 0.5],
        ],
        np.float32,
    )  # fmt: skip
    z = np.full((12, 2), 20.0, np.float32)
    z[0] = -20.0
    codes, back, _, quantized = _round_trip(q, np.arange(12, dtype=np.int32), z)
    np.testing.assert_array_equal(codes, expected)
    np.testing.assert_array_equal(back, np.arange(12))
    # Large |z| saturates to the extreme levels.
    np.testing.assert_array_equal(quantized[:2], [[-1, -1], [1, 0.5]])


@pytest.mark.parametrize("levels", _LEVEL_SETS)
def test_quantize_on_grid_and_in_range(levels):
    q = FSQ(levels)
    z = 3.0 * np.random.default_rng(0).standard_normal((64, len(levels)), np.float32)
    codes, idx = _encode(q, z)
    hw = np.asarray(levels) // 2
    scaled = np.asarray(codes) * hw
    level = np.round(scaled)
    np.testing.assert_allclose(scaled, level, atol=1e-6)
    assert np.all(level >= -hw) and np.all(level <= np.asarray(levels) - 1 - hw)
    assert idx.dtype == jnp.int32 and idx.shape == (64,)
    assert int(idx.min()) >= 0 and int(idx.max()) < q.codebook_size
    # Idempotent on the grid: re-quantizing the latents of the codes changes nothing.
    codes_again, idx_again = _encode(q, _z_for_codes(q, np.asarray(codes)))
    np.testing.assert_array_equal(codes_again, codes)
    np.testing.assert_array_equal(idx_again, idx)


def test_straight_through_gradient():
    q = FSQ()
    rng = np.random.default_rng(1)
    z = rng.standard_normal((5, 6), np.float32)
    w = rng.standard_normal((5, 6), np.float32)
    grad = jax.jit(jax.grad(lambda z: jnp.sum(q.quantize(z) * w)))(z)
    # d/dz [tanh(z + shift) * half_l - offset] / half_width = half_l (1 - tanh^2) / half_width.
    levels = np.asarray(q.levels, np.float64)
    half_l = (levels - 1) * (1 + q.eps) / 2
    shift = np.arctanh(np.where(levels % 2 == 0, 0.5, 0.0) / half_l)
    t = np.tanh(z.astype(np.float64) + shift)
    expected = w * half_l * (1 - t**2) / (np.asarray(q.levels) // 2)
    np.testing.assert_allclose(grad, expected, rtol=1e-4, atol=1e-6)
    assert np.all(np.abs(grad) > 0)


def test_bf16_input_matches_f32():
    q = FSQ()
    z = 3.0 * np.random.default_rng(2).standard_normal((64, 6), np.float32)
    z16 = jnp.asarray(z, jnp.bfloat16)
    codes16, idx16 = _encode(q, z16)
    codes32, idx32 = _encode(q, z16.astype(jnp.float32))
    assert codes16.dtype == jnp.float32
    np.testing.assert_array_equal(idx16, idx32)
    np.testing.assert_array_equal(codes16, codes32)


def test_distance_hand_computed():
    q = FSQ((3, 4))
    a = jnp.array([0, 11])  # codes (-1, -1), (1, 0.5)
    b = jnp.array([2, 3])  # codes (1, -1), (-1, -0.5)
    # L1 per token: 2 and 2 + 1 = 3 -> mean 2.5. L2: 2 and sqrt(5) -> mean (2 + sqrt 5) / 2.
    d1, d1_swapped = _distance(q, a, b, 1)
    d2, _ = _distance(q, a, b, 2)
    np.testing.assert_allclose(d1, 2.5, rtol=1e-6)
    np.testing.assert_allclose(d1_swapped, 2.5, rtol=1e-6)
    np.testing.assert_allclose(d2, (2 + np.sqrt(5)) / 2, rtol=1e-6)
    assert d1.dtype == jnp.float32 and d1.shape == ()
    np.testing.assert_allclose(fsq_lib.distance(a, b, levels=(3, 4)), 2.5, rtol=1e-6)
    assert float(_distance(q, a, a, 1)[0]) == 0.0 and float(_distance(q, a, a, 2)[0]) == 0.0


def test_distance_symmetric_and_broadcasts():
    q = FSQ()
    _P, _N = 7, 8
    rng = np.random.default_rng(3)
    pop = rng.integers(0, q.codebook_size, (_P, _N), dtype=np.int32)
    goal = rng.integers(0, q.codebook_size, (_N,), dtype=np.int32)
    book = np.asarray(q.implicit_codebook)  # f32 [K, D]
    diff = book[pop] - book[goal]  # [P, N, D]
    expected = {1: np.abs(diff).sum(-1).mean(-1), 2: np.sqrt((diff**2).sum(-1)).mean(-1)}
    for order in (1, 2):
        d, d_swapped = _distance(q, pop, goal, order)
        assert d.shape == (_P,)
        np.testing.assert_allclose(d, d_swapped, rtol=1e-6)
        np.testing.assert_allclose(d, expected[order], rtol=1e-5)
        assert np.all(np.asarray(d) > 0)
    with pytest.raises(ValueError, match="ord"):
        q.distance(pop, goal, ord=3)
    with pytest.raises(ValueError, match="idx_a"):
        q.distance(pop[:, :3], goal)


def test_usage_metrics():
    q = FSQ((3, 4))
    k = q.codebook_size
    # Every batch has 36 entries so each metric compiles once.
    usage = jax.jit(functools.partial(fsq_lib.codebook_usage, codebook_size=k))
    channel = jax.jit(q.channel_usage)
    uniform = jnp.tile(jnp.arange(k), 3)
    const = jnp.full((6, 6), 5)  # index 5 = digits (2, 1)
    half = jnp.tile(jnp.arange(k // 2), 6)  # codes 0..5 = digits (0..2, 0..1)

    m = usage(uniform)
    np.testing.assert_allclose(m["entropy"], np.log(k), rtol=1e-6)
    np.testing.assert_allclose(m["entropy_ratio"], 1.0, rtol=1e-6)
    np.testing.assert_allclose(m["effective_count"], k, rtol=1e-5)
    np.testing.assert_allclose(m["used_fraction"], 1.0)
    m = usage(const)
    np.testing.assert_allclose(m["entropy_ratio"], 0.0, atol=1e-7)
    np.testing.assert_allclose(m["effective_count"], 1.0, rtol=1e-6)
    np.testing.assert_allclose(m["used_fraction"], 1 / k, rtol=1e-6)
    m = usage(half)  # half the codes, equally: H = log(k / 2)
    np.testing.assert_allclose(m["effective_count"], k / 2, rtol=1e-5)
    np.testing.assert_allclose(m["used_fraction"], 0.5)

    m = channel(uniform)
    assert m["entropy"].shape == (2,)
    np.testing.assert_allclose(m["entropy"], np.log([3, 4]), rtol=1e-6)
    np.testing.assert_allclose(m["entropy_ratio"], 1.0, rtol=1e-6)
    m = channel(const)
    np.testing.assert_allclose(m["entropy_ratio"], 0.0, atol=1e-7)
    np.testing.assert_allclose(m["used_fraction"], [1 / 3, 1 / 4], rtol=1e-6)
    m = channel(half)  # channel 0 uniform over 3 levels, channel 1 uniform over 2 of 4
    np.testing.assert_allclose(m["entropy"], np.log([3, 2]), rtol=1e-6)
    np.testing.assert_allclose(m["used_fraction"], [1.0, 0.5], rtol=1e-6)


@pytest.mark.parametrize(
    "levels", [(), (1, 8), (8, 2.5), (8, 8.0), (True, 4), "88", 8, None, (8, -3)]
)
def test_bad_levels_raise(levels):
    with pytest.raises(ValueError, match="levels"):
        FSQ(levels)


def test_numpy_int_levels_accepted_and_shape_checks():
    q = FSQ(np.array([8, 5]))
    assert q.levels == (8, 5) and isinstance(q.levels[0], int)
    with pytest.raises(ValueError, match="z"):
        q.quantize(jnp.zeros((3, 4)))
    with pytest.raises(ValueError, match="codes"):
        q.codes_to_indices(jnp.zeros((3,)))


def test_usage_entropy_separates_spread_from_collapsed_latents():
    fsq = FSQ((8, 5))
    spread = jax.random.normal(jax.random.key(0), (512, 4, 2)) * 2.0  # [B, N, D]
    collapsed = jnp.zeros((512, 4, 2)) + 0.3
    high = float(fsq.usage_entropy(spread))
    low = float(fsq.usage_entropy(collapsed))
    assert 0.8 < high <= 1.0
    assert 0.0 <= low < 0.65  # soft assignment: one level plus its neighbours' tails
    assert high > low + 0.25
    sharp = float(fsq.usage_entropy(collapsed, temperature=0.05))
    assert sharp < 0.05  # a near-hard assignment of a constant batch uses one level
    grad = jax.grad(lambda z: fsq.usage_entropy(z))(collapsed + 0.01 * spread)
    assert float(jnp.abs(grad).sum()) > 0  # differentiable: it can push an encoder apart
