"""nav: waypoint accuracy, walls stop the robot, layouts from seeds, determinism."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmplan.envs import nav, registry

_B, _SIZE = 8, 16


@pytest.fixture(scope="module")
def env():
    return registry.make("nav", image_size=_SIZE, topdown=True, topdown_size=_SIZE)


@pytest.fixture(scope="module")
def fns(env):
    return jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))


def _local_delta(p0, p1):
    c, s = np.cos(p0[..., 2]), np.sin(p0[..., 2])
    d = p1[..., :2] - p0[..., :2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def test_waypoint_reached_in_free_space(env, fns):
    reset, step = fns
    state = reset(jax.random.split(jax.random.key(0), _B))
    action = jnp.tile(jnp.array([0.1, -0.05, 0.2]), (_B, 1))
    nxt = step(state, action)
    free = np.asarray(nxt.metrics["collision"]) == 0
    assert free.sum() >= _B // 2  # a 10 cm move rarely touches anything
    delta = _local_delta(np.asarray(state.obs["pose"]), np.asarray(nxt.obs["pose"]))
    np.testing.assert_allclose(delta[free], np.tile([0.1, -0.05], (free.sum(), 1)), atol=2e-3)
    dyaw = np.asarray(nav.wrap_angle(nxt.obs["pose"][:, 2] - state.obs["pose"][:, 2]))
    np.testing.assert_allclose(dyaw[free], 0.2, atol=2e-3)


def test_robot_never_passes_through_walls(env, fns):
    """Full-speed driving into walls and obstacles: penetration stays below one substep."""
    reset, step = fns
    state = reset(jax.random.split(jax.random.key(1), _B))
    high = jnp.asarray(env.action_high)
    key = jax.random.key(2)
    ids = env._solid
    r = env.config.robot_radius
    hits, worst = 0, np.inf
    for _ in range(25):
        key, k = jax.random.split(key)
        # mostly full-speed forward with random turns: the robot spends time against walls
        turn = jax.random.uniform(k, (_B,), minval=-1.0, maxval=1.0) * high[2]
        action = jnp.stack([jnp.full((_B,), high[0]), jnp.zeros(_B), turn], -1)
        state = step(state, action)
        scene = state.info["scene"]
        pose = np.asarray(state.obs["pose"])
        for b in range(_B):
            pos = np.asarray(scene.geom_pos[b, ids])
            size = np.asarray(scene.geom_size[b, ids])
            quat = np.asarray(scene.geom_quat[b, ids])
            yaw = 2 * np.arctan2(quat[:, 3], quat[:, 0])
            d = np.asarray(
                nav.box_clearance(jnp.asarray(pose[b : b + 1, :2]), pos[:, :2], size[:, :2], yaw)
            )[0]
            d = np.where(pos[:, 2] > 0, d, np.inf)  # removed walls sit under the floor
            worst = min(worst, d.min())
        hits += int(np.asarray(state.metrics["collision"]).sum())
        assert np.all(np.abs(pose[:, :2]) < env.config.arena_half - r + 0.02)
    assert hits > 0  # the test really drove into walls
    # MJX detects sphere-box contacts only on overlap, so the robot may sink into a wall by
    # the distance of one physics substep at full speed (~3.75 cm), never further.
    step_len = 1.25 * max(env.config.max_step[:2]) / env.config.control_dt * env.config.physics_dt
    assert worst > r - step_len - 0.005, worst


def test_layouts_are_seeded_and_splits_disjoint():
    train = registry.make("nav", image_size=_SIZE)
    held = registry.make("nav", image_size=_SIZE, layout_split="heldout")
    keys = jax.random.split(jax.random.key(5), 64)
    tid = np.asarray(jax.vmap(train.layout_id_from_key)(keys))
    hid = np.asarray(jax.vmap(held.layout_id_from_key)(keys))
    assert tid.max() < train.config.num_layouts
    assert hid.min() >= nav.HELDOUT_OFFSET
    s0, s0b, s1 = (train.make_scene(jnp.int32(i)) for i in (3, 3, 4))
    np.testing.assert_array_equal(s0.geom_pos, s0b.geom_pos)  # same id, same layout
    assert not np.allclose(s0.geom_pos, s1.geom_pos)
    assert not np.allclose(s0.floor_tiles, s1.floor_tiles)
    other_seed = registry.make("nav", image_size=_SIZE, layout_seed=7).make_scene(jnp.int32(3))
    assert not np.allclose(s0.geom_pos, other_seed.geom_pos)


def test_reset_is_deterministic_and_images_informative(env, fns):
    reset, _ = fns
    keys = jax.random.split(jax.random.key(9), _B)
    a, b = reset(keys), reset(keys)
    np.testing.assert_array_equal(a.obs["image"], b.obs["image"])
    np.testing.assert_array_equal(a.obs["pose"], b.obs["pose"])
    img = np.asarray(a.obs["image"]).astype(float)
    assert img.std(axis=(1, 2, 3)).min() > 5  # not a blank frame
    assert not np.array_equal(img[0], img[1])  # different layouts/poses look different
    assert a.obs["topdown"].shape == (_B, _SIZE, _SIZE, 3)


def test_goal_obs_and_metrics(env):
    state = jax.jit(env.reset)(jax.random.key(4))
    goal = jax.jit(env.goal_obs)(state)
    assert goal["image"].shape == state.obs["image"].shape
    np.testing.assert_allclose(goal["pose"][:2], state.info["goal"][:2], atol=1e-5)
    # the camera moved with the robot (a stale camera would show the start view again)
    assert not np.array_equal(goal["image"], state.obs["image"])
    dist = np.linalg.norm(np.asarray(state.obs["pose"][:2] - state.info["goal"][:2]))
    np.testing.assert_allclose(float(state.metrics["goal_dist"]), dist, rtol=1e-5)


def test_exploration_policy_moves_within_bounds(env, fns):
    reset, step = fns
    policy = env.exploration_policy()
    state = reset(jax.random.split(jax.random.key(6), _B))
    keys = jax.random.split(jax.random.key(7), _B)
    ps = jax.vmap(policy.init)(keys, state)
    act = jax.jit(jax.vmap(policy.act))
    start = np.asarray(state.obs["pose"])
    for i in range(6):
        a, ps = act(jax.random.split(jax.random.key(i), _B), state, ps)
        assert np.all(np.abs(np.asarray(a)) <= env.action_high + 1e-6)
        state = step(state, a)
    moved = np.linalg.norm(np.asarray(state.obs["pose"])[:, :2] - start[:, :2], axis=-1)
    assert np.median(moved) > 0.2


@pytest.mark.parametrize(
    "field,value",
    [
        ("image_size", 2),
        ("layout_split", "test"),
        ("control_dt", 0.31),
        ("max_step", (0.1, 0.1)),
        ("door_width", 0.2),
    ],
)
def test_bad_config(field, value):
    with pytest.raises(ValueError, match=field):
        registry.make("nav", **{field: value})
