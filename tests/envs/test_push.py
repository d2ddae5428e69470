"""push: free-space accuracy, contact pushes the block (never through it), goals, checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmplan.envs import push, push_policy, registry

_B, _SIZE = 4, 16


@pytest.fixture(scope="module")
def env():
    return registry.make("push", image_size=_SIZE)


@pytest.fixture(scope="module")
def fns(env):
    """Batched, jitted entry points, compiled once for the module. `reset` is composed
    from `sample_poses` and `reset_to` (what env.reset does) so that the physics and the
    renderer of a reset are compiled only once."""
    sample = jax.jit(jax.vmap(env.sample_poses))
    reset_to = jax.jit(jax.vmap(env.reset_to))
    return {
        "reset": lambda keys: reset_to(*sample(keys)),
        "reset_to": reset_to,
        "step": jax.jit(jax.vmap(env.step)),
        "goal_obs": jax.jit(jax.vmap(env.goal_obs)),
    }


def _layout(block, pusher, goal=(0.05, 0.05, 0.0)):
    """Batched reset_to arguments: every env gets the same goal."""
    block, pusher = np.asarray(block, np.float32), np.asarray(pusher, np.float32)
    goal = np.tile(np.asarray(goal, np.float32), (len(block), 1))
    return jnp.asarray(block), jnp.asarray(pusher), jnp.asarray(goal)


def test_shapes_dtypes_and_finite_over_random_steps(env, fns):
    state = fns["reset"](jax.random.split(jax.random.key(0), _B))
    assert state.obs["image"].shape == (_B, _SIZE, _SIZE, 3)
    assert state.obs["image"].dtype == jnp.uint8
    assert state.obs["pose"].shape == (_B, 3) and state.obs["pose"].dtype == jnp.float32
    assert state.obs["proprio"].shape == (_B, 8)
    assert state.info["goal"].shape == (_B, 3)
    assert set(state.metrics) >= {"block_goal_dist", "success", "contact", "invalid_action"}
    key = jax.random.key(1)
    for _ in range(20):
        key, k = jax.random.split(key)
        a = jax.random.uniform(k, (_B, 2), minval=env.action_low, maxval=env.action_high)
        state = fns["step"](state, a)
        for name, leaf in {**state.obs, **state.metrics}.items():
            assert np.all(np.isfinite(np.asarray(leaf, np.float32))), name
    q = np.asarray(state.pipeline_state.qpos)
    assert np.all(np.abs(q[:, 7:9]) <= env.config.workspace + 1e-3)  # joint range holds
    assert np.all(np.abs(q[:, 2] - push.BLOCK_HALF[2]) < 0.005)  # block still on the table


def test_pusher_reaches_commanded_displacement_in_free_space(env, fns):
    # The block sits far from the pusher's path: (0.15, 0.15) vs pusher moves near (-0.1, 0).
    blocks = [(0.15, 0.15, 0.0)] * _B
    pushers = [(-0.1, 0.0), (-0.1, -0.1), (0.0, -0.15), (-0.15, 0.05)]
    state = fns["reset_to"](*_layout(blocks, pushers))
    actions = jnp.array([[0.05, 0.0], [0.03, -0.02], [-0.05, 0.05], [0.01, 0.04]])
    start = np.asarray(state.obs["pose"][:, :2])
    state = fns["step"](state, actions)
    moved = np.asarray(state.obs["pose"][:, :2]) - start
    np.testing.assert_allclose(moved, np.asarray(actions), atol=1e-3)
    # A second step with zero action stops the pusher there (it carries some velocity).
    state2 = fns["step"](state, jnp.zeros((_B, 2)))
    np.testing.assert_allclose(state2.obs["pose"], state.obs["pose"], atol=1.5e-3)
    assert float(np.max(np.asarray(state2.metrics["contact"]))) == 0.0


def test_pushing_moves_the_block_and_never_passes_through(env, fns):
    # Pusher on the block's long axis (-x side): centred, offset (turns it), and at full speed.
    blocks = [(0.0, 0.0, 0.0)] * _B
    pushers = [(-0.12, 0.0), (-0.12, 0.018), (-0.12, -0.018), (-0.12, 0.0)]
    state = fns["reset_to"](*_layout(blocks, pushers))
    speed = jnp.array([0.03, 0.03, 0.03, 0.05])[:, None]
    action = speed * jnp.array([[1.0, 0.0]])
    touched = np.zeros(_B, bool)
    worst = np.inf
    for _ in range(7):
        state = fns["step"](state, action)
        q = np.asarray(state.pipeline_state.qpos)
        yaw = np.asarray(push.quat_yaw(q[:, 3:7]))
        gap = np.asarray(push.block_clearance(q[:, 7:9], q[:, :2], yaw)) - push.PUSHER_RADIUS
        worst = min(worst, gap.min())
        touched |= np.asarray(state.metrics["contact"]) > 0
    pose = np.asarray(jax.vmap(env.block_pose)(state.pipeline_state))
    assert touched.all()
    assert np.all(pose[:, 0] > 0.08), pose  # pushed forward by more than 8 cm
    assert abs(pose[0, 1]) < 0.01 and abs(pose[0, 2]) < 0.1  # centred push: straight
    assert abs(pose[1, 2]) > 0.1 and abs(pose[2, 2]) > 0.1  # offset pushes turn it...
    assert np.sign(pose[1, 2]) != np.sign(pose[2, 2])  # ...in opposite directions
    assert worst > -0.004, worst  # contact penetration stays below 4 mm
    assert np.all(np.abs(np.asarray(state.pipeline_state.qpos[:, 2]) - 0.02) < 0.003)


def test_goal_obs_and_success_metric(env, fns):
    state = fns["reset"](jax.random.split(jax.random.key(2), _B))
    goal = fns["goal_obs"](state)
    assert goal["image"].shape == state.obs["image"].shape
    assert goal["image"].dtype == jnp.uint8
    diff = np.abs(np.asarray(goal["image"], float) - np.asarray(state.obs["image"], float))
    assert np.all(diff.mean(axis=(1, 2, 3)) > 0.5)  # block (and pusher) moved
    np.testing.assert_allclose(goal["proprio"][:, 2:4], state.info["goal"][:, :2], atol=1e-5)
    np.testing.assert_allclose(goal["pose"][:, :2], np.tile(env.config.park_xy, (_B, 1)), atol=1e-6)
    d = np.linalg.norm(
        np.asarray(state.obs["proprio"][:, 2:4] - state.info["goal"][:, :2]), axis=-1
    )
    np.testing.assert_allclose(state.metrics["block_goal_dist"], d, rtol=1e-4, atol=1e-6)
    # A block resting at its goal (up to the pi symmetry of the box) is a success.
    blocks = [(0.05, 0.05, 0.0), (0.05, 0.05, np.pi), (0.05, 0.1, 0.0), (0.05, 0.05, 0.5)]
    at_goal = fns["reset_to"](*_layout(blocks, [(-0.2, -0.2)] * _B))
    np.testing.assert_array_equal(at_goal.metrics["success"], [1.0, 1.0, 0.0, 0.0])
    np.testing.assert_allclose(at_goal.metrics["block_yaw_error"], [0, 0, 0, 0.5], atol=1e-4)


def test_reset_is_deterministic_and_varied(fns):
    keys = jax.random.split(jax.random.key(3), _B)
    a, b = fns["reset"](keys), fns["reset"](keys)
    np.testing.assert_array_equal(a.obs["image"], b.obs["image"])
    np.testing.assert_array_equal(a.pipeline_state.qpos, b.pipeline_state.qpos)
    np.testing.assert_array_equal(a.info["goal"], b.info["goal"])
    assert not np.allclose(a.info["goal"][0], a.info["goal"][1])
    img = np.asarray(a.obs["image"], float)
    assert img.std(axis=(1, 2, 3)).min() > 5
    q = np.asarray(a.pipeline_state.qpos)
    gap = np.asarray(push.block_clearance(q[:, 7:9], q[:, :2], push.quat_yaw(q[:, 3:7])))
    assert np.all(gap > push.PUSHER_RADIUS)  # the pusher starts clear of the block


def test_bad_actions(env, fns):
    state = fns["reset"](jax.random.split(jax.random.key(4), _B))
    with pytest.raises(ValueError, match=r"shape \[\.\.\., 2\]"):
        fns["step"](state, jnp.zeros((_B, 3)))
    bad = jnp.zeros((_B, 2)).at[1, 0].set(jnp.nan)
    # Outside jit a NaN action raises before any physics runs.
    with pytest.raises(ValueError, match="must be finite"):
        env.step(state, np.asarray(bad))
    flagged = fns["step"](state, bad)
    np.testing.assert_array_equal(flagged.metrics["invalid_action"], [0.0, 1.0, 0.0, 0.0])
    assert np.all(np.isfinite(np.asarray(flagged.pipeline_state.qpos)))
    # Out-of-range actions are clipped to the bounds, not rejected.
    far = fns["step"](state, jnp.asarray(np.full((_B, 2), 1.0, np.float32)))
    moved = np.asarray(far.obs["pose"][:, :2] - state.obs["pose"][:, :2])
    assert np.all(moved <= env.config.max_step + 2e-3)


def test_exploration_policy_pushes_the_block(env, fns):
    policy = push_policy.PushExploration(env, p_push=1.0)
    state = fns["reset"](jax.random.split(jax.random.key(5), _B))
    ps = jax.vmap(policy.init)(jax.random.split(jax.random.key(6), _B), state)
    act = jax.jit(jax.vmap(policy.act))
    start = np.asarray(state.obs["proprio"][:, 2:4])
    contacts = 0.0
    for i in range(25):
        a, ps = act(jax.random.split(jax.random.key(10 + i), _B), state, ps)
        assert np.all(np.abs(np.asarray(a)) <= env.action_high + 1e-6)
        state = fns["step"](state, a)
        contacts += float(np.sum(np.asarray(state.metrics["contact"])))
    moved = np.linalg.norm(np.asarray(state.obs["proprio"][:, 2:4]) - start, axis=-1)
    assert np.all(moved > 0.03), moved  # every episode really pushed the block
    assert contacts >= _B


@pytest.mark.parametrize(
    "field,value",
    [
        ("image_size", 4),
        ("control_dt", 0.0123),
        ("max_step", 0.5),
        ("block_range", 0.2),
        ("park_xy", (0.5, 0.0)),
        ("solver_iterations", 0),
        ("goal_tolerance", 0.0),
    ],
)
def test_bad_config(field, value):
    with pytest.raises(ValueError, match=field):
        registry.make("push", **{field: value})
