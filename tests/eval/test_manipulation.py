"""Manipulation closed loop pieces: push's block yaw error is symmetric modulo pi; a
`HierarchicalAgent` over tiny random models runs in the MJX push task under
`mpc.make_closed_loop` unchanged, with finite actions within the bounds, the expected metric
shapes, and success measured on the *block* (`task_spec`'s pose_fn / goal_fn), not on the
pusher that `obs["pose"]` holds; the default planner fits the env."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.planning.test_agent import _random_params
from wmplan.envs import registry
from wmplan.envs.push import block_yaw_error
from wmplan.eval.manipulation import default_config, push_errors, task_spec
from wmplan.planning import Agent, AgentConfig, mpc
from wmplan.planning.hierarchical import HierarchicalAgent
from wmplan.policies.idm import InverseDynamics
from wmplan.policies.idm import preset as idm_preset
from wmplan.tokenizers.registry import make_tokenizer
from wmplan.world_models.registry import make_world_model

_E, _T, _SIZE, _N, _V = 2, 3, 16, 4, 16
_FAST = {"xla_backend_optimization_level": 0}


def test_push_yaw_error_is_symmetric_mod_pi():
    goal = jnp.array([0.1, 0.0, 0.3])
    yaws = jnp.array([0.3, 0.3 + jnp.pi, 0.3 - jnp.pi, 0.3 + jnp.pi / 2, 0.5, 0.3 - 3.0])
    poses = jnp.stack([jnp.full_like(yaws, 0.1), jnp.full_like(yaws, 0.03), yaws], -1)
    dist, yaw = push_errors(poses, jnp.broadcast_to(goal, poses.shape))
    np.testing.assert_allclose(dist, 0.03, atol=1e-6)
    np.testing.assert_allclose(yaw, [0.0, 0.0, 0.0, np.pi / 2, 0.2, np.pi - 3.0], atol=1e-5)
    np.testing.assert_allclose(yaw, block_yaw_error(yaws, goal[2]), atol=1e-6)
    # the plain closed-loop error wraps modulo 2 pi: the turned-over block counts as wrong
    _, yaw2 = mpc.goal_errors(poses, jnp.broadcast_to(goal, poses.shape))
    assert float(yaw2[1]) == pytest.approx(np.pi, abs=1e-5)


@pytest.fixture(scope="module")
def push_loop():
    """The closed loop of a HierarchicalAgent over tiny random models: 2 push episodes x 3
    steps, and the reset states of those episodes."""
    env = registry.make("push", image_size=_SIZE)
    tok = make_tokenizer("target", "tiny", image_size=_SIZE, grid=2, levels=(4, 4))
    wm = make_world_model("manip", "tiny", num_tokens=_N, vocab_size=_V, action_dim=2)
    idm = InverseDynamics(
        idm_preset("tiny", num_tokens=_N, vocab_size=_V, action_dim=2, action_low=(-0.05,) * 2,
                   action_high=(0.05,) * 2)
    )  # fmt: skip
    images = jnp.zeros((1, _SIZE, _SIZE, 3), jnp.uint8)
    config = default_config(env, wm, horizon=2, population=8, elites=2, iterations=1)
    agent = Agent(
        tok, _random_params(tok.init, 0.2, 1, jax.random.key(0), images),
        wm, _random_params(wm.init, 0.1, 2, jax.random.key(0)), config,
    )  # fmt: skip
    h = HierarchicalAgent(
        agent, idm, _random_params(idm.init, 0.5, 3, jax.random.key(0)), idm_steps=4,
        action_low=env.action_low, action_high=env.action_high,
    )  # fmt: skip
    spec = task_spec(env)
    key = jax.random.key(0)
    out = mpc.closed_loop(
        env, h, key, episodes=_E, max_steps=_T, goal_fn=spec.goal_fn, tolerance=spec.tolerance,
        yaw_tolerance=spec.yaw_tolerance, pose_fn=spec.pose_fn, error_fn=spec.error_fn,
        record_info=("planner_action", "idm_action"), compiler_options=_FAST,
    )  # fmt: skip
    starts = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.split(key)[0], _E))
    return env, config, jax.device_get(out), jax.device_get(starts)


def test_default_config_plans_free_sequences_within_the_env_bounds():
    env = registry.make("push", image_size=_SIZE)
    config = default_config(env, make_world_model("manip", "tiny", action_dim=2), horizon=2)
    assert isinstance(config, AgentConfig) and config.parametrization == "free"
    assert config.max_step == pytest.approx((0.05, 0.05)) and config.horizon == 2
    manip = registry.make("manipulator", image_size=_SIZE)
    wm = make_world_model("manip", "tiny", action_dim=5)
    assert default_config(manip, wm).max_step == (1.0,) * 5
    assert default_config(manip, wm).horizon == wm.horizon  # tiny: 4 < 8
    spec = task_spec(manip)
    assert spec.tolerance == manip.config.goal_tolerance and spec.yaw_tolerance is None
    assert not spec.stop_on_success  # zero ctrl is not "stay" for the arm
    with pytest.raises(ValueError, match="env must be the push or manipulator"):
        task_spec(registry.make("nav", image_size=_SIZE))


def test_hierarchical_push_closed_loop(push_loop):
    """One program (compiling it is most of this module's time), so one test: shapes and
    bounds, the executed action is the IDM's, and success is measured on the block."""
    env, _, out, starts = push_loop
    assert out["poses"].shape == (_E, _T + 1, 3) and out["goal"].shape == (_E, 3)
    assert out["actions"].shape == (_E, _T, 2) and out["predicted_cost"].shape == (_E, _T)
    for name in ("success", "steps_to_success", "final_dist", "final_yaw_error", "min_dist"):
        assert out[name].shape == (_E,), name
    actions = np.asarray(out["actions"])
    assert np.all(np.isfinite(actions)) and np.all(np.abs(actions) <= env.action_high + 1e-6)
    assert out["info"]["idm_action"].shape == (_E, _T, 2)
    assert out["info"]["planner_action"].shape == (_E, _T, 2)
    done = np.asarray(out["steps_to_success"]) >= 0
    for e in np.flatnonzero(~done):  # executed = the IDM's sample, clipped
        idm = np.clip(out["info"]["idm_action"][e], env.action_low, env.action_high)
        np.testing.assert_allclose(actions[e], idm, atol=1e-6)

    # the block, not the pusher
    block0 = jax.vmap(env.block_pose)(starts.pipeline_state)
    np.testing.assert_allclose(out["poses"][:, 0], block0, atol=1e-6)
    np.testing.assert_allclose(out["goal"], starts.info["goal"], atol=1e-6)
    assert not np.allclose(out["poses"][:, 0, :2], starts.obs["pose"][:, :2])  # not the pusher
    # every step's distance and yaw error are the env's own block metrics
    dist, yaw = push_errors(jnp.asarray(out["poses"][:, 1:]), jnp.asarray(out["goal"])[:, None])
    np.testing.assert_allclose(dist, out["env_metrics"]["block_goal_dist"], atol=1e-5)
    np.testing.assert_allclose(yaw, out["env_metrics"]["block_yaw_error"], atol=1e-5)
    np.testing.assert_allclose(out["final_dist"], dist[:, -1], atol=1e-5)
    np.testing.assert_allclose(out["final_yaw_error"], yaw[:, -1], atol=1e-5)
    assert np.all(out["min_dist"] <= out["final_dist"] + 1e-6)
