"""Hierarchical closed loop for manipulation: the world model plans in token space, an inverse
dynamics model (IDM) turns the first planned transition into the executed action (CompACT
Sec. D, Tab. 2; the block-causal world model of Sec. G.2; the IDM of Sec. F).

One call of ``act(state, obs, goal_obs, key)`` is one jitted program:

1. the inner `Agent` plans exactly as `Agent.act_with` does: encode ``obs``, CEM over action
   sequences rolled through the world model, latent (Eq. 3) or pixel cost to the goal tokens;
2. z_t = the tokens of the current observation (the last frame of the agent's history, after
   ``obs`` slid in) and z_hat_{t+1} = the first predicted frame of the cheapest candidate's
   rollout (`info["predicted"]` [M, H, N] holds its M rollouts);
3. the IDM samples the action between them, ``idm.predict([z_t, z_hat_{t+1}])`` with
   ``idm_steps`` DDPM steps (respaced; default 50, the paper samples with all 1000), clipped
   to the action bounds; that action is executed (receding horizon: re-plan every step).

Which rollout (``rollout_choice``): the M rollouts of the chosen candidate are independent
world-model samples given the same actions, so ``"first"`` (the default, rollout 0) is an
unbiased draw of the planned next frame. ``"closest"`` takes the rollout whose final frame is
nearest the goal (Eq. 3); that favours the sample whose noise happened to help, an
optimistic frame the env may not reproduce, which is why it is not the default.

If the IDM's sample is not finite the planner's own first action is executed instead
(``info["idm_nonfinite"]``).

Which action is executed is a traced switch in the parameters, ``params = (agent_params,
idm_params, execute_idm bool [])``: `params_for("planner")` gives direct CEM (the planner's
first action; the IDM still runs and is reported), so both executors of a comparison run in
*one* compiled closed loop (`mpc.make_closed_loop(...)(key, h.params_for("planner"))`), with
the same planning keys. ``info`` carries everything the inner agent reports plus
``planner_action`` f32 [A] (what direct CEM would have executed), ``idm_action`` f32 [A] (the
raw IDM sample, before clipping) and ``idm_tokens`` i32 [2, N] (its input frames), so the
closed loop (`wmplan.planning.mpc`, which runs this agent unchanged) can record them.

The agent is pure: the parameters are arguments of the jitted function, so
``jax.vmap(h.act_with, (None, 0, 0, None, 0))`` runs many episodes at once.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wmplan.planning import costs
from wmplan.planning.agent import Agent, AgentState

ROLLOUT_CHOICES = ("first", "closest")
EXECUTORS = ("idm", "planner")


class HierarchicalAgent:
    """World-model planner + IDM executor behind one jitted ``act`` (module docstring).

    Usage::

        h = HierarchicalAgent(Agent(tok, tok_params, wm, wm_params, config), idm, idm_params)
        state = h.init(obs["image"], goal_obs["image"])
        action, state, info = h.act(state, obs["image"], None, key)        # one jit
        metrics = mpc.closed_loop(env, h, key, episodes=16, max_steps=40)  # as for Agent

    Attributes:
      params: ``(agent.params, idm_params, execute_idm)``, the first argument of ``init_with``
        / ``act_with`` (`params_for`).
      agent, idm, idm_steps, rollout_choice: the parts and settings.
      action_low, action_high: f32 [A] bounds the IDM's action is clipped to.
      config, parametrization, cem_params, tokenizer, world_model, context, num_tokens,
      action_dim, image_size: the inner agent's.
    """

    def __init__(
        self,
        agent: Agent,
        idm: Any,
        idm_params: Any,
        *,
        idm_steps: int | None = 50,
        action_low: Any = None,
        action_high: Any = None,
        rollout_choice: str = "first",
        compiler_options: dict[str, Any] | None = None,
    ):
        """Checks that the IDM fits the agent's tokens and actions and jits ``act`` once.

        Args:
          agent: the planner (`Agent` over a world model and tokenizer).
          idm: ``predict(params, tokens i32 [B, 2, N], key, *, steps) -> f32 [B, A]`` with
            ``config.num_tokens`` / ``config.vocab_size`` / ``action_dim`` (an
            `wmplan.policies.idm.InverseDynamics`).
          idm_params: its parameters.
          idm_steps: DDPM sampling steps (static); None = the IDM's ``sample_steps``.
          action_low, action_high: bounds (A floats each); default ``-/+
            agent.config.max_step``, the planner's own bounds (the env's for a manipulation
            agent built with the env's ``action_high``).
          rollout_choice: "first" or "closest" (module docstring).
          compiler_options: XLA options of the two jits (``init``, ``act``).

        Raises:
          ValueError naming the argument: token count, vocabulary or action size of `idm` and
          `agent` disagree; bad bounds, steps or rollout choice.
        """
        if not isinstance(agent, Agent):
            raise ValueError(f"agent must be a wmplan.planning.Agent; got {type(agent).__name__}")
        if rollout_choice not in ROLLOUT_CHOICES:
            raise ValueError(
                f"rollout_choice must be one of {ROLLOUT_CHOICES}; got {rollout_choice!r}"
            )
        config = getattr(idm, "config", None)
        n, v = getattr(config, "num_tokens", None), getattr(config, "vocab_size", None)
        if n != agent.num_tokens or v != int(agent.tokenizer.vocab_size):
            raise ValueError(
                f"idm takes frames of {n} tokens of {v} ids but the agent's tokenizer emits "
                f"{agent.num_tokens} tokens of {agent.tokenizer.vocab_size}; train the IDM on "
                f"the same tokenizer"
            )
        if int(idm.action_dim) != agent.action_dim:
            raise ValueError(
                f"idm predicts actions of size {idm.action_dim} but the world model takes "
                f"{agent.action_dim}"
            )
        if idm_steps is not None and (
            isinstance(idm_steps, bool) or not isinstance(idm_steps, int) or idm_steps < 1
        ):
            raise ValueError(f"idm_steps must be None or an int >= 1; got {idm_steps!r}")
        bound = np.asarray(agent.config.max_step, np.float32)
        low = -bound if action_low is None else np.asarray(action_low, np.float32)
        high = bound if action_high is None else np.asarray(action_high, np.float32)
        if low.shape != (agent.action_dim,) or high.shape != (agent.action_dim,):
            raise ValueError(
                f"action_low and action_high must have {agent.action_dim} entries; got "
                f"{low.shape} and {high.shape}"
            )
        if not np.all(low < high):
            raise ValueError(f"action_low must be < action_high; got {low} and {high}")
        self.agent, self.idm, self.idm_steps = agent, idm, idm_steps
        self.rollout_choice = rollout_choice
        self.action_low, self.action_high = low, high
        self.params = (agent.params, idm_params, jnp.asarray(True))
        for name in (
            "config", "parametrization", "cem_params", "tokenizer", "world_model", "context",
            "num_tokens", "action_dim", "image_size",
        ):  # fmt: skip
            setattr(self, name, getattr(agent, name))
        options = None if compiler_options is None else dict(compiler_options)
        self._init_jit = jax.jit(self.init_with, compiler_options=options)
        self._act_jit = jax.jit(self.act_with, compiler_options=options)

    def params_for(self, executor: str) -> tuple[Any, Any, jax.Array]:
        """`params` that execute the IDM's action ("idm") or the planner's ("planner")."""
        if executor not in EXECUTORS:
            raise ValueError(f"executor must be one of {EXECUTORS}; got {executor!r}")
        agent_params, idm_params, _ = self.params
        return agent_params, idm_params, jnp.asarray(executor == "idm")

    # -- public, jitted -------------------------------------------------------------------
    def init(self, obs: jax.Array, goal_obs: jax.Array) -> AgentState:
        """The state of a new episode (jitted): the inner agent's `init`."""
        return self._init_jit(self.params, obs, goal_obs)

    def act(
        self, agent_state: AgentState, obs: jax.Array, goal_obs: jax.Array | None, key: jax.Array
    ) -> tuple[jax.Array, AgentState, dict[str, jax.Array]]:
        """Plan, infer the action with the IDM and return it (one jitted program)."""
        return self._act_jit(self.params, agent_state, obs, goal_obs, key)

    # -- pure -----------------------------------------------------------------------------
    def init_with(self, params: Any, obs: jax.Array, goal_obs: jax.Array) -> AgentState:
        """`Agent.init_with` with the inner agent's half of ``params``."""
        return self.agent.init_with(params[0], obs, goal_obs)

    def next_frame(self, predicted: jax.Array, goal: jax.Array) -> jax.Array:
        """The planned next frame i32 [N] from the cheapest candidate's rollouts i32
        [M, H, N] (``rollout_choice``)."""
        if self.rollout_choice == "first":
            return predicted[0, 0]
        d = costs.latent_cost(self.tokenizer.fsq, predicted, goal)  # f32 [M], final frames
        return predicted[jnp.argmin(d), 0]

    def act_with(
        self,
        params: Any,
        agent_state: AgentState,
        obs: jax.Array,
        goal_obs: jax.Array | None,
        key: jax.Array,
    ) -> tuple[jax.Array, AgentState, dict[str, jax.Array]]:
        """One MPC step: plan (`Agent.act_with`), then execute the IDM's action (pure).

        Args:
          params: ``(agent_params, idm_params, execute_idm)`` (`HierarchicalAgent.params`).
          agent_state, obs, goal_obs, key: as for `Agent.act_with`.

        Returns:
          (action f32 [A], agent_state, info): the inner agent's info plus
          ``planner_action`` f32 [A], ``idm_action`` f32 [A] (raw), ``idm_tokens`` i32
          [2, N] and ``idm_nonfinite`` bool [].
        """
        agent_params, idm_params, execute_idm = params
        k_plan, k_idm = jax.random.split(key)
        planner_action, new_state, info = self.agent.act_with(
            agent_params, agent_state, obs, goal_obs, k_plan
        )
        z_t = new_state.history[-1]  # i32 [N]: obs, just encoded by the inner agent
        z_next = self.next_frame(info["predicted"], new_state.goal)
        tokens = jnp.stack([z_t, z_next]).astype(jnp.int32)  # i32 [2, N]
        raw = self.idm.predict(idm_params, tokens[None], k_idm, steps=self.idm_steps)[0]
        raw = jnp.asarray(raw, jnp.float32)
        finite = jnp.all(jnp.isfinite(raw))
        use = jnp.asarray(execute_idm) & finite
        action = jnp.where(use, jnp.clip(raw, self.action_low, self.action_high), planner_action)
        info = {
            **info,
            "planner_action": planner_action,
            "idm_action": raw,
            "idm_tokens": tokens,
            "idm_nonfinite": ~finite,
        }
        return action, new_state, info


def from_runs(
    wm_run: str,
    idm_run: str,
    config: Any = None,
    *,
    agent_kwargs: dict[str, Any] | None = None,
    **kwargs: Any,
) -> HierarchicalAgent:
    """A `HierarchicalAgent` over a trained world-model run and a trained IDM run
    (`Agent.from_run`, `wmplan.train.idm.load_idm`); ``agent_kwargs`` go to the `Agent`,
    ``kwargs`` to `HierarchicalAgent`.

    Raises:
      ValueError naming `idm_run` when the IDM was trained on another tokenizer's tokens.
    """
    from wmplan.train.idm import load_idm

    agent = Agent.from_run(wm_run, config, **(agent_kwargs or {}))
    idm, idm_params = load_idm(idm_run)
    try:
        return HierarchicalAgent(agent, idm, idm_params, **kwargs)
    except ValueError as e:
        raise ValueError(f"idm_run: {idm_run} does not fit the world model {wm_run}: {e}") from e
