"""manipulator: the dm_control model in MJX, ctrl signs, images, goals, checks."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from wmplan.envs import manipulator, manipulator_policy, registry

_B, _SIZE = 8, 16


@pytest.fixture(scope="module")
def env():
    return registry.make("manipulator", image_size=_SIZE)


@pytest.fixture(scope="module")
def fns(env):
    """Batched, jitted entry points, compiled once for the module."""
    return {
        "reset": jax.jit(jax.vmap(env.reset)),
        "step": jax.jit(jax.vmap(env.step)),
        "goal_obs": jax.jit(jax.vmap(env.goal_obs)),
    }


def _name_ids(m, kind):
    n = {mujoco.mjtObj.mjOBJ_BODY: m.nbody, mujoco.mjtObj.mjOBJ_GEOM: m.ngeom}[kind]
    return {mujoco.mj_id2name(m, kind, i) for i in range(n)}


def test_model_is_dm_control_bring_ball(env):
    m = env.mj_model
    bodies = _name_ids(m, mujoco.mjtObj.mjOBJ_BODY)
    assert {"upper_arm", "hand", "thumb", "finger", "ball"} <= bodies
    assert not {"peg", "target_peg", "slot", "cup", "target_ball"} & bodies
    assert m.nu == 5 and env.action_size == 5
    np.testing.assert_array_equal(env.action_low, -np.ones(5))
    np.testing.assert_array_equal(env.action_high, np.ones(5))
    assert m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert m.opt.timestep == env.config.physics_dt and env.n_substeps == 20
    # Only the explicit pairs collide.
    assert m.npair == 37 and not np.any(m.geom_contype) and not np.any(m.geom_conaffinity)


def test_reset_step_shapes_and_finite(env, fns):
    state = fns["reset"](jax.random.split(jax.random.key(0), _B))
    assert state.obs["image"].shape == (_B, _SIZE, _SIZE, 3)
    assert state.obs["image"].dtype == jnp.uint8
    assert state.obs["pose"].shape == (_B, 3)
    assert state.obs["proprio"].shape == (_B, 29)  # cos, sin of 8 joints, 8 velocities, 5 touch
    assert state.info["goal"].shape == (_B, 2)
    key = jax.random.key(1)
    for _ in range(10):
        key, k = jax.random.split(key)
        a = jax.random.uniform(k, (_B, 5), minval=-1.0, maxval=1.0)
        state = fns["step"](state, a)
        for name, leaf in {**state.obs, **state.metrics}.items():
            assert np.all(np.isfinite(np.asarray(leaf, np.float32))), name
    ball = np.asarray(state.pipeline_state.qpos[:, 8:10])
    assert np.all(ball[:, 1] > manipulator.BALL_RADIUS - 0.01)  # not through the floor
    assert np.all(np.abs(ball[:, 0]) < 0.7)  # inside the walls


def test_reset_starts_clear_and_is_deterministic(env, fns):
    keys = jax.random.split(jax.random.key(2), _B)
    a, b = fns["reset"](keys), fns["reset"](keys)
    np.testing.assert_array_equal(a.pipeline_state.qpos, b.pipeline_state.qpos)
    np.testing.assert_array_equal(a.obs["image"], b.obs["image"])
    q = np.asarray(a.pipeline_state.qpos)
    assert not np.allclose(q[0], q[1])
    np.testing.assert_array_equal(q[:, 4], q[:, 6])  # hand symmetrised: finger = thumb
    goal = np.asarray(a.info["goal"])
    assert np.all((goal[:, 0] >= -0.4) & (goal[:, 0] <= 0.4))
    assert np.all((goal[:, 1] >= 0.1) & (goal[:, 1] <= 0.4))


def test_ctrl_turns_joints_the_expected_way(env, fns):
    """From the arm pointing straight up at rest (far from limits), +ctrl on motor j turns
    joint j positive and -ctrl negative; +grasp closes the fingers."""
    state = fns["reset"](jax.random.split(jax.random.key(3), _B))
    q = state.pipeline_state.qpos.at[:, :8].set(0.0).at[:, 8:10].set(jnp.array([0.45, 0.03]))
    state = state.replace(
        pipeline_state=state.pipeline_state.replace(
            qpos=q, qvel=jnp.zeros_like(state.pipeline_state.qvel)
        )
    )
    joint_of_motor = [0, 1, 2, 3]  # qpos index of root, shoulder, elbow, wrist
    actions = np.zeros((_B, 5), np.float32)
    for j in range(4):
        actions[2 * j, j], actions[2 * j + 1, j] = 1.0, -1.0
    moved = fns["step"](state, jnp.asarray(actions))
    dq = np.asarray(moved.pipeline_state.qpos[:, :8])
    for j, qi in enumerate(joint_of_motor):
        assert dq[2 * j, qi] > 0.05 and dq[2 * j + 1, qi] < -0.05, (j, dq[2 * j : 2 * j + 2])
    grasp = np.zeros((_B, 5), np.float32)
    grasp[:4, 4], grasp[4:, 4] = 1.0, -1.0
    closed = np.asarray(fns["step"](state, jnp.asarray(grasp)).pipeline_state.qpos)
    thumb, finger = 6, 4
    assert np.all(closed[:4, thumb] > 0.05) and np.all(closed[:4, finger] > 0.05)
    assert np.all(closed[4:, thumb] < -0.05) and np.all(closed[4:, finger] < -0.05)


def test_images_goal_obs_and_metrics(env, fns):
    state = fns["reset"](jax.random.split(jax.random.key(4), _B))
    img = np.asarray(state.obs["image"], float)
    assert img.std(axis=(1, 2, 3)).min() > 5  # not a blank frame
    assert not np.array_equal(img[0], img[1])
    goal = fns["goal_obs"](state)
    gimg = np.asarray(goal["image"], float)
    assert gimg.shape == img.shape
    assert np.all(np.abs(gimg - img).mean(axis=(1, 2, 3)) > 0.5)
    # The goal pose holds the ball at the target: grasp site (hence ball) on the target.
    ball = np.asarray(state.pipeline_state.qpos[:, 8:10])
    np.testing.assert_allclose(
        state.metrics["ball_target_dist"],
        np.linalg.norm(ball - np.asarray(state.info["goal"]), axis=-1),
        rtol=1e-4,
    )
    np.testing.assert_array_equal(
        state.metrics["success"],
        (np.asarray(state.metrics["ball_target_dist"]) < env.config.goal_tolerance).astype(float),
    )
    arm = np.asarray(jax.vmap(env.goal_arm)(state.info["goal"]))
    qpos = np.asarray(jax.vmap(env._qpos)(jnp.asarray(arm), state.info["goal"]))
    m = env.mj_model
    d = mujoco.MjData(m)
    grasp = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "grasp")
    for b in range(_B):
        d.qpos[:] = qpos[b]
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(d.site_xpos[grasp][[0, 2]], state.info["goal"][b], atol=2e-3)


def test_bad_actions(env, fns):
    state = fns["reset"](jax.random.split(jax.random.key(5), _B))
    with pytest.raises(ValueError, match=r"shape \[\.\.\., 5\]"):
        fns["step"](state, jnp.zeros((_B, 4)))
    bad = jnp.zeros((_B, 5)).at[2, 3].set(jnp.nan)
    with pytest.raises(ValueError, match="must be finite"):
        env.step(state, np.asarray(bad))
    flagged = fns["step"](state, bad)
    expected = np.zeros(_B)
    expected[2] = 1.0
    np.testing.assert_array_equal(flagged.metrics["invalid_action"], expected)
    assert np.all(np.isfinite(np.asarray(flagged.pipeline_state.qpos)))


def test_exploration_policy_reaches_toward_the_ball(env, fns):
    policy = manipulator_policy.ManipulatorExploration(env, p_reach=1.0, noise=0.0)
    state = fns["reset"](jax.random.split(jax.random.key(6), _B))
    ps = jax.vmap(policy.init)(jax.random.split(jax.random.key(7), _B), state)
    act = jax.jit(jax.vmap(policy.act))
    start = np.asarray(state.metrics["hand_ball_dist"])
    best = start.copy()
    for i in range(12):
        a, ps = act(jax.random.split(jax.random.key(10 + i), _B), state, ps)
        assert np.all(np.abs(np.asarray(a)) <= 1.0)
        state = fns["step"](state, a)
        best = np.minimum(best, np.asarray(state.metrics["hand_ball_dist"]))
    assert np.median(best) < 0.6 * np.median(start), (start, best)


@pytest.mark.parametrize(
    "field,value",
    [
        ("image_size", 4),
        ("physics_dt", 0.01),
        ("control_dt", 0.051),
        ("solver_iterations", 0),
        ("target_x_range", (0.3, -0.3)),
        ("ball_z_range", (0.0, 0.5)),
    ],
)
def test_bad_config(field, value):
    with pytest.raises(ValueError, match=field):
        registry.make("manipulator", **{field: value})
