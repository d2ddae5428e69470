"""Planning agent (CompACT Sec. H, Alg. 1 as MPC): shapes, determinism, the executed action is
the cheapest candidate's first step, one compilation, non-finite costs fall back to the mean,
boundary errors, and an oracle "dot world" (tokens = the robot's grid cell, so the latent
cost is the distance to the goal) in which the first action must head for the goal.

The dot-world stubs (`DotTokenizer`, `DotWorldModel`, `dot_image`) are also used by
tests/planning/test_mpc.py and tests/envs/test_external.py.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmplan.planning import Agent, AgentConfig, AgentState, costs
from wmplan.tokenizers.fsq import FSQ
from wmplan.tokenizers.registry import make_tokenizer
from wmplan.world_models.registry import make_world_model

# -- dot world: an analytic tokenizer + world model --------------------------------------------
CELLS, CELL = 21, 0.1  # a 21 x 21 grid of 0.1 m cells: x, y in [-1, 1] m; cell 10 = 0 m


def dot_image(xy):
    """u8 [21, 21, 3] with one red pixel at the cell of xy f32 [2] (row = y, col = x)."""
    idx = jnp.clip(jnp.round(jnp.asarray(xy) / CELL).astype(jnp.int32) + CELLS // 2, 0, 20)
    return jnp.zeros((CELLS, CELLS, 3), jnp.uint8).at[idx[1], idx[0], 0].set(255)


class DotTokenizer:
    """Two tokens per image: the (x, y) cell of the dot; FSQ levels (21,), so the code step is
    0.1 and Eq. 3 (L1, mean over the 2 tokens) is half the Manhattan distance in metres."""

    image_size, num_tokens, vocab_size = CELLS, 2, CELLS
    fsq = FSQ((CELLS,))

    def encode(self, params, images):  # u8 [B, S, S, 3] -> i32 [B, 2]
        red = images[..., 0].astype(jnp.int32)
        col = jnp.argmax(jnp.max(red, axis=1), axis=-1)
        row = jnp.argmax(jnp.max(red, axis=2), axis=-1)
        return jnp.stack([col, row], -1).astype(jnp.int32)

    def decode(self, params, tokens, key):  # i32 [B, 2] -> u8 [B, S, S, 3]
        xy = (tokens - CELLS // 2).astype(jnp.float32) * CELL
        return jax.vmap(dot_image)(xy)


class DotWorldModel:
    """Deterministic holonomic kinematics in the world frame: the cell of the last history
    frame plus the cumulative (dx, dy) of the actions (dyaw ignored), re-quantised."""

    context, num_tokens, vocab_size, action_dim = 2, 2, CELLS, 3
    fsq = FSQ((CELLS,))

    def rollout(self, params, history, actions, key):  # -> i32 [B, H, 2]
        start = (history[:, -1] - CELLS // 2).astype(jnp.float32) * params["cell"]
        xy = start[:, None] + jnp.cumsum(actions[..., :2], axis=1)
        idx = jnp.round(xy / params["cell"]).astype(jnp.int32) + CELLS // 2
        return jnp.clip(idx, 0, CELLS - 1)


DOT_PARAMS = {"cell": jnp.float32(CELL)}


def dot_agent(config, **kwargs):
    kwargs.setdefault("compiler_options", {"xla_backend_optimization_level": 0})
    return Agent(DotTokenizer(), None, DotWorldModel(), DOT_PARAMS, config, **kwargs)


# -- tiny real models ----------------------------------------------------------------------
_SIZE, _N, _P, _M, _H = 16, 4, 8, 2, 2
_CONFIG = AgentConfig(horizon=_H, population=_P, elites=2, iterations=1, rollouts=_M)
# Test-only compile-speed knob: XLA's backend optimisations cost more than these tiny
# programs ever run for.
FAST = {"xla_backend_optimization_level": 0}


def _random_params(init, scale, seed, *args):
    """Random host arrays of init's shapes: no init program is compiled, and the world
    model's adaLN-Zero gates and zero head (constant logits when fresh) are non-zero."""
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(init, *args)
    return jax.tree.map(lambda s: (scale * rng.normal(size=s.shape)).astype(s.dtype), shapes)


