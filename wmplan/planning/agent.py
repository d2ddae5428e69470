"""The planning agent: tokenizer + world model + cost + CEM behind one jitted ``act``
(CompACT Sec. H, Algorithm 1; NWM's planning protocol, run as receding-horizon MPC).

One call of ``act(agent_state, obs, goal_obs, key)`` is one jitted program:

1. encode the observation (u8 [H, W, 3] -> tokens i32 [N]) and slide it into the history
   window of tau = ``world_model.context`` frames;
2. run I CEM iterations (`cem.ask` / `cem.tell` under one `lax.scan`): each samples P
   candidate decisions (a straight-line endpoint (u_x, u_y, phi) or a free action sequence,
   `parametrize`), turns them into action sequences [H, A], and rolls every candidate out M
   times through the world model in *one* batched call of batch P * M (the history is
   broadcast; row p * M + m is rollout m of candidate p);
3. scores each rollout by the latent distance of the final predicted frame to the goal
   tokens (Eq. 3), or by a pixel distance after decoding it (Alg. 1 l. 15-17), averages the
   M rollouts (l. 19) and refits the Gaussian to the K elites (l. 21-24);
4. executes the first action of the last iteration's cheapest candidate (l. 26; receding
   horizon) and, with ``warm_start``, keeps that plan shifted by one step as the next mean.

If every candidate of the last iteration has a non-finite cost, the agent executes the
current CEM mean instead and sets ``info["all_nonfinite"]``; actions are never NaN.

The agent is pure: `AgentState` goes in and comes out, parameters are arguments of the
jitted function (``act_with``), so ``jax.vmap(agent.act_with, (None, 0, 0, None, 0))`` runs
many episodes at once (`wmplan.planning.mpc`) and a new checkpoint of the same shapes does
not recompile.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from wmplan.planning import cem, costs
from wmplan.planning.agent_config import (  # noqa: F401  (re-exported)
    COSTS,
    PARAMETRIZATION_NAMES,
    AgentConfig,
    manipulation_config,
    run_config,
)

CostHook = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


@struct.dataclass
class AgentState:
    """What the agent carries between steps of one episode (S: the decision shape)."""

    history: jax.Array  # i32 [tau, N]  last tau observations' tokens, oldest first
    goal: jax.Array  # i32 [N]  goal tokens (encoded once, by `init`)
    mean: jax.Array  # f32 [*S]  initial CEM mean of the next plan (warm start)
    step: jax.Array  # i32 []  number of `act` calls so far
    # f32 [S, S, 3] the decoded goal tokens (pixel cost only; decoded once, by `init`)
    goal_image: jax.Array | None = None


def _check_image(name: str, image: Any, size: int) -> jax.Array:
    shape, dtype = getattr(image, "shape", None), getattr(image, "dtype", None)
    expected = f"u8 [{size}, {size}, 3] (the tokenizer's image size)"
    if shape is None or tuple(shape) != (size, size, 3):
        raise ValueError(f"{name} must be {expected}; got shape {shape}")
    if dtype != jnp.uint8:
        raise ValueError(f"{name} must be {expected}; got dtype {dtype}")
    return jnp.asarray(image)


class Agent:
    """Goal-conditioned MPC agent: CEM over a world model in token space (module docstring).

    Usage::

        agent = Agent(tok, tok_params, wm, wm_params, AgentConfig())
        state = agent.init(obs["image"], goal_obs["image"])
        action, state, info = agent.act(state, obs["image"], None, key)   # one jit

    Attributes:
      params: ``(tok_params, wm_params)``, the first argument of the pure ``init_with`` /
        ``act_with``.
      parametrization: the `parametrize` object of ``config``.
      cem_params: the `cem.CEMParams` of every plan.
      context, num_tokens, action_dim, image_size: tau, N, A and the image side.
    """

    def __init__(
        self,
        tokenizer: Any,
        tok_params: Any,
        world_model: Any,
        wm_params: Any,
        config: AgentConfig | None = None,
        *,
        cost_fn: CostHook | None = None,
        compiler_options: dict[str, Any] | None = None,
    ):
        """Checks that the parts fit together and jits ``act`` once.

        Args:
          tokenizer: ``encode(params, u8 [B, S, S, 3]) -> i32 [B, N]``, ``decode(params,
            tokens, key[, steps=])``, ``fsq``, ``num_tokens``, ``vocab_size``, ``image_size``.
          tok_params: its parameters.
          world_model: ``rollout(params, history i32 [B, tau, N], actions f32 [B, H, A], key)
            -> i32 [B, H, N]``, ``context``, ``num_tokens``, ``vocab_size``, ``action_dim``.
          wm_params: its parameters.
          config: AgentConfig (default: the paper's).
          cost_fn: optional hook replacing the configured cost: ``(predicted i32 [B, H, N],
            goal i32 [N], actions f32 [B, H, A]) -> f32 [B]`` with B = N_pop * M (e.g. an
            `costs.energy` of the latent cost and collision terms).
          compiler_options: XLA options of the two jits (``init``, ``act``), e.g. a lower
            backend optimisation level for CPU tests.

        Raises:
          ValueError naming the argument: token count, vocabulary or FSQ levels of the
          tokenizer and the world model disagree; the action size of the parametrisation is
          not the world model's; a pixel cost with a tokenizer that cannot decode.
        """
        config = AgentConfig() if config is None else config
        if not isinstance(config, AgentConfig):
            raise ValueError(f"config must be an AgentConfig; got {type(config).__name__}")
        n_tok, n_wm = int(tokenizer.num_tokens), int(world_model.num_tokens)
        if n_tok != n_wm:
            raise ValueError(
                f"world_model predicts frames of {n_wm} tokens but the tokenizer emits {n_tok} "
                f"tokens per image; build the world model for this tokenizer "
                f"(world_models.registry.for_tokenizer)"
            )
        v_tok, v_wm = int(tokenizer.vocab_size), int(world_model.vocab_size)
        if v_tok != v_wm:
            raise ValueError(
                f"world_model has a vocabulary of {v_wm} token ids but the tokenizer's is {v_tok}"
            )
        wm_fsq = getattr(world_model, "fsq", None)
        if wm_fsq is not None and tuple(wm_fsq.levels) != tuple(tokenizer.fsq.levels):
            raise ValueError(
                f"world_model's FSQ levels {tuple(wm_fsq.levels)} differ from the tokenizer's "
                f"{tuple(tokenizer.fsq.levels)}"
            )
        self.parametrization = config.make_parametrization()
        a_plan, a_wm = self.parametrization.action_dim, int(world_model.action_dim)
        if a_plan != a_wm:
            raise ValueError(
                f"config.max_step gives actions of size {a_plan} but world_model takes actions "
                f"of size {a_wm}"
            )
        if config.decode_steps is not None and config.cost == "pixel":
            if "steps" not in inspect.signature(tokenizer.decode).parameters:
                raise ValueError(
                    "config.decode_steps is set but tokenizer.decode takes no `steps` "
                    "(only compact tokenizers decode iteratively); leave it None"
                )
        self.tokenizer, self.world_model, self.config = tokenizer, world_model, config
        self.cost_fn = cost_fn
        self.params = (tok_params, wm_params)
        self.cem_params = self.parametrization.cem_params(
            population=config.population,
            elites=config.elites,
            iterations=config.iterations,
            rollouts=config.rollouts,
            momentum=config.momentum,
        )
        self.context, self.num_tokens = int(world_model.context), n_tok
        self.action_dim, self.image_size = a_wm, int(tokenizer.image_size)
        options = None if compiler_options is None else dict(compiler_options)
        self._init_jit = jax.jit(self.init_with, compiler_options=options)
        self._act_jit = jax.jit(self.act_with, compiler_options=options)

    @classmethod
    def from_run(cls, wm_run_dir: str, config: AgentConfig | None = None, **kwargs) -> Agent:
        """An agent over a trained world-model run (and the tokenizer run it names), via
        `wmplan.train.world_model.load_world_model`; ``kwargs`` go to the constructor.
        `config` None: `run_config` (nav: the paper's planner; manip: free action sequences
        within the training data's bounds)."""
        from wmplan.train.world_model import load_world_model

        wm, wm_params, tok, tok_params = load_world_model(wm_run_dir)
        config = run_config(wm_run_dir, wm) if config is None else config
        return cls(tok, tok_params, wm, wm_params, config, **kwargs)

    # -- public, jitted -------------------------------------------------------------------
    def init(self, obs: jax.Array, goal_obs: jax.Array) -> AgentState:
        """The state of a new episode (jitted): ``init_with(self.params, obs, goal_obs)``."""
        return self._init_jit(self.params, obs, goal_obs)

    def act(
        self, agent_state: AgentState, obs: jax.Array, goal_obs: jax.Array | None, key: jax.Array
    ) -> tuple[jax.Array, AgentState, dict[str, jax.Array]]:
        """Plan and return the next action (one jitted program; see `act_with`)."""
        return self._act_jit(self.params, agent_state, obs, goal_obs, key)

    def lower_act(
        self, agent_state: AgentState, obs: jax.Array, goal_obs: jax.Array | None, key: jax.Array
    ) -> Any:
        """`act`'s program lowered for these arguments (`.compile()` it for XLA's cost and
        memory analyses; the compiled program is called as ``compiled(agent.params, agent_state,
        obs, goal_obs, key)``)."""
        return self._act_jit.lower(self.params, agent_state, obs, goal_obs, key)

    # -- pure -----------------------------------------------------------------------------
    def _encode(self, tok_params: Any, image: jax.Array) -> jax.Array:
        return jnp.asarray(self.tokenizer.encode(tok_params, image[None])[0], jnp.int32)

    def init_with(self, params: Any, obs: jax.Array, goal_obs: jax.Array) -> AgentState:
        """Encode the first observation (repeated tau times as the history) and the goal.

        Args:
          params: ``(tok_params, wm_params)`` (`Agent.params`).
          obs: u8 [S, S, 3] first observation.
          goal_obs: u8 [S, S, 3] goal observation.

        Returns:
          AgentState (history i32 [tau, N], goal i32 [N], mean = the default decision).

        Raises:
          ValueError naming `obs` / `goal_obs` for an image of another shape or dtype.
        """
        obs = _check_image("obs", obs, self.image_size)
        goal_obs = _check_image("goal_obs", goal_obs, self.image_size)
        tok_params, _ = params
        tokens = self._encode(tok_params, obs)
        goal = self._encode(tok_params, goal_obs)
        return AgentState(
            history=jnp.broadcast_to(tokens, (self.context, self.num_tokens)),
            goal=goal,
            mean=self.cem_params.init_mean,
            step=jnp.zeros((), jnp.int32),
            goal_image=self.goal_image(tok_params, goal),
        )

    def goal_image(self, tok_params: Any, goal: jax.Array) -> jax.Array | None:
        """The decoded goal f32 [S, S, 3] the pixel cost compares with (Alg. 1 l. 16), or
        None for the latent cost or a `cost_fn` hook. A fixed key: the decoded goal is the
        same in every `act` of an episode (a compact decoder samples)."""
        if self.cost_fn is not None or self.config.cost != "pixel":
            return None
        key = jax.random.key(0)
        return self._decode(tok_params, goal[None], key)[0]

    def _check_state(self, state: Any) -> None:
        if not isinstance(state, AgentState):
            raise ValueError(f"agent_state must be an AgentState (see init); got {type(state)}")
        expected = {
            "history": (self.context, self.num_tokens),
            "goal": (self.num_tokens,),
            "mean": self.cem_params.shape,
        }
        for name, shape in expected.items():
            got = tuple(jnp.shape(getattr(state, name)))
            if got != shape:
                raise ValueError(
                    f"agent_state.{name} must have shape {list(shape)}; got {list(got)}"
                )

    def _rollout_costs(self, params, history, goal, goal_image, candidates, key):
        """Mean cost over M rollouts of each candidate: f32 [P] (+ tokens [P * M, H, N])."""
        tok_params, wm_params = params
        cfg, m = self.config, self.cem_params.rollouts
        b = self.cem_params.population * m
        actions = self.parametrization.to_actions(cem.repeat_rollouts(candidates, m))
        k_wm, k_decode = jax.random.split(key)
        batch_history = jnp.broadcast_to(history, (b, *history.shape))  # i32 [P*M, tau, N]
        predicted = self.world_model.rollout(wm_params, batch_history, actions, k_wm)
        if self.cost_fn is not None:
            raw = self.cost_fn(predicted, goal, actions)
        elif cfg.cost == "latent":
            raw = costs.latent_cost(
                self.tokenizer.fsq, predicted, goal, final_only=cfg.final_only, ord=cfg.latent_ord
            )
        else:
            frames = predicted[:, -1:] if cfg.final_only else predicted  # i32 [B, h, N]
            images = self._decode(tok_params, frames.reshape(-1, self.num_tokens), k_decode)
            images = images.reshape((*frames.shape[:2], *images.shape[1:]))
            raw = jnp.mean(costs.pixel_cost(images, goal_image, metric=cfg.pixel_metric), -1)
        raw = jnp.asarray(raw, jnp.float32)
        if raw.shape != (b,):
            raise ValueError(f"cost_fn must return f32 [P * M] = [{b}]; got {list(raw.shape)}")
        return costs.mean_over_rollouts(raw, m), predicted

    def _decode(self, tok_params, tokens, key):
        kwargs = {} if self.config.decode_steps is None else {"steps": self.config.decode_steps}
        return self.tokenizer.decode(tok_params, tokens, key, **kwargs)

    def act_with(
        self,
        params: Any,
        agent_state: AgentState,
        obs: jax.Array,
        goal_obs: jax.Array | None,
        key: jax.Array,
    ) -> tuple[jax.Array, AgentState, dict[str, jax.Array]]:
        """One MPC step: encode `obs`, plan with CEM, return the first action (pure).

        Args:
          params: ``(tok_params, wm_params)`` (`Agent.params`).
          agent_state: AgentState from `init` or the previous `act`.
          obs: u8 [S, S, 3] current observation (appended to the history).
          goal_obs: u8 [S, S, 3] to re-encode a new goal, or None to keep the state's goal
            tokens (the usual case: the goal is encoded once by `init`).
          key: PRNG key.

        Returns:
          (action f32 [A], agent_state, info) with info (P = population, S = decision shape):
          ``plan`` f32 [H, A] (the executed plan), ``decision`` f32 [*S], ``cost`` f32 [] (the
          cheapest candidate's mean cost; +inf if none is finite), ``candidate_costs`` f32 [P]
          and ``candidates`` f32 [P, *S] of the last iteration (non-finite costs as +inf),
          ``best_index`` i32 [], ``predicted`` i32 [M, H, N] (the cheapest candidate's
          rollouts), ``all_nonfinite`` bool [] (the mean was executed instead),
          ``iteration_best_cost`` f32 [I], ``elite_cost`` f32 [] and ``std_mean`` f32 []
          (last iteration).

        Raises:
          ValueError (while tracing, before anything compiles) naming `obs`, `goal_obs` or
          `agent_state` when a shape or dtype is wrong.
        """
        self._check_state(agent_state)
        obs = _check_image("obs", obs, self.image_size)
        tok_params, _ = params
        _, k_plan = jax.random.split(key)
        goal, goal_image = agent_state.goal, agent_state.goal_image
        if goal_obs is not None:
            goal = self._encode(tok_params, _check_image("goal_obs", goal_obs, self.image_size))
            goal_image = self.goal_image(tok_params, goal)
        elif goal_image is None:
            goal_image = self.goal_image(tok_params, goal)  # a state built without `init`
        history = jnp.concatenate(
            [agent_state.history[1:], self._encode(tok_params, obs)[None]], axis=0
        )

        cp = self.cem_params
        start = cem.init(k_plan, cp)
        start = start.replace(mean=agent_state.mean, best=agent_state.mean)

        def iteration(state: cem.CEMState, key_i: jax.Array):
            k_ask, k_rollout = jax.random.split(key_i)
            candidates, state = cem.ask(k_ask, state, cp)
            mean_costs, predicted = self._rollout_costs(
                params, history, goal, goal_image, candidates, k_rollout
            )
            state, metrics = cem.tell(
                candidates, mean_costs, state, cp, refit_fn=self.parametrization.refit
            )
            return state, (candidates, mean_costs, predicted, metrics)

        keys = jax.random.split(k_plan, cp.iterations)
        final, (candidates, mean_costs, predicted, metrics) = jax.lax.scan(iteration, start, keys)
        candidates, mean_costs, predicted = candidates[-1], mean_costs[-1], predicted[-1]
        safe = jnp.where(jnp.isfinite(mean_costs), mean_costs, jnp.inf)  # f32 [P]
        best = jnp.argmin(safe).astype(jnp.int32)
        all_nonfinite = ~jnp.any(jnp.isfinite(safe))
        if self.config.execute == "best":
            decision = jnp.where(all_nonfinite, final.mean, candidates[best])
        else:
            decision = final.mean
        plan = self.parametrization.to_actions(decision)  # f32 [H, A]
        action = jnp.where(jnp.all(jnp.isfinite(plan[0])), plan[0], 0.0)

        if self.config.warm_start:
            mean = self.parametrization.shift(decision, 1)
        else:
            mean = cp.init_mean
        mean = jnp.where(jnp.all(jnp.isfinite(mean)), mean, cp.init_mean)
        new_state = AgentState(
            history=history, goal=goal, mean=mean, step=agent_state.step + 1,
            goal_image=goal_image if agent_state.goal_image is not None else None,
        )  # fmt: skip
        m = cp.rollouts
        info = {
            "plan": plan,
            "decision": decision,
            "cost": safe[best],
            "candidate_costs": safe,
            "candidates": candidates,
            "best_index": best,
            "predicted": jax.lax.dynamic_slice_in_dim(predicted, best * m, m, axis=0),
            "all_nonfinite": all_nonfinite,
            "iteration_best_cost": metrics["iter_best_cost"],
            "elite_cost": metrics["elite_cost"][-1],
            "std_mean": metrics["std_mean"][-1],
        }
        return action, new_state, info
