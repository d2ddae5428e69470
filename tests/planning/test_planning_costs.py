"""Planning costs: Eq. 3 by hand on FSQ codes, pixel and LPIPS hooks, energy terms, rollout
averaging."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmplan.planning import cem, costs
from wmplan.tokenizers.fsq import FSQ

_LEVELS = (8, 5, 3)

# Jitted: eager dispatch compiles every op separately, which dominates on a small CPU.
_latent = jax.jit(costs.latent_cost, static_argnames=("fsq", "final_only", "ord"))
_pixel = jax.jit(costs.pixel_cost, static_argnames="metric")


def _codes_by_hand(idx: np.ndarray) -> np.ndarray:
    """Mixed-radix digits (channel 0 least significant) -> digit / (L // 2) - 1: [..., D]."""
    out, rest = [], idx.copy()
    for level in _LEVELS:
        out.append((rest % level) / (level // 2) - 1.0)
        rest = rest // level
    return np.stack(out, axis=-1)


def test_latent_cost_is_hand_computed_l1_on_fsq_codes():
    rng = np.random.default_rng(0)
    k = math.prod(_LEVELS)
    pred = rng.integers(0, k, size=(2, 5, 3, 4))  # [B, P, H, N]
    goal = rng.integers(0, k, size=(4,))
    q = FSQ(_LEVELS)
    # Eq. 3 per token: sum_d |code_d(z) - code_d(g)|, then the mean over the N tokens.
    expected_final = np.abs(_codes_by_hand(pred[..., -1, :]) - _codes_by_hand(goal)).sum(-1)
    got = _latent(q, jnp.asarray(pred, jnp.int32), jnp.asarray(goal, jnp.int32))
    assert got.shape == (2, 5) and got.dtype == jnp.float32
    np.testing.assert_allclose(got, expected_final.mean(-1), rtol=1e-6)
    # All frames: mean over H of the per-frame distance.
    per_frame = np.abs(_codes_by_hand(pred) - _codes_by_hand(goal)).sum(-1).mean(-1)
    np.testing.assert_allclose(
        _latent(q, pred, goal, final_only=False), per_frame.mean(-1), rtol=1e-6
    )
    # L2 option: Euclidean norm over the channels.
    l2 = np.sqrt(np.square(_codes_by_hand(pred[..., -1, :]) - _codes_by_hand(goal)).sum(-1))
    np.testing.assert_allclose(_latent(q, pred, goal, ord=2), l2.mean(-1), rtol=1e-6)
    # Reaching the goal costs 0.
    same = jnp.broadcast_to(jnp.asarray(goal), (3, 4))
    assert float(_latent(q, same, goal)) == 0.0


def test_latent_cost_bad_inputs():
    q = FSQ(_LEVELS)
    with pytest.raises(ValueError, match="goal_tokens"):
        costs.latent_cost(q, jnp.zeros((3, 4), jnp.int32), jnp.zeros((5,), jnp.int32))
    with pytest.raises(ValueError, match="predicted_tokens"):
        costs.latent_cost(q, jnp.zeros((4,), jnp.int32), jnp.zeros((4,), jnp.int32))
    with pytest.raises(ValueError, match="fsq"):
        costs.latent_cost(_LEVELS, jnp.zeros((3, 4), jnp.int32), jnp.zeros((4,), jnp.int32))


def test_mean_over_rollouts_layouts_agree():
    n, m = 4, 3
    per = jnp.arange(n * m, dtype=jnp.float32).reshape(n, m)  # [N, M]
    np.testing.assert_allclose(costs.mean_over_rollouts(per, m), per.mean(1))
    np.testing.assert_allclose(costs.mean_over_rollouts(per.reshape(-1), m), per.mean(1))
    # cem.repeat_rollouts lays candidates out candidate-major, matching the flat layout.
    cands = jnp.arange(n, dtype=jnp.float32)[:, None]
    flat = cem.repeat_rollouts(cands, m)[:, 0]
    np.testing.assert_allclose(costs.mean_over_rollouts(flat, m), cands[:, 0])
    with pytest.raises(ValueError, match="costs"):
        costs.mean_over_rollouts(jnp.zeros((4, 2)), m)
    with pytest.raises(ValueError, match="rollouts"):
        costs.mean_over_rollouts(per, 0)


def test_pixel_cost():
    goal = jnp.zeros((8, 8, 3), jnp.uint8)
    decoded = jnp.stack([goal, jnp.full_like(goal, 255), jnp.full_like(goal, 51)])  # [3, 8, 8, 3]
    np.testing.assert_allclose(_pixel(decoded, goal), [0.0, 1.0, 0.04], rtol=1e-5)
    as_float = decoded.astype(jnp.float32) / 255
    np.testing.assert_allclose(_pixel(as_float, goal), [0.0, 1.0, 0.04], rtol=1e-5)
    img = jnp.linspace(0.0, 1.0, 12 * 12 * 3).reshape(12, 12, 3)
    ssim_cost = _pixel(jnp.stack([img, 1.0 - img]), img, metric="ssim")
    assert ssim_cost.shape == (2,)
    np.testing.assert_allclose(ssim_cost[0], 0.0, atol=1e-5)
    assert float(ssim_cost[1]) > 0.5
    with pytest.raises(ValueError, match="metric"):
        costs.pixel_cost(decoded, goal, metric="psnr")
    with pytest.raises(ValueError, match="goal"):
        costs.pixel_cost(decoded, jnp.zeros((4, 4, 3)))


def test_lpips_hook():
    goal = jnp.zeros((4, 4, 3))
    decoded = jnp.ones((2, 3, 4, 4, 3))
    with pytest.raises(ValueError, match="lpips_fn"):
        costs.lpips_cost(decoded, goal)

    def fake_lpips(a, b):  # [B, H, W, C] in [-1, 1] -> [B]
        assert a.shape == b.shape == (6, 4, 4, 3)
        return jnp.mean(jnp.abs(a - b), axis=(1, 2, 3))

    got = costs.lpips_cost(decoded, goal, fake_lpips)
    np.testing.assert_allclose(got, jnp.full((2, 3), 2.0))  # |1 - (-1)| in [-1, 1] units


def test_energy_terms():
    terms = {"goal": jnp.array([1.0, 2.0]), "collision": jnp.array([0.0, 3.0])}
    np.testing.assert_allclose(costs.energy(terms, {"goal": 1.0, "collision": 0.5}), [1.0, 3.5])
    with pytest.raises(ValueError, match="weights"):
        costs.energy(terms, {"goal": 1.0})
    with pytest.raises(ValueError, match="terms"):
        costs.energy({}, {})

    low, high = jnp.array([-0.3, -0.15, -0.6]), jnp.array([0.3, 0.15, 0.6])
    ok = jnp.zeros((2, 4, 3))
    bad = ok.at[1, 2, 0].set(0.5).at[1, 3, 2].set(-1.0)  # excess 0.2 and 0.4
    np.testing.assert_allclose(
        costs.action_feasibility(jnp.stack([ok[0], bad[1]]), low, high), [0.0, 0.04 + 0.16],
        rtol=1e-5,
    )  # fmt: skip

    def clearance(points):  # a disc of radius 0.5 at the origin
        return jnp.linalg.norm(points, axis=-1) - 0.5

    path = jnp.array([[[2.0, 0.0], [1.0, 0.0]], [[0.6, 0.0], [0.0, 0.0]]])  # [B, T, 2]
    # margin 0.2: clearances 1.5, 0.5 -> 0; 0.1 -> (0.1)^2, -0.5 -> (0.7)^2.
    np.testing.assert_allclose(
        costs.collision_penalty(path, clearance, margin=0.2), [0.0, 0.01 + 0.49], rtol=1e-5
    )


def test_pose_distance_wraps_yaw():
    pose = jnp.array([[3.0, 4.0, 0.1], [0.0, 0.0, math.pi - 0.1]])
    goal = jnp.array([0.0, 0.0, -math.pi + 0.1])
    np.testing.assert_allclose(costs.pose_distance(pose, goal), [5.0, 0.0], atol=1e-6)
    # Heading errors: 0.1 - (-pi + 0.1) = pi (the largest); (pi - 0.1) - (-pi + 0.1) wraps
    # to -0.2.
    np.testing.assert_allclose(
        costs.pose_distance(pose, goal, yaw_weight=1.0), [5.0 + math.pi, 0.2], atol=1e-5
    )