@pytest.fixture(scope="module")
def real():
    tok = make_tokenizer("target", "tiny", image_size=_SIZE, grid=2, levels=(4, 4))
    wm = make_world_model("nav", "tiny", num_tokens=_N, levels=(4, 4), vocab_size=16)
    images = np.random.default_rng(0).integers(0, 256, (3, _SIZE, _SIZE, 3)).astype(np.uint8)
    tok_params = _random_params(tok.init, 0.2, 1, jax.random.key(0), images[:1])
    wm_params = _random_params(wm.init, 0.1, 2, jax.random.key(0))
    agent = Agent(tok, tok_params, wm, wm_params, _CONFIG, compiler_options=FAST)
    state = agent.init(images[0], images[1])
    return agent, state, images


def test_act_shapes_and_finite(real):
    agent, state, images = real
    assert state.history.shape == (4, _N) and state.goal.shape == (_N,)
    np.testing.assert_array_equal(state.history, np.broadcast_to(state.history[0], (4, _N)))
    action, new, info = agent.act(state, images[2], None, jax.random.key(2))
    assert action.shape == (3,) and action.dtype == jnp.float32
    assert np.all(np.isfinite(action))
    assert info["plan"].shape == (_H, 3) and info["decision"].shape == (3,)
    assert info["candidate_costs"].shape == (_P,) and info["candidates"].shape == (_P, 3)
    assert info["predicted"].shape == (_M, _H, _N) and info["cost"].shape == ()
    assert info["iteration_best_cost"].shape == (1,) and not bool(info["all_nonfinite"])
    assert int(new.step) == 1
    # the new observation slid into the history; the goal tokens are kept
    np.testing.assert_array_equal(new.history[:-1], state.history[1:])
    np.testing.assert_array_equal(new.history[-1], agent.init(images[2], images[2]).goal)
    np.testing.assert_array_equal(new.goal, state.goal)


def test_act_is_deterministic_and_compiles_once(real):
    agent, state, images = real
    a1, s1, i1 = agent.act(state, images[2], None, jax.random.key(3))
    a2, s2, i2 = agent.act(state, images[2], None, jax.random.key(3))
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(i1["candidate_costs"], i2["candidate_costs"])
    a3, _, _ = agent.act(s1, images[0], None, jax.random.key(4))
    assert np.all(np.isfinite(a3))
    assert agent._act_jit._cache_size() == 1  # new states, images and keys: no recompile


def test_action_is_first_step_of_cheapest_candidate(real):
    agent, state, images = real
    action, new, info = agent.act(state, images[2], None, jax.random.key(5))
    c = np.asarray(info["candidate_costs"])
    best = int(np.argmin(c))
    assert int(info["best_index"]) == best and float(info["cost"]) == c.min()
    np.testing.assert_array_equal(info["decision"], info["candidates"][best])
    plan = agent.parametrization.to_actions(info["candidates"][best])
    np.testing.assert_allclose(info["plan"], plan, rtol=1e-6)
    np.testing.assert_array_equal(action, info["plan"][0])
    # warm start: the executed straight line, shifted by one step (same endpoint)
    np.testing.assert_allclose(
        new.mean, agent.parametrization.shift(info["decision"], 1), rtol=1e-6
    )
    # the candidate's cost is Eq. 3 of its rollouts' final frames against the goal, mean over M
    d = costs.latent_cost(agent.tokenizer.fsq, info["predicted"], state.goal)
    np.testing.assert_allclose(float(info["cost"]), float(jnp.mean(d)), rtol=1e-5)


