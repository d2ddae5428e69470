"""Every registered task: jit reset/step, shapes and dtypes, no NaN, bad inputs."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmplan.envs import registry

_SIZE = 16  # tiny images keep compile and run time small


@pytest.fixture(scope="module", params=registry.ALL_TASKS)
def task(request):
    env = registry.make(request.param, image_size=_SIZE)
    reset = jax.jit(env.reset)
    step = jax.jit(env.step)
    return env, reset, step


def test_registry_is_sorted_and_complete():
    assert list(registry.ALL_TASKS) == sorted(registry.ALL_TASKS)
    assert {"nav", "push", "manipulator"} <= set(registry.ALL_TASKS)


def test_unknown_task_and_field_raise():
    with pytest.raises(ValueError, match="unknown task 'nope'"):
        registry.make("nope")
    with pytest.raises(ValueError, match="unknown config field 'colour'"):
        registry.make("nav", colour=1)
    with pytest.raises(ValueError, match="image_size"):
        registry.make("nav", image_size="big")


def test_reset_step_shapes_and_finite(task):
    env, reset, step = task
    state = reset(jax.random.key(0))
    assert state.obs["image"].shape == (_SIZE, _SIZE, 3)
    assert state.obs["image"].dtype == jnp.uint8
    assert state.obs["pose"].shape == (3,)
    assert state.obs["proprio"].ndim == 1
    assert env.action_low.shape == env.action_high.shape == (env.action_size,)
    assert np.all(env.action_low < env.action_high)
    key = jax.random.key(1)
    for _ in range(3):
        key, sub = jax.random.split(key)
        a = jax.random.uniform(
            sub, (env.action_size,), minval=env.action_low, maxval=env.action_high
        )
        state = step(state, a)
        for name, leaf in {**state.obs, **state.metrics}.items():
            assert np.all(np.isfinite(np.asarray(leaf, np.float32))), name
        assert np.isfinite(float(state.reward))
    assert float(state.metrics["invalid_action"]) == 0.0
    spec = env.observation_spec()
    assert {k: v.shape for k, v in spec.items()} == {k: v.shape for k, v in state.obs.items()}


def test_bad_actions(task):
    env, reset, step = task
    state = reset(jax.random.key(0))
    with pytest.raises(ValueError, match=f"shape \\[..., {env.action_size}\\]"):
        step(state, jnp.zeros(env.action_size + 1))
    bad = np.zeros(env.action_size, np.float32)
    bad[0] = np.nan
    with pytest.raises(ValueError, match="must be finite"):
        env.step(state, bad)
    # Inside jit a NaN action cannot raise: it is zeroed and flagged.
    flagged = step(state, jnp.asarray(bad))
    assert float(flagged.metrics["invalid_action"]) == 1.0
    assert np.all(np.isfinite(np.asarray(flagged.obs["pose"])))


def test_vmapped_batch_matches_single(task):
    env, reset, step = task
    # threefry explicitly: its streams do not depend on vmap (the suite's default rbg's do)
    keys = jax.random.split(jax.random.key(3, impl="threefry2x32"), 2)
    batch = jax.jit(jax.vmap(env.reset))(keys)
    single = reset(keys[1])
    np.testing.assert_allclose(batch.obs["pose"][1], single.obs["pose"], atol=1e-5)
    assert batch.obs["image"].shape == (2, _SIZE, _SIZE, 3)


def test_observe_rerenders_the_state(task):
    env, reset, _ = task
    state = reset(jax.random.key(5))
    again = jax.jit(env.observe)(state)
    assert set(again) == set(state.obs)
    np.testing.assert_array_equal(again["image"], state.obs["image"])


def test_importing_the_tasks_prints_nothing():
    """MJX's missing optional Warp backend and dm_control's OpenGL probe stay quiet."""
    import subprocess
    import sys

    code = "import wmplan.envs.nav, wmplan.envs.push, wmplan.envs.manipulator"
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "MUJOCO_GL")}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    )
    assert out.stdout == "" and "Failed to import" not in out.stderr
    assert "GLFWError" not in out.stderr
