"""Drive an external (gymnasium-style) environment with the jitted planning agent.

The env lives on the host (CPU, any simulator or a real robot's wrapper); the agent plans on
the accelerator. Each step crosses the boundary twice: the observation image goes to the
device and the chosen action comes back; everything between (encode, CEM, world-model
rollouts) is the one jitted ``agent.act`` that `wmplan.planning.mpc` also uses in MJX envs.

No gymnasium import: the adapter is written against the protocol, so gymnasium, gym >= 0.26
and hand-written envs work alike:

* ``env.reset(**reset_kwargs) -> (obs, info)`` (``seed=`` is passed when given);
* ``env.step(action) -> (obs, reward, terminated, truncated, info)``;
* ``obs_fn(obs)`` -> u8 [S, S, 3] at the tokenizer's image size (default: ``obs["image"]``
  for dict observations, else the observation itself);
* ``action_fn(action np.float32 [A])`` -> what ``env.step`` takes (default: the array).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np


def default_obs_fn(obs: Any) -> np.ndarray:
    """``obs["image"]`` for dict observations, else ``obs``; as a uint8 numpy array."""
    image = obs["image"] if isinstance(obs, Mapping) else obs
    return np.asarray(image)


def run_episode(
    env: Any,
    agent: Any,
    goal_obs: Any,
    key: jax.Array,
    max_steps: int,
    *,
    obs_fn: Callable[[Any], np.ndarray] = default_obs_fn,
    action_fn: Callable[[np.ndarray], Any] | None = None,
    seed: int | None = None,
    reset_kwargs: Mapping[str, Any] | None = None,
    keep_images: bool = False,
) -> dict[str, Any]:
    """One closed-loop episode: reset, then up to `max_steps` of (agent.act, env.step).

    Step t plans with ``jax.random.fold_in(key, t)``, so an episode is reproducible given the
    key (and a deterministic env). The episode ends early on ``terminated`` or ``truncated``.

    Args:
      env: a gymnasium-style env (module docstring).
      agent: a `wmplan.planning.Agent` (``init(obs, goal_obs)``, ``act(state, obs, None, key)``).
      goal_obs: the goal observation in the env's format (`obs_fn` maps it to
        u8 [S, S, 3]; with the default, a dict with an "image" or the image), encoded once.
      key: PRNG key.
      max_steps: step budget (>= 1).
      obs_fn: observation -> u8 image.
      action_fn: maps the planned action (np.float32 [A]) to the env's action.
      seed: passed as ``env.reset(seed=seed)`` when not None.
      reset_kwargs: more keyword arguments of ``env.reset``.
      keep_images: also return the observed images [T + 1, S, S, 3].

    Returns:
      dict of numpy values (T = steps taken): ``actions`` f32 [T, A], ``rewards`` f32 [T],
      ``predicted_cost`` f32 [T], ``all_nonfinite`` bool [T], ``steps`` int,
      ``terminated`` / ``truncated`` bool (how the episode ended), ``infos`` (the env's info
      dicts, reset's first), and ``images`` u8 [T + 1, S, S, 3] when `keep_images`.

    Raises:
      ValueError: `max_steps` < 1; an observation or goal that is not the tokenizer's
        u8 [S, S, 3] (raised by the agent, naming `obs` / `goal_obs`).
    """
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps must be an int >= 1; got {max_steps!r}")
    kwargs = dict(reset_kwargs or {})
    if seed is not None:
        kwargs["seed"] = seed
    obs, info = env.reset(**kwargs)
    goal_image = obs_fn(goal_obs)
    image = obs_fn(obs)
    state = agent.init(image, goal_image)
    actions, rewards, costs, nonfinite, infos = [], [], [], [], [info]
    images = [image] if keep_images else None
    terminated = truncated = False
    for t in range(max_steps):
        action, state, plan_info = agent.act(state, image, None, jax.random.fold_in(key, t))
        action = np.asarray(action, np.float32)  # device -> host: the env steps on the CPU
        step_action = action if action_fn is None else action_fn(action)
        obs, reward, terminated, truncated, info = env.step(step_action)
        image = obs_fn(obs)
        actions.append(action)
        rewards.append(float(reward))
        costs.append(float(plan_info["cost"]))
        nonfinite.append(bool(plan_info["all_nonfinite"]))
        infos.append(info)
        if keep_images:
            images.append(image)
        if terminated or truncated:
            break
    out = {
        "actions": np.stack(actions).astype(np.float32),
        "rewards": np.asarray(rewards, np.float32),
        "predicted_cost": np.asarray(costs, np.float32),
        "all_nonfinite": np.asarray(nonfinite, bool),
        "steps": len(actions),
        "terminated": bool(terminated),
        "truncated": bool(truncated),
        "infos": infos,
    }
    if keep_images:
        out["images"] = np.stack(images)
    return out
