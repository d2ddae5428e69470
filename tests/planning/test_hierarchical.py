"""Hierarchical agent (world model plans, IDM executes; CompACT Sec. D / G.2): the executed
action is the IDM's prediction on [z_t, z_hat_{t+1}] (clipped), the planner's own action is
reported beside it, a non-finite IDM sample falls back to it, `make_closed_loop` runs the
agent unchanged, and bad parts raise.

All in the analytic dot world of tests/planning/test_agent.py (tokens = the dot's grid
cell), with stub IDMs whose answer is known: `DeltaIDM` reads the action off the two frames'
cells (the exact inverse of the dot world model), so the hierarchical loop must reach the
goals exactly as direct CEM does; `ConstIDM` returns a fixed action.
"""

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.planning.test_agent import CELL, CELLS, dot_agent, dot_image
from tests.planning.test_mpc import DotEnv
from wmplan.planning import AgentConfig, mpc
from wmplan.planning.hierarchical import HierarchicalAgent

_CONFIG = AgentConfig(horizon=2, population=32, elites=4, iterations=2, rollouts=2)
_FAST = {"xla_backend_optimization_level": 0}


class DeltaIDM:
    """The dot world's exact inverse dynamics: (cell_1 - cell_0) * CELL, yaw 0. Records the
    steps it was called with (static, so at trace time)."""

    config = types.SimpleNamespace(num_tokens=2, vocab_size=CELLS)
    action_dim = 3

    def __init__(self):
        self.steps_seen = []

    def predict(self, params, tokens, key, *, steps=None):  # i32 [B, 2, 2] -> f32 [B, 3]
        self.steps_seen.append(steps)
        delta = (tokens[:, 1] - tokens[:, 0]).astype(jnp.float32) * params["cell"]
        return jnp.concatenate([delta, jnp.zeros_like(delta[:, :1])], -1)


class ConstIDM(DeltaIDM):
    """Always `params["value"]`, whatever the frames."""

    def predict(self, params, tokens, key, *, steps=None):
        return jnp.broadcast_to(params["value"], (tokens.shape[0], 3))


def _state(h, start, goal):
    return h.init(dot_image(jnp.asarray(start)), dot_image(jnp.asarray(goal)))


def test_executes_the_idm_reading_of_the_first_planned_frame():
    idm = DeltaIDM()
    h = HierarchicalAgent(dot_agent(_CONFIG), idm, {"cell": jnp.float32(CELL)}, idm_steps=7)
    state = _state(h, (0.0, 0.0), (0.6, 0.3))
    action, new, info = h.act(state, dot_image(jnp.zeros(2)), None, jax.random.key(0))
    assert idm.steps_seen == [7]  # the configured DDPM steps reach predict
    z_t, z_next = info["idm_tokens"]
    np.testing.assert_array_equal(z_t, new.history[-1])  # the current observation's tokens
    np.testing.assert_array_equal(z_next, info["predicted"][0, 0])  # rollout 0, first frame
    expected = np.append((np.asarray(z_next) - np.asarray(z_t)) * CELL, 0.0)
    np.testing.assert_allclose(info["idm_action"], expected, atol=1e-6)
    bound = np.asarray(_CONFIG.max_step)  # the default bounds: the planner's (nav's)
    np.testing.assert_allclose(action, np.clip(expected, -bound, bound), atol=1e-6)
    # the planner's own first action is reported; in the dot world the IDM agrees with it up
    # to the grid (the world model re-quantises positions to 0.1 m cells)
    np.testing.assert_allclose(info["planner_action"][:2], action[:2], atol=CELL / 2 + 1e-6)
    assert not bool(info["idm_nonfinite"]) and float(info["cost"]) >= 0


def test_action_is_the_forced_idm_output_clipped_to_the_bounds():
    h = HierarchicalAgent(
        dot_agent(_CONFIG), ConstIDM(), {"value": jnp.array([0.05, -9.0, 0.2])},
        action_low=(-0.1, -0.1, -0.1), action_high=(0.1, 0.1, 0.1),
    )  # fmt: skip
    state = _state(h, (0.0, 0.0), (0.6, 0.3))
    action, _, info = h.act(state, dot_image(jnp.zeros(2)), None, jax.random.key(1))
    np.testing.assert_allclose(action, [0.05, -0.1, 0.1])
    np.testing.assert_allclose(info["idm_action"], [0.05, -9.0, 0.2])
    # a non-finite sample: the planner's action is executed instead
    h_nan = HierarchicalAgent(dot_agent(_CONFIG), ConstIDM(), {"value": jnp.full(3, jnp.nan)})
    action, _, info = h_nan.act(state, dot_image(jnp.zeros(2)), None, jax.random.key(1))
    assert bool(info["idm_nonfinite"])
    np.testing.assert_array_equal(action, info["planner_action"])