def test_boundary_errors(real):
    agent, state, images = real
    small = np.zeros((8, 8, 3), np.uint8)
    with pytest.raises(ValueError, match="goal_obs must be u8 \\[16, 16, 3\\]"):
        agent.init(images[0], small)
    with pytest.raises(ValueError, match="goal_obs"):
        agent.act(state, images[0], small, jax.random.key(0))
    with pytest.raises(ValueError, match="obs must be .*dtype"):
        agent.act(state, images[0].astype(np.float32), None, jax.random.key(0))
    wm8 = make_world_model("nav", "tiny", levels=(4, 4), vocab_size=16)  # 8 tokens per frame
    with pytest.raises(ValueError, match="world_model predicts frames of 8 tokens .* emits 4"):
        Agent(agent.tokenizer, agent.params[0], wm8, None, _CONFIG)
    with pytest.raises(ValueError, match="vocabulary"):
        wm_v = make_world_model("nav", "tiny", num_tokens=_N)
        Agent(agent.tokenizer, agent.params[0], wm_v, None, _CONFIG)
    with pytest.raises(ValueError, match="config.max_step"):
        Agent(
            agent.tokenizer,
            agent.params[0],
            agent.world_model,
            None,
            AgentConfig(parametrization="free", max_step=(0.3, 0.15)),
        )
    with pytest.raises(ValueError, match="decode_steps"):  # the target decoder has no steps
        Agent(
            agent.tokenizer,
            agent.params[0],
            agent.world_model,
            None,
            dataclasses.replace(_CONFIG, cost="pixel", decode_steps=4),
        )
    with pytest.raises(ValueError, match="AgentConfig.elites"):
        AgentConfig(population=4, elites=5)
    with pytest.raises(ValueError, match="AgentConfig.cost"):
        AgentConfig(cost="lpips")


# -- dot world -----------------------------------------------------------------------------
def _dot_state(agent, start, goal):
    return agent.init(dot_image(jnp.asarray(start)), dot_image(jnp.asarray(goal)))


def test_oracle_first_action_heads_for_goal():
    """Latent cost = distance to the goal cell: CEM finds the straight line to the goal, so
    the first action is 1/H of the offset (0.6, 0.3) m."""
    config = AgentConfig(horizon=3, population=64, elites=6, iterations=3, rollouts=1)
    agent = dot_agent(config)
    state = _dot_state(agent, (0.0, 0.0), (0.6, 0.3))
    action, _, info = agent.act(state, dot_image(jnp.zeros(2)), None, jax.random.key(0))
    assert float(info["cost"]) <= 0.05  # at most one cell off (L1 code step 0.1 / 2 tokens)
    np.testing.assert_allclose(action[:2], [0.2, 0.1], atol=0.035)
    # the same goal given to act directly, with the opposite goal in the state
    state_far = _dot_state(agent, (0.0, 0.0), (-0.6, -0.3))
    goal = dot_image(jnp.array([0.6, 0.3]))
    action2, new, _ = agent.act(state_far, dot_image(jnp.zeros(2)), goal, jax.random.key(0))
    np.testing.assert_allclose(action2, action, atol=1e-6)
    np.testing.assert_array_equal(new.goal, state.goal)


def test_vmapped_act_over_episodes():
    agent = dot_agent(dataclasses.replace(_CONFIG, population=16, elites=4))
    starts, goals = jnp.array([[0.0, 0.0], [0.3, -0.2]]), jnp.array([[0.5, 0.0], [0.0, 0.0]])
    images, goal_images = jax.vmap(dot_image)(starts), jax.vmap(dot_image)(goals)
    states = jax.vmap(agent.init_with, (None, 0, 0))(agent.params, images, goal_images)
    act = jax.jit(jax.vmap(agent.act_with, (None, 0, 0, None, 0)), compiler_options=FAST)
    actions, new, info = act(
        agent.params, states, images, None, jax.random.split(jax.random.key(0), 2)
    )
    assert actions.shape == (2, 3) and info["candidate_costs"].shape == (2, 16)
    assert isinstance(new, AgentState) and new.history.shape == (2, 2, 2)
    assert actions[0, 0] > 0 and actions[1, 0] < 0 and actions[1, 1] > 0  # toward each goal


