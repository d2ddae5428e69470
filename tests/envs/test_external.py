"""External-env adapter (`envs.external.run_episode`): a gymnasium-style point env on the host
(numpy, dict observations with a rendered dot) driven by the jitted agent over the dot-world
stubs of tests/planning/test_agent.py."""

import jax
import numpy as np
import pytest

from tests.planning.test_agent import CELL, CELLS, dot_agent
from wmplan.envs import external
from wmplan.planning import AgentConfig


def _render(xy):
    image = np.zeros((CELLS, CELLS, 3), np.uint8)
    col, row = np.clip(np.round(np.asarray(xy) / CELL).astype(int) + CELLS // 2, 0, CELLS - 1)
    image[row, col, 0] = 255
    return image


class PointEnv:
    """gymnasium protocol: reset(seed=) -> (obs, info); step(a) -> (obs, r, term, trunc, info).

    A point in [-1, 1]^2 m starting at `start`, moved by (dx, dy) of each action; reward
    -distance to `goal`; terminated within 0.12 m of it, truncated after `limit` steps."""

    def __init__(self, start, goal, limit=100):
        self.start, self.goal, self.limit = np.asarray(start, float), np.asarray(goal, float), limit

    def _obs(self):
        return {"image": _render(self.pos), "pos": self.pos.copy()}

    def reset(self, seed=None, options=None):
        self.pos, self.t, self.seed = self.start.copy(), 0, seed
        return self._obs(), {"seed": seed}

    def step(self, action):
        assert isinstance(action, np.ndarray) and action.shape == (3,)  # host numpy, not jax
        self.pos = self.pos + np.clip(action[:2], [-0.3, -0.15], [0.3, 0.15])
        self.t += 1
        dist = float(np.linalg.norm(self.pos - self.goal))
        return self._obs(), -dist, dist < 0.12, self.t >= self.limit, {"dist": dist}


@pytest.fixture(scope="module")
def agent():
    return dot_agent(AgentConfig(horizon=2, population=32, elites=4, iterations=2, rollouts=1))


def test_episode_reaches_goal_and_terminates(agent):
    env = PointEnv(start=(0.0, 0.0), goal=(0.5, -0.3))
    out = external.run_episode(
        env, agent, {"image": _render(env.goal)}, jax.random.key(0), 10, seed=7, keep_images=True
    )
    assert out["terminated"] and not out["truncated"] and 1 <= out["steps"] <= 10
    t = out["steps"]
    assert out["actions"].shape == (t, 3) and out["rewards"].shape == (t,)
    assert out["images"].shape == (t + 1, CELLS, CELLS, 3) and len(out["infos"]) == t + 1
    assert out["infos"][0] == {"seed": 7} and out["infos"][-1]["dist"] < 0.12
    assert out["rewards"][-1] > out["rewards"][0]  # closer at the end
    assert not out["all_nonfinite"].any() and np.all(np.isfinite(out["predicted_cost"]))
    again = external.run_episode(env, agent, _render(env.goal), jax.random.key(0), 10)
    np.testing.assert_array_equal(again["actions"], out["actions"])  # reproducible


def test_truncation_action_fn_and_errors(agent):
    env = PointEnv(start=(0.0, 0.0), goal=(0.9, 0.9), limit=2)
    seen = []

    def action_fn(a):
        seen.append(a)
        return a * 0.5

    out = external.run_episode(
        env, agent, _render(env.goal), jax.random.key(1), 5, action_fn=action_fn
    )
    assert out["truncated"] and not out["terminated"] and out["steps"] == 2 and len(seen) == 2
    np.testing.assert_allclose(env.pos, 0.5 * (seen[0] + seen[1])[:2], atol=1e-6)
    with pytest.raises(ValueError, match="max_steps"):
        external.run_episode(env, agent, _render(env.goal), jax.random.key(0), 0)
    small = np.zeros((8, 8, 3), np.uint8)
    with pytest.raises(ValueError, match="goal_obs must be u8 \\[21, 21, 3\\]"):
        external.run_episode(env, agent, small, jax.random.key(0), 2)
    with pytest.raises(ValueError, match="^obs must be u8"):
        crop = lambda o: o["image"][:8]  # noqa: E731
        external.run_episode(
            env, agent, {"image": _render(env.goal)}, jax.random.key(0), 2, obs_fn=crop
        )