def test_closed_loop_runs_the_hierarchical_agent_and_records_the_idm_actions():
    h = HierarchicalAgent(dot_agent(_CONFIG), DeltaIDM(), {"cell": jnp.float32(CELL)})
    run = mpc.make_closed_loop(
        DotEnv(), h, episodes=4, max_steps=6, tolerance=0.15, record_info=("idm_action",
        "planner_action"), record_images=2, compiler_options=_FAST,
    )  # fmt: skip
    out = jax.device_get(run(jax.random.key(0)))
    assert out["actions"].shape == (4, 6, 3) and out["info"]["idm_action"].shape == (4, 6, 3)
    assert out["images"].shape == (2, 7, CELLS, CELLS, 3)
    assert out["goal_images"].shape == (2, CELLS, CELLS, 3)
    assert np.all(out["success"]), out["min_dist"]  # the exact IDM steers like the planner
    steps = np.asarray(out["steps_to_success"])
    for e in range(4):  # before success the executed action is the (clipped) IDM output
        t = steps[e]
        idm = np.clip(out["info"]["idm_action"][e, :t], -DotEnv.high, DotEnv.high)
        np.testing.assert_allclose(out["actions"][e, :t], idm, atol=1e-6)
        np.testing.assert_array_equal(out["actions"][e, t:], 0.0)  # then it holds still
    np.testing.assert_array_equal(out["images"][:, 0], jax.vmap(dot_image)(out["poses"][:2, 0, :2]))
    # the same program executes the planner's actions with params_for("planner")
    direct = jax.device_get(run(jax.random.key(0), h.params_for("planner")))
    assert np.all(direct["success"])
    live = np.arange(6)[None] < np.asarray(direct["steps_to_success"])[:, None]
    np.testing.assert_array_equal(direct["actions"][live], direct["info"]["planner_action"][live])


def test_closest_rollout_choice_and_errors():
    agent = dot_agent(_CONFIG)
    h = HierarchicalAgent(agent, DeltaIDM(), {"cell": jnp.float32(CELL)}, rollout_choice="closest")
    predicted = jnp.array([[[10, 10], [10, 10]], [[12, 11], [13, 11]]], jnp.int32)  # [M2, H2, N2]
    np.testing.assert_array_equal(h.next_frame(predicted, jnp.array([13, 11])), [12, 11])
    with pytest.raises(ValueError, match="executor"):
        h.params_for("cem")
    with pytest.raises(ValueError, match="rollout_choice"):
        HierarchicalAgent(agent, DeltaIDM(), None, rollout_choice="mean")
    wrong = DeltaIDM()
    wrong.config = types.SimpleNamespace(num_tokens=4, vocab_size=CELLS)
    with pytest.raises(ValueError, match="idm takes frames of 4 tokens"):
        HierarchicalAgent(agent, wrong, None)
    wrong = DeltaIDM()
    wrong.action_dim = 2
    with pytest.raises(ValueError, match="idm predicts actions of size 2"):
        HierarchicalAgent(agent, wrong, None)
    with pytest.raises(ValueError, match="action_low"):
        HierarchicalAgent(agent, DeltaIDM(), None, action_low=(0.0, 0.0))
    with pytest.raises(ValueError, match="agent must be"):
        HierarchicalAgent(object(), DeltaIDM(), None)
    with pytest.raises(ValueError, match="agent must be a wmplan.planning.Agent"):
        mpc.make_closed_loop(DotEnv(), object(), episodes=1, max_steps=1)
    with pytest.raises(ValueError, match="record_info"):
        mpc.make_closed_loop(DotEnv(), h, episodes=1, max_steps=1, record_info=("nope",))(
            jax.random.key(0)
        )
    assert dataclasses.is_dataclass(h.config) and h.action_dim == 3 and h.num_tokens == 2
