"""Parametrisations: shapes over the registry, NWM's straight line (translation spread evenly,
rotation at the last step, the pi quirk), free sequences within bounds, nav kinematics."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from wmplan.planning import cem, parametrize
from wmplan.planning.parametrize import FreeSequence, StraightLine

_H = 4


@pytest.mark.parametrize("name", sorted(parametrize.PARAMETRIZATIONS))
def test_registry_shapes_and_defaults(name):
    p = parametrize.PARAMETRIZATIONS[name](horizon=_H)
    assert isinstance(p, parametrize.Parametrization)
    lower, upper = p.bounds()
    for x in (p.default_mean(), p.default_std(), lower, upper):
        assert x.shape == p.shape and x.dtype == jnp.float32
    assert p.dim == math.prod(p.shape)
    assert bool(jnp.all(p.default_std() > 0))
    assert bool(jnp.all((lower <= p.default_mean()) & (p.default_mean() <= upper)))
    batch = jnp.zeros((2, 5, *p.shape))
    assert p.to_actions(batch).shape == (2, 5, _H, p.action_dim)
    assert p.to_actions(p.default_mean()).shape == (_H, p.action_dim)
    params = p.cem_params(population=8, elites=2, rollouts=1)
    assert params.shape == p.shape and params.rollouts == 1
    assert p.refit(batch).shape == batch.shape
    assert p.shift(p.default_mean(), 1).shape == p.shape
    with pytest.raises(ValueError, match="decision"):
        p.to_actions(jnp.zeros((7,)))


def test_straight_line_spreads_translation_and_rotates_at_the_last_step():
    line = StraightLine(horizon=_H)
    decision = jnp.array([1.0, -0.4, 0.5])  # u = (1, -0.4) m, phi = 0.5 rad
    actions = line.to_actions(decision)
    np.testing.assert_allclose(actions[:, 0], 0.25)  # 1.0 / H
    np.testing.assert_allclose(actions[:, 1], -0.1)
    np.testing.assert_array_equal(actions[:-1, 2], 0.0)  # no turn before the last step
    np.testing.assert_allclose(actions[-1, 2], 0.5)
    # The robot translates in its start frame and turns at the very end: final pose = decision.
    np.testing.assert_allclose(parametrize.integrate_actions(actions)[-1], decision, atol=1e-6)
    np.testing.assert_allclose(line.final_pose(decision), decision)
    lower, upper = line.bounds()
    np.testing.assert_allclose(upper, [_H * 0.3, _H * 0.15, 0.6], rtol=1e-6)
    np.testing.assert_allclose(lower, -upper)
    # At the bounds every step stays inside the env's per-step max_step.
    assert bool(jnp.all(jnp.abs(line.to_actions(upper)) <= jnp.array([0.3, 0.15, 0.6]) + 1e-6))


def test_straight_line_nwm_yaw_quirk():
    plain, quirk = StraightLine(horizon=_H), StraightLine(horizon=_H, nwm_yaw_quirk=True)
    decision = jnp.array([0.8, 0.0, 0.1])
    np.testing.assert_allclose(plain.to_actions(decision)[-1, 2], 0.1)
    np.testing.assert_allclose(quirk.to_actions(decision)[-1, 2], 0.1 * math.pi, rtol=1e-6)
    np.testing.assert_allclose(quirk.bounds()[1][2], 0.6 / math.pi, rtol=1e-6)
    np.testing.assert_allclose(quirk.refit(decision), [0.8, 0.0, 0.1 * math.pi], rtol=1e-6)
    np.testing.assert_array_equal(plain.refit(decision), decision)


def test_straight_line_shift_keeps_the_endpoint():
    line = StraightLine(horizon=_H)
    decision = jnp.array([1.0, 0.4, -0.3])
    shifted = line.shift(decision, 1)
    np.testing.assert_allclose(shifted, [0.75, 0.3, -0.3], rtol=1e-6)
    # Executing one step then the shifted plan ends where the original plan ends.
    first = parametrize.integrate_actions(line.to_actions(decision)[:1])[-1]
    rest = parametrize.integrate_actions(line.to_actions(shifted), start=first)[-1]
    np.testing.assert_allclose(rest, decision, atol=1e-6)
    np.testing.assert_array_equal(line.shift(decision, _H), jnp.zeros(3))


@pytest.mark.parametrize("squash", ["clip", "tanh"])
def test_free_sequence_stays_in_bounds(squash):
    seq = FreeSequence(horizon=_H, low=(-0.3, -0.15, -0.6), high=(0.3, 0.15, 0.6), squash=squash)
    wild = 10.0 * jnp.linspace(-1.0, 1.0, _H * 3).reshape(_H, 3)
    actions = seq.to_actions(wild)
    assert bool(jnp.all(jnp.abs(actions) <= jnp.array([0.3, 0.15, 0.6]) + 1e-6))
    np.testing.assert_allclose(seq.to_actions(seq.default_mean()), jnp.zeros((_H, 3)), atol=1e-7)
    small = jnp.full((_H, 3), 0.01)
    expected = small if squash == "clip" else jnp.array([0.3, 0.15, 0.6]) * jnp.tanh(small)
    np.testing.assert_allclose(seq.to_actions(small), expected, rtol=1e-6)
    lower, _ = seq.bounds()
    assert bool(jnp.isinf(lower).all()) == (squash == "tanh")


def test_free_sequence_asymmetric_bounds_and_shift():
    seq = FreeSequence(horizon=3, low=(0.0, -1.0), high=(1.0, 1.0))
    np.testing.assert_allclose(seq.default_mean(), [[0.5, 0.0]] * 3)
    decision = jnp.array([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]])
    np.testing.assert_allclose(seq.shift(decision, 2), [[0.5, 0.6], [0.5, 0.0], [0.5, 0.0]])
    params = seq.cem_params(rollouts=1)
    state = cem.init(None, params).replace(mean=decision)
    np.testing.assert_allclose(cem.warm_start(state, params, steps=2).mean, seq.shift(decision, 2))


def test_integrate_actions_hand_computed():
    # Forward 1 m, then forward 1 m and turn +90 deg, then forward 1 m (now along +y):
    # (1, 0, 0) -> (2, 0, pi/2) -> (2, 1, pi/2).
    actions = jnp.array([[1.0, 0.0, 0.0], [1.0, 0.0, math.pi / 2], [1.0, 0.0, 0.0]])
    poses = parametrize.integrate_actions(actions)
    np.testing.assert_allclose(poses, [[1, 0, 0], [2, 0, math.pi / 2], [2, 1, math.pi / 2]],
                               atol=1e-6)  # fmt: skip
    # Start pose facing -x at (1, 1): a sideways step (dy = 1) moves to (1, 0).
    moved = parametrize.integrate_actions(jnp.array([[0.0, 1.0, 0.0]]), jnp.array([1, 1, math.pi]))
    np.testing.assert_allclose(moved[0], [1.0, 0.0, math.pi], atol=1e-6)
    batch = parametrize.integrate_actions(jnp.zeros((2, 5, 3)))
    assert batch.shape == (2, 5, 3)


def test_bad_parametrisations_raise():
    with pytest.raises(ValueError, match="horizon"):
        StraightLine(horizon=0)
    with pytest.raises(ValueError, match="max_step"):
        StraightLine(max_step=(0.3, 0.0, 0.6))
    with pytest.raises(ValueError, match="squash"):
        FreeSequence(squash="sigmoid")
    with pytest.raises(ValueError, match="low"):
        FreeSequence(low=(1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="actions"):
        parametrize.integrate_actions(jnp.zeros((4, 2)))