def test_nonfinite_costs_fall_back_to_mean():
    def nan_cost(predicted, goal, actions):
        return jnp.full(predicted.shape[0], jnp.nan)

    config = dataclasses.replace(_CONFIG, population=8, parametrization="free", horizon=3)
    agent = dot_agent(config, cost_fn=nan_cost)
    state = _dot_state(agent, (0.0, 0.0), (0.5, 0.0))
    state = state.replace(mean=jnp.full((3, 3), 0.05))
    action, new, info = agent.act(state, dot_image(jnp.zeros(2)), None, jax.random.key(0))
    assert bool(info["all_nonfinite"]) and np.isposinf(info["cost"])
    assert np.all(np.isposinf(info["candidate_costs"]))
    np.testing.assert_allclose(action, [0.05, 0.05, 0.05])  # the mean's first step, not NaN
    np.testing.assert_allclose(new.mean, [[0.05] * 3, [0.05] * 3, [0.0] * 3])  # shifted

    def half_nan(predicted, goal, actions):  # every even candidate NaN (M = 2 rollouts each)
        ok = costs.latent_cost(DotTokenizer.fsq, predicted, goal)
        return jnp.where((jnp.arange(predicted.shape[0]) // _M) % 2 == 0, jnp.nan, ok)

    agent = dot_agent(config, cost_fn=half_nan)
    action, _, info = agent.act(state, dot_image(jnp.zeros(2)), None, jax.random.key(1))
    assert not bool(info["all_nonfinite"]) and int(info["best_index"]) % 2 == 1
    assert np.isfinite(info["cost"]) and np.all(np.isfinite(action))
    np.testing.assert_allclose(info["plan"], info["candidates"][info["best_index"]])


def test_pixel_cost_decodes_final_frame():
    """Pixel MSE of decoded dot images: 0 on the goal cell, 2 / (21 * 21 * 3) elsewhere."""
    config = dataclasses.replace(_CONFIG, population=16, elites=4, cost="pixel", warm_start=False)
    agent = dot_agent(config)
    state = _dot_state(agent, (0.0, 0.0), (0.1, 0.0))
    action, new, info = agent.act(state, dot_image(jnp.zeros(2)), None, jax.random.key(0))
    history = jnp.broadcast_to(state.history[-1], (16, 2, 2))
    cells = DotWorldModel().rollout(
        DOT_PARAMS, history, agent.parametrization.to_actions(info["candidates"]), None
    )[:, -1]
    hit = np.all(np.asarray(cells) == np.asarray(state.goal), axis=-1)
    np.testing.assert_allclose(
        info["candidate_costs"], np.where(hit, 0.0, 2 / (21 * 21 * 3)), rtol=1e-5
    )
    np.testing.assert_array_equal(new.mean, np.zeros(3))  # no warm start


def test_pixel_cost_decodes_the_goal_once_at_init():
    """The decoded goal lives in the state: `act` does not decode it again (a counting
    tokenizer), keeps it across steps, and re-decodes only for a new `goal_obs`."""
    config = dataclasses.replace(_CONFIG, population=8, elites=2, cost="pixel")
    agent = dot_agent(config)
    latent_state = _dot_state(dot_agent(_CONFIG), (0.0, 0.0), (0.1, 0.0))
    assert latent_state.goal_image is None  # the latent cost needs no decoded goal
    state = _dot_state(agent, (0.0, 0.0), (0.1, 0.0))
    np.testing.assert_array_equal(state.goal_image, dot_image(jnp.asarray([0.1, 0.0])))

    calls = []

    class Counting(DotTokenizer):
        def decode(self, params, tokens, key):
            calls.append(tokens.shape[0])  # trace-time: one entry per decode in the program
            return super().decode(params, tokens, key)

    counting = Agent(Counting(), None, DotWorldModel(), DOT_PARAMS, config)
    _, new, _ = counting.act(state, dot_image(jnp.zeros(2)), None, jax.random.key(0))
    assert calls == [config.population * config.rollouts]  # the candidates' frames only
    np.testing.assert_array_equal(new.goal_image, state.goal_image)
    calls.clear()
    goal = dot_image(jnp.asarray([0.0, 0.2]))
    _, moved, _ = counting.act(state, dot_image(jnp.zeros(2)), goal, jax.random.key(0))
    assert sorted(calls) == [1, config.population * config.rollouts]
    np.testing.assert_array_equal(moved.goal_image, goal)


def test_from_run_uses_load_world_model(monkeypatch):
    import wmplan.train.world_model as wm_train

    def load(run_dir):
        assert run_dir == "runs/wm"
        return DotWorldModel(), DOT_PARAMS, DotTokenizer(), None

    monkeypatch.setattr(wm_train, "load_world_model", load)
    agent = Agent.from_run("runs/wm", _CONFIG, cost_fn=None)
    assert isinstance(agent.world_model, DotWorldModel) and agent.params == (None, DOT_PARAMS)
    assert agent.context == 2 and agent.image_size == CELLS and agent.config == _CONFIG
