"""Closed-loop MPC evaluation in JAX envs: one jitted program that resets E episodes, renders
their goals and runs ``lax.scan`` over T steps of (``agent.act``, ``env.step``), vmapped over
episodes (CompACT Sec. H, NWM's goal-conditioned navigation, executed as receding-horizon
control instead of NWM's open-loop single plan).

What an env must provide (every wmplan MJX task with a goal does; `nav` is the reference):

* ``reset(key) -> State`` and ``step(state, action f32 [A]) -> State``, brax-style and pure
  (jittable, vmappable). Pass the bare env: an auto-reset wrapper would restart an episode
  in the middle of the scan.
* ``state.obs["image"]`` u8 [S, S, 3] at the tokenizer's image size, and
  ``state.obs["pose"]`` f32 [3] (x, y, yaw), or [2] (x, y) for envs without a heading; or
  ``pose_fn(state)`` for envs whose success is about something other than ``obs["pose"]``
  (`push`: the block, not the pusher; `manipulator`: the ball, not the hand).
* The goal: by default ``state.info["goal"]`` (a pose like ``obs["pose"]``) and
  ``env.goal_obs(state)["image"]``, the image seen at the goal (`NavEnv.goal_obs`). Any
  other env passes ``goal_fn(state) -> (goal_image u8 [S, S, 3], goal_pose f32 [3])``.
* With ``stop_on_success`` (default), the zero action must mean "stay" (true for nav, whose
  action is a waypoint delta): an episode that reached its goal keeps executing zeros.

Success is reaching the goal position within ``tolerance`` metres (paper-style, 0.3 m by
default; `NavConfig.goal_tolerance` is the same number), optionally also the heading within
``yaw_tolerance`` radians, at any step up to T (the first time counts). ``error_fn(pose,
goal) -> (dist, yaw_error)`` replaces `goal_errors` (e.g. `push`'s block, whose yaw is
symmetric modulo pi: ``goal_errors(..., yaw_period=jnp.pi)``).

The agent is duck typed: anything with ``params``, ``init_with(params, obs, goal_obs) ->
state`` and ``act_with(params, state, obs, goal_obs, key) -> (action, state, info)`` (info
with ``cost`` and ``all_nonfinite``) runs, e.g. `Agent` or
`wmplan.planning.hierarchical.HierarchicalAgent`.

Sharded (``mesh=``): the E episodes are split over the mesh's devices, each device running
the scan of its E / n episodes (`wmplan.train.sharding.map_batch`, no communication inside
the loop), and the metrics are gathered onto every device at the end. Every episode draws
the same keys as without a mesh, so the metrics equal the one-device ones.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wmplan.planning.agent import Agent
from wmplan.train import sharding

GoalFn = Callable[[Any], tuple[jax.Array, jax.Array]]
PoseFn = Callable[[Any], jax.Array]
ErrorFn = Callable[[jax.Array, jax.Array], tuple[jax.Array, jax.Array]]


def _wrap(a: jax.Array, period: float = 2 * jnp.pi) -> jax.Array:
    return (a + period / 2) % period - period / 2


def default_pose_fn(state: Any) -> jax.Array:
    """``state.obs["pose"]``."""
    return state.obs["pose"]


def is_agent(agent: Any) -> bool:
    """Whether `agent` has what the closed loop calls: ``params``, ``init_with`` and
    ``act_with`` (an `Agent`, a `HierarchicalAgent`, or any object shaped like them)."""
    if isinstance(agent, Agent):
        return True
    return (
        hasattr(agent, "params")
        and callable(getattr(agent, "init_with", None))
        and callable(getattr(agent, "act_with", None))
    )


def default_goal_fn(env: Any) -> GoalFn:
    """``state -> (env.goal_obs(state)["image"], state.info["goal"])``.

    Raises:
      ValueError naming `goal_fn` when the env has no `goal_obs`.
    """
    if not callable(getattr(env, "goal_obs", None)):
        raise ValueError(
            f"goal_fn: {type(env).__name__} has no goal_obs(state); pass goal_fn(state) -> "
            f"(goal_image u8 [S, S, 3], goal_pose f32 [3])"
        )
    return lambda state: (env.goal_obs(state)["image"], state.info["goal"])


def goal_errors(
    pose: jax.Array, goal: jax.Array, *, yaw_period: float = 2 * jnp.pi
) -> tuple[jax.Array, jax.Array]:
    """(position error f32 [...], |wrapped yaw error| f32 [...]; 0 for 2-D poses).

    ``yaw_period``: the heading's symmetry (2 pi; pi for a shape that looks the same turned
    by pi, like `push`'s block), so the yaw error lies in [0, yaw_period / 2]."""
    dist = jnp.linalg.norm(pose[..., :2] - goal[..., :2], axis=-1)
    if pose.shape[-1] < 3 or goal.shape[-1] < 3:
        return dist, jnp.zeros_like(dist)
    return dist, jnp.abs(_wrap(pose[..., 2] - goal[..., 2], yaw_period))


