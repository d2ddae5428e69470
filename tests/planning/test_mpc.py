"""Closed-loop MPC (`mpc.make_closed_loop`): metric shapes on the nav task with tiny models,
and an oracle check that the machinery steers: in a pure-JAX "dot world" env whose images
the dot tokenizer reads exactly and whose kinematics the dot world model predicts exactly,
every episode reaches its goal."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.planning.test_agent import CELL, FAST, _random_params, dot_agent, dot_image
from wmplan.envs import registry
from wmplan.envs.base import State
from wmplan.planning import Agent, AgentConfig, mpc
from wmplan.tokenizers.registry import make_tokenizer
from wmplan.world_models.registry import make_world_model

_E, _T = 2, 3


class DotEnv:
    """Pure-JAX holonomic point robot in [-1, 1]^2 m, rendered as a dot (`dot_image`).

    Start near the origin, goal within 0.6 m; actions (dx, dy, dyaw) move it by (dx, dy) in
    the world frame (clipped to the nav bounds); the pose's yaw stays 0."""

    action_size = 3
    high = jnp.array([0.3, 0.15, 0.6])

    def _obs(self, pose):
        return {"image": dot_image(pose[:2]), "pose": pose}

    def reset(self, key):
        k_start, k_goal = jax.random.split(key)
        start = jnp.round(jax.random.uniform(k_start, (2,), minval=-0.2, maxval=0.2) / CELL) * CELL
        goal = start + jax.random.uniform(k_goal, (2,), minval=-0.6, maxval=0.6)
        pose, goal = jnp.append(start, 0.0), jnp.append(goal, 0.0)
        zero = jnp.float32(0.0)
        return State(pose, self._obs(pose), zero, zero, {"moved": zero}, {"goal": goal})

    def step(self, state, action):
        delta = jnp.clip(action, -self.high, self.high)[:2]
        pose = state.pipeline_state + jnp.append(delta, 0.0)
        metrics = {"moved": jnp.linalg.norm(delta)}
        return state.replace(pipeline_state=pose, obs=self._obs(pose), metrics=metrics)

    def goal_obs(self, state):
        return self._obs(state.info["goal"])


def test_oracle_closed_loop_reaches_goals():
    config = AgentConfig(horizon=2, population=32, elites=4, iterations=2, rollouts=1)
    agent = dot_agent(config)
    run = mpc.make_closed_loop(
        DotEnv(), agent, episodes=4, max_steps=6, tolerance=0.15, compiler_options=FAST
    )
    out = run(jax.random.key(0))
    assert out["poses"].shape == (4, 7, 3) and out["actions"].shape == (4, 6, 3)
    assert np.all(out["success"]), out["min_dist"]
    steps = np.asarray(out["steps_to_success"])
    assert np.all((steps >= 0) & (steps <= 6))
    assert np.all(out["final_dist"] < 0.15) and float(out["success_rate"]) == 1.0
    # after success the agent holds still (zero actions); the env saw exactly these moves
    for e in range(4):
        np.testing.assert_array_equal(out["actions"][e, steps[e] :], 0.0)
    moved = np.linalg.norm(np.diff(out["poses"][..., :2], axis=1), axis=-1)
    np.testing.assert_allclose(out["env_metrics"]["moved"], moved, atol=1e-5)
    # the first step heads for the goal
    to_goal = out["goal"][:, :2] - out["poses"][:, 0, :2]
    assert np.all(np.sum(out["actions"][:, 0, :2] * to_goal, -1) > 0)
    # same key, same episodes
    again = run(jax.random.key(0))
    np.testing.assert_array_equal(again["poses"], out["poses"])


def test_goal_fn_and_yaw_tolerance_and_errors():
    env = DotEnv()
    agent = dot_agent(dataclasses.replace(AgentConfig(), horizon=2, population=8, elites=2))

    def goal_fn(state):  # the start itself: success at step 0 (the pose's yaw is 0)
        return state.obs["image"], state.obs["pose"]

    out = mpc.closed_loop(
        env,
        agent,
        jax.random.key(1),
        episodes=2,
        max_steps=2,
        goal_fn=goal_fn,
        yaw_tolerance=0.1,
    )
    np.testing.assert_array_equal(out["steps_to_success"], [0, 0])
    np.testing.assert_array_equal(out["actions"], 0.0)
    with pytest.raises(ValueError, match="max_steps"):
        mpc.make_closed_loop(env, agent, episodes=2, max_steps=0)
    with pytest.raises(ValueError, match="goal_fn"):
        mpc.make_closed_loop(object(), agent, episodes=2, max_steps=2)
    with pytest.raises(ValueError, match="tolerance"):
        mpc.make_closed_loop(env, agent, episodes=2, max_steps=2, tolerance=0.0)


def test_nav_closed_loop_metrics_shapes():
    """Tiny tokenizer + world model on the nav task: 2 episodes x 3 steps, one program."""
    size = 16
    env = registry.make("nav", image_size=size, num_obstacles=2)
    tok = make_tokenizer("target", "tiny", image_size=size, grid=2, levels=(4, 4))
    wm = make_world_model("nav", "tiny", num_tokens=4, levels=(4, 4), vocab_size=16)
    images = jnp.zeros((1, size, size, 3), jnp.uint8)
    agent = Agent(
        tok,
        _random_params(tok.init, 0.2, 1, jax.random.key(0), images),
        wm,
        _random_params(wm.init, 0.1, 2, jax.random.key(0)),
        AgentConfig(horizon=2, population=8, elites=2, rollouts=2),
    )
    out = mpc.closed_loop(
        env, agent, jax.random.key(0), episodes=_E, max_steps=_T, compiler_options=FAST
    )
    assert out["poses"].shape == (_E, _T + 1, 3) and out["goal"].shape == (_E, 3)
    assert out["actions"].shape == (_E, _T, 3) and out["predicted_cost"].shape == (_E, _T)
    for name in ("success", "steps_to_success", "final_dist", "final_yaw_error", "min_dist"):
        assert out[name].shape == (_E,), name
    assert out["success"].dtype == jnp.bool_ and out["all_nonfinite"].shape == (_E, _T)
    assert out["env_metrics"]["collision"].shape == (_E, _T)
    actions = np.asarray(out["actions"])
    assert np.all(np.isfinite(actions)) and np.all(np.abs(actions) <= env.action_high + 1e-6)
    assert np.all(np.isfinite(out["poses"])) and np.all(np.isfinite(out["predicted_cost"]))
    # the reported errors are those of the last pose
    dist = np.linalg.norm(out["poses"][:, -1, :2] - out["goal"][:, :2], axis=-1)
    np.testing.assert_allclose(out["final_dist"], dist, rtol=1e-5)
    assert np.all(out["min_dist"] <= out["final_dist"] + 1e-6)