def make_closed_loop(
    env: Any,
    agent: Agent,
    *,
    episodes: int,
    max_steps: int,
    goal_fn: GoalFn | None = None,
    tolerance: float = 0.3,
    yaw_tolerance: float | None = None,
    stop_on_success: bool = True,
    compiler_options: Mapping[str, Any] | None = None,
    pose_fn: PoseFn | None = None,
    error_fn: ErrorFn | None = None,
    record_images: int = 0,
    record_info: tuple[str, ...] = (),
    mesh: jax.sharding.Mesh | None = None,
) -> Callable[[jax.Array], dict[str, jax.Array]]:
    """Build (and jit once) the closed-loop program ``run(key) -> metrics``.

    Args:
      env: a pure JAX env with a goal (module docstring).
      agent: an `Agent` whose tokenizer takes the env's images, or any object with the same
        ``params`` / ``init_with`` / ``act_with`` (module docstring).
      episodes: E episodes, vmapped (static).
      max_steps: T control steps per episode, one `lax.scan` (static).
      goal_fn: ``state -> (goal_image, goal_pose)``; default `default_goal_fn(env)`.
      tolerance: success radius in metres.
      yaw_tolerance: also require the heading error below this (radians); None: position only.
      stop_on_success: execute zero actions once an episode has succeeded.
      compiler_options: XLA options for `jax.jit` (e.g. a lower backend optimisation level
        for CPU tests, where compiling costs more than running).
      pose_fn: ``state -> pose f32 [P]`` compared with the goal pose; default
        ``state.obs["pose"]``.
      error_fn: ``(pose [..., P], goal [..., P]) -> (dist, yaw_error)``; default `goal_errors`.
      record_images: also return the observations of the first that many episodes (static;
        0: none) as ``images`` u8 [R, T + 1, S, S, 3] and their goal images ``goal_images``
        u8 [R, S, S, 3].
      record_info: keys of the agent's ``info`` to return per step, as ``info`` {key: [E, T,
        ...]} (e.g. ``("planner_action",)`` of a `HierarchicalAgent`).
      mesh: a 1-D mesh (`wmplan.train.sharding.make_mesh`) to split the episodes over: each
        device runs E / n of them; the metrics come back replicated on the mesh. None: one
        device.

    Returns:
      ``run(key, params=None)``; the agent's parameters are arguments of the jitted program
      (not baked-in constants), so a new checkpoint of the same shapes reuses the compilation:
      ``run(key)`` uses ``agent.params``, ``run(key, params)`` any tree of the same shapes
      (e.g. `HierarchicalAgent.params_for` another executor). metrics (E
      episodes, T steps): ``success`` bool [E], ``steps_to_success`` i32 [E] (actions executed
      before the goal was first reached; -1 if never), ``final_dist`` / ``final_yaw_error``
      f32 [E] (after T steps), ``min_dist`` f32 [E], ``poses`` f32 [E, T + 1, P] (start pose
      first), ``goal`` f32 [E, P], ``actions`` f32 [E, T, A], ``predicted_cost`` f32 [E, T]
      (the executed candidate's planning cost), ``all_nonfinite`` bool [E, T],
      ``env_metrics`` (each of ``state.metrics`` as [E, T]) and ``success_rate`` f32 [];
      plus ``images`` / ``goal_images`` with ``record_images`` and ``info`` with
      ``record_info``.

    Raises:
      ValueError naming the argument: non-positive sizes or tolerance, no goal source, an
      agent without ``params`` / ``init_with`` / ``act_with``, `episodes` not divisible by
      the mesh's device count.
    """
    for name, value in (("episodes", episodes), ("max_steps", max_steps)):
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
            raise ValueError(f"{name} must be a static int >= 1; got {value!r}")
    if not float(tolerance) > 0:
        raise ValueError(f"tolerance must be > 0 metres; got {tolerance!r}")
    if yaw_tolerance is not None and not float(yaw_tolerance) > 0:
        raise ValueError(f"yaw_tolerance must be None or > 0 radians; got {yaw_tolerance!r}")
    n_img = record_images
    if isinstance(n_img, bool) or not isinstance(n_img, numbers.Integral) or n_img < 0:
        raise ValueError(f"record_images must be a static int >= 0; got {n_img!r}")
    n_img = min(int(n_img), episodes)
    record_info = tuple(record_info)
    if not is_agent(agent):
        raise ValueError(
            f"agent must be a wmplan.planning.Agent (or have params, init_with and act_with, "
            f"like HierarchicalAgent); got {type(agent).__name__}"
        )
    if mesh is not None:
        if not isinstance(mesh, jax.sharding.Mesh):
            raise ValueError(f"mesh must be a jax.sharding.Mesh or None; got {type(mesh).__name__}")
        sharding.check_batch_divisible("episodes", episodes, mesh)
    goal_fn = default_goal_fn(env) if goal_fn is None else goal_fn
    pose_fn = default_pose_fn if pose_fn is None else pose_fn
    error_fn = goal_errors if error_fn is None else error_fn
    poses_of = jax.vmap(pose_fn)

    def reached(pose, goal):
        dist, yaw_err = error_fn(pose, goal)
        ok = dist < tolerance
        if yaw_tolerance is not None:
            ok = ok & (yaw_err < yaw_tolerance)
        return ok, dist, yaw_err

    act = jax.vmap(agent.act_with, in_axes=(None, 0, 0, None, 0))
    init = jax.vmap(agent.init_with, in_axes=(None, 0, 0))

    def run_block(params, reset_keys, k_act, offset, n_img):
        """Episodes `offset + [0, e)` of the E: reset_keys [e], their share of each step's
        keys; the first `n_img` of them recorded. Metrics as `run`'s, without the rate."""
        block = reset_keys.shape[0]
        env_state = jax.vmap(env.reset)(reset_keys)
        goal_image, goal_pose = jax.vmap(goal_fn)(env_state)
        agent_state = init(params, env_state.obs["image"], goal_image)
        pose0 = poses_of(env_state)
        ok0, dist0, _ = reached(pose0, goal_pose)
        first = jnp.where(ok0, 0, -1).astype(jnp.int32)  # i32 [E]

        def body(carry, t):
            env_state, agent_state, done, first, min_dist = carry
            keys = jax.random.split(jax.random.fold_in(k_act, t), episodes)
            if block != episodes:  # this block's keys: the same draws as without a mesh
                keys = jax.lax.dynamic_slice_in_dim(keys, offset, block)
            action, agent_state, info = act(params, agent_state, env_state.obs["image"], None, keys)
            missing = [k for k in record_info if k not in info]
            if missing:
                raise ValueError(f"record_info: the agent's info has no {missing}; it has "
                                 f"{sorted(info)}")  # fmt: skip
            if stop_on_success:
                action = jnp.where(done[:, None], 0.0, action)
            env_state = jax.vmap(env.step)(env_state, action)
            pose = poses_of(env_state)
            ok, dist, _ = reached(pose, goal_pose)
            first = jnp.where(~done & ok, t + 1, first)
            out = {
                "pose": pose,
                "action": action,
                "cost": info["cost"],
                "all_nonfinite": info["all_nonfinite"],
                "env_metrics": env_state.metrics,
                "info": {k: info[k] for k in record_info},
            }
            if n_img:
                out["image"] = env_state.obs["image"][:n_img]
            carry = (env_state, agent_state, done | ok, first, jnp.minimum(min_dist, dist))
            return carry, out

        carry = (env_state, agent_state, ok0, first, dist0)
        carry, out = jax.lax.scan(body, carry, jnp.arange(max_steps, dtype=jnp.int32))
        final_state, _, done, first, min_dist = carry
        _, final_dist, final_yaw = reached(poses_of(final_state), goal_pose)
        per_step = lambda x: jnp.swapaxes(x, 0, 1)  # [T, E, ...] -> [E, T, ...]
        poses = jnp.concatenate([pose0[:, None], per_step(out["pose"])], 1)
        extra = {}
        if n_img:
            first_images = env_state.obs["image"][:n_img, None]
            extra["images"] = jnp.concatenate([first_images, per_step(out["image"])], 1)
            extra["goal_images"] = goal_image[:n_img]
        if record_info:
            extra["info"] = jax.tree.map(per_step, out["info"])
        return {
            **extra,
            "success": done,
            "steps_to_success": first,
            "final_dist": final_dist,
            "final_yaw_error": final_yaw,
            "min_dist": min_dist,
            "poses": poses,
            "goal": goal_pose,
            "actions": per_step(out["action"]),
            "predicted_cost": per_step(out["cost"]),
            "all_nonfinite": per_step(out["all_nonfinite"]),
            "env_metrics": jax.tree.map(per_step, out["env_metrics"]),
        }

    def run(params, key):
        k_reset, k_act = jax.random.split(key)
        reset_keys = jax.random.split(k_reset, episodes)
        if mesh is None:
            out = run_block(params, reset_keys, k_act, 0, n_img)
        else:
            block = episodes // mesh.size
            per_device = min(n_img, block)  # each device records its first ones
            axis = mesh.axis_names[0]

            def device_block(params, reset_keys, k_act):
                offset = jax.lax.axis_index(axis) * block
                return run_block(params, reset_keys, k_act, offset, per_device)

            split, whole = jax.sharding.PartitionSpec(axis), jax.sharding.PartitionSpec()
            out = sharding.map_batch(device_block, mesh, (whole, split, whole), split)(
                params, reset_keys, k_act
            )
            if n_img:  # episode i is recorded by device i // block, at i % block
                i = np.arange(n_img)
                picked = (i // block) * per_device + i % block
                out["images"] = out["images"][picked]
                out["goal_images"] = out["goal_images"][picked]
        out["success_rate"] = jnp.mean(out["success"].astype(jnp.float32))
        return out

    options = None if compiler_options is None else dict(compiler_options)
    if mesh is None:
        jitted = jax.jit(run, compiler_options=options)
        place = lambda tree: tree  # noqa: E731
    else:
        everywhere = sharding.replicated(mesh)
        jitted = jax.jit(run, compiler_options=options, out_shardings=everywhere)
        place = lambda tree: jax.device_put(tree, everywhere)  # noqa: E731

    def run_with(key: jax.Array, params: Any = None) -> dict[str, jax.Array]:
        return jitted(place(agent.params if params is None else params), place(key))

    return run_with


def closed_loop(
    env: Any,
    agent: Agent,
    key: jax.Array,
    *,
    episodes: int,
    max_steps: int,
    goal_fn: GoalFn | None = None,
    tolerance: float = 0.3,
    yaw_tolerance: float | None = None,
    stop_on_success: bool = True,
    compiler_options: Mapping[str, Any] | None = None,
    pose_fn: PoseFn | None = None,
    error_fn: ErrorFn | None = None,
    record_images: int = 0,
    record_info: tuple[str, ...] = (),
    mesh: jax.sharding.Mesh | None = None,
) -> dict[str, jax.Array]:
    """Run E closed-loop episodes of T steps (compiles once per call; reuse
    `make_closed_loop` to run many keys). Arguments and metrics: `make_closed_loop`."""
    run = make_closed_loop(
        env,
        agent,
        episodes=episodes,
        max_steps=max_steps,
        goal_fn=goal_fn,
        tolerance=tolerance,
        yaw_tolerance=yaw_tolerance,
        stop_on_success=stop_on_success,
        compiler_options=compiler_options,
        pose_fn=pose_fn,
        error_fn=error_fn,
        record_images=record_images,
        record_info=record_info,
        mesh=mesh,
    )
    return run(key)
