"""Closed-loop manipulation on the MJX `push` and `manipulator` tasks (CompACT Sec. D, Tab. 2):
the world model plans toward a goal image, and either the IDM executes the first planned
transition (the paper's hierarchical loop, `wmplan.planning.hierarchical`) or the planner's
own first action is executed (direct CEM, the baseline). Both run as receding-horizon MPC in
one jitted MJX program (`wmplan.planning.mpc.make_closed_loop`) that serves both executors
(`HierarchicalAgent.params_for`), on the same episodes with the same planning keys.

What is measured (`task_spec`):

* `push`: the *block* (not the pusher, which is `obs["pose"]`): success = block centre within
  `PushConfig.goal_tolerance` (2 cm) of the goal and its yaw within `yaw_tolerance` (0.2 rad)
  modulo pi (the block looks the same turned by pi), at any step; the zero action is "stay",
  so a succeeded episode stops.
* `manipulator`: the *ball* (x, z): success = within `goal_tolerance` (3 cm) of the target;
  the zero action is "motors off" (the arm sags), so episodes keep planning after success.

Held-out goals: neither task has a layout split. Start states and goals are continuous draws
(block pose / ball and target positions) from `env.reset(key)`; the closed loop's reset keys
come from ``split(key(seed + HELDOUT_SEED_OFFSET))``, a stream data collection never uses
(collection keys are ``fold_in(key(seed), episode_id)``), so the evaluated start/goal pairs
are fresh draws from the training distribution that the models never saw; and no training
frame shows a goal image (the pusher parked in its corner / the ball held at the target) for
that episode.

Metrics per mode: success rate, mean steps to success (over the successes), final / minimum /
start distance of the block (ball) to the goal, final yaw error (push), the fraction of
episodes that ended closer to the goal than they started by at least half the tolerance
(`improved`; a block nobody touched does not count), and (with an IDM) the mean
|IDM action - planner action| over the steps before success (how far the IDM's reading of
the planned frame is from the action the planner itself would execute; in both modes, since
both actions are computed every step).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wmplan.eval.plots import save_image_grid
from wmplan.planning import mpc
from wmplan.planning.agent import Agent, AgentConfig, manipulation_config
from wmplan.planning.hierarchical import HierarchicalAgent

TASKS = ("manipulator", "push")
MODES = ("idm", "cem")
HELDOUT_SEED_OFFSET = 7919  # closed-loop reset keys: key(seed + this), never used to collect
HELDOUT = (
    "start/goal configurations drawn by env.reset from a PRNG stream that data collection "
    "never uses (push and manipulator have no layout split)"
)


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """What the closed loop measures on a manipulation task (`task_spec`)."""

    pose_fn: Callable[[Any], jax.Array]  # state -> f32 [P] the object that must reach the goal
    goal_fn: Callable[[Any], tuple[jax.Array, jax.Array]]  # state -> (goal image, goal pose)
    error_fn: Callable[[jax.Array, jax.Array], tuple[jax.Array, jax.Array]]
    tolerance: float  # metres
    yaw_tolerance: float | None  # radians; None: position only
    stop_on_success: bool  # the zero action means "stay"
    measured: str  # what pose_fn returns, for reports


def push_errors(pose: jax.Array, goal: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Block (x, y, yaw) errors: centre distance and yaw error modulo pi (push's
    `block_yaw_error`)."""
    return mpc.goal_errors(pose, goal, yaw_period=jnp.pi)


def task_spec(env: Any, tolerance: float | None = None, yaw_tolerance: Any = "env") -> TaskSpec:
    """The pose, goal and error functions and tolerances of `env` (`push` or `manipulator`).

    Args:
      env: a `PushEnv` or `ManipulatorEnv`.
      tolerance: success radius in metres; None: the env's `goal_tolerance`.
      yaw_tolerance: push only; "env" (default): `PushConfig.yaw_tolerance`; None: position
        only; or radians.

    Raises:
      ValueError naming `env` for another task.
    """
    name = getattr(env, "name", None)

    def goal_fn(state):
        return env.goal_obs(state)["image"], state.info["goal"]

    tol = float(env.config.goal_tolerance if tolerance is None else tolerance)
    if name == "push":
        yaw = env.config.yaw_tolerance if yaw_tolerance == "env" else yaw_tolerance
        return TaskSpec(
            pose_fn=lambda state: env.block_pose(state.pipeline_state),
            goal_fn=goal_fn,
            error_fn=push_errors,
            tolerance=tol,
            yaw_tolerance=None if yaw is None else float(yaw),
            stop_on_success=True,
            measured="block (x, y, yaw)",
        )
    if name == "manipulator":
        return TaskSpec(
            pose_fn=lambda state: env.ball_pos(state.pipeline_state),
            goal_fn=goal_fn,
            error_fn=mpc.goal_errors,
            tolerance=tol,
            yaw_tolerance=None,
            stop_on_success=False,
            measured="ball (x, z)",
        )
    raise ValueError(f"env must be the push or manipulator task; got {name!r}")


def default_config(env: Any, world_model: Any, **overrides: Any) -> AgentConfig:
    """A manipulation planner within the env's bounds (`planning.agent.manipulation_config`:
    free action sequences, H = min(8, the world model's trained horizon), N 64, K 6, I 2,
    M 1, latent cost); `overrides` replace fields."""
    return manipulation_config(env.action_high, world_model, **overrides)


def _summary(m: dict[str, Any], spec: TaskSpec, low: np.ndarray, high: np.ndarray):
    steps = np.asarray(m["steps_to_success"])
    reached = steps[steps >= 0]
    start = np.asarray(spec.error_fn(jnp.asarray(m["poses"][:, 0]), jnp.asarray(m["goal"]))[0])
    final = np.asarray(m["final_dist"])
    out = {
        "success_rate": float(np.mean(m["success"])),
        "successes": int(np.sum(m["success"])),
        "mean_steps_to_success": float(reached.mean()) if reached.size else None,
        "final_dist": float(final.mean()),
        "min_dist": float(np.mean(m["min_dist"])),
        "start_dist": float(start.mean()),
        "final_yaw_error": float(np.mean(m["final_yaw_error"])),
        "improved": float(np.mean(final < start - spec.tolerance / 2)),
        "all_nonfinite_steps": int(np.sum(m["all_nonfinite"])),
        "per_episode": {
            "success": [bool(x) for x in m["success"]],
            "steps_to_success": [int(x) for x in steps],
            "final_dist": [float(x) for x in final],
            "start_dist": [float(x) for x in start],
        },
    }
    if "info" in m:
        idm = np.clip(np.asarray(m["info"]["idm_action"]), low, high)
        planner = np.asarray(m["info"]["planner_action"])
        live = np.arange(idm.shape[1])[None] < np.where(steps >= 0, steps, 1 << 30)[:, None]
        diff = np.abs(idm - planner).mean(-1)  # [E, T], steps before success only
        out["idm_vs_planner_l1"] = float(diff[live].mean()) if live.any() else None
    return out


def _strip(images: np.ndarray, goal: np.ndarray, steps: np.ndarray, frames: int):
    """One episode's row: goal, then `frames` observations evenly spaced over [0, T]."""
    t_total = images.shape[0] - 1
    idx = np.unique(np.linspace(0, t_total, frames).round().astype(int))
    labels = ["goal"] + [f"t={t}" + ("*" if 0 <= steps <= t else "") for t in idx]
    return np.concatenate([goal[None], images[idx]]), labels


def evaluate_manipulation(
    wm_run: str,
    idm_run: str | None,
    task: str,
    out: str | None = None,
    *,
    episodes: int = 32,
    max_steps: int = 40,
    config: AgentConfig | None = None,
    idm_steps: int = 50,
    modes: tuple[str, ...] = MODES,
    tolerance: float | None = None,
    yaw_tolerance: Any = "env",
    env_overrides: dict[str, Any] | None = None,
    strip_episodes: int = 4,
    strip_frames: int = 8,
    seed: int = 0,
    compiler_options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Hierarchical (world model + IDM) and direct-CEM closed loops on held-out goals.

    Args:
      wm_run: a manip world-model run (`WorldModelRun(kind="manip")`) trained on `task` data.
      idm_run: an IDM run on the same tokenizer (`wmplan.train.idm.train_idm`); None runs
        only the direct-CEM baseline (with the plain `Agent`).
      task: "push" or "manipulator".
      out: folder for manipulation.json and closed_loop.png (None: no files).
      episodes, max_steps: E episodes of T control steps per mode (one program for all).
      config: the planner (default `default_config`: free sequences within the env's bounds).
      idm_steps: DDPM sampling steps of the IDM.
      modes: any of "idm" (hierarchical) and "cem" (direct).
      tolerance, yaw_tolerance: success thresholds (`task_spec`; default the env's).
      env_overrides: env config overrides (the image size is set to the tokenizer's).
      strip_episodes, strip_frames: episodes and frames per row of the picture.
      seed: the episodes (same for every mode) and planning keys.
      compiler_options: XLA options of the closed-loop programs.

    Returns:
      The report: {"task", "run", "idm_run", "device", "num_tokens", "episodes",
      "max_steps", "heldout", "measured", "tolerance", "yaw_tolerance", "config",
      "modes": {mode: summary}} (module docstring for the summary's metrics).

    Raises:
      ValueError naming the argument: unknown task or mode, only "idm" but no `idm_run`, a
      planner whose action size is not the env's.
    """
    from wmplan.envs import registry as env_registry
    from wmplan.train.idm import load_idm
    from wmplan.train.world_model import load_world_model

    if task not in TASKS:
        raise ValueError(f"task must be one of {TASKS}; got {task!r}")
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise ValueError(f"modes must be a non-empty subset of {MODES}; got {modes!r}")
    if "idm" in modes and idm_run is None:
        modes = tuple(m for m in modes if m != "idm")
        if not modes:
            raise ValueError("idm_run: the 'idm' mode needs a trained IDM run")
    wm, wm_params, tok, tok_params = load_world_model(wm_run)
    env = env_registry.make(task, **{**(env_overrides or {}), "image_size": tok.image_size})
    config = default_config(env, wm) if config is None else config
    if len(config.max_step) != env.action_size:
        raise ValueError(
            f"config.max_step has {len(config.max_step)} bounds; {task} actions have "
            f"{env.action_size}"
        )
    spec = task_spec(env, tolerance, yaw_tolerance)
    agent: Any = Agent(tok, tok_params, wm, wm_params, config, compiler_options=compiler_options)
    params = {"cem": agent.params}
    record: tuple[str, ...] = ()
    if idm_run is not None:  # one program for both executors
        idm, idm_params = load_idm(idm_run)
        agent = HierarchicalAgent(
            agent, idm, idm_params, idm_steps=idm_steps, action_low=env.action_low,
            action_high=env.action_high, compiler_options=compiler_options,
        )  # fmt: skip
        params = {"idm": agent.params_for("idm"), "cem": agent.params_for("planner")}
        record = ("planner_action", "idm_action")
    key = jax.random.key(seed + HELDOUT_SEED_OFFSET)
    report: dict[str, Any] = {
        "task": task,
        "run": str(wm_run),
        "idm_run": None if idm_run is None else str(idm_run),
        "device": jax.devices()[0].device_kind,
        "num_tokens": int(agent.num_tokens),
        "episodes": int(episodes),
        "max_steps": int(max_steps),
        "heldout": HELDOUT,
        "measured": spec.measured,
        "tolerance": spec.tolerance,
        "yaw_tolerance": spec.yaw_tolerance,
        "idm_steps": int(idm_steps),
        "config": {k: getattr(config, k) for k in ("parametrization", "horizon", "population",
                                                   "elites", "iterations", "rollouts", "cost")},
        "modes": {},
    }  # fmt: skip
    run = mpc.make_closed_loop(
        env, agent, episodes=episodes, max_steps=max_steps, goal_fn=spec.goal_fn,
        tolerance=spec.tolerance, yaw_tolerance=spec.yaw_tolerance,
        stop_on_success=spec.stop_on_success, pose_fn=spec.pose_fn, error_fn=spec.error_fn,
        record_images=strip_episodes, record_info=record, compiler_options=compiler_options,
    )  # fmt: skip
    rows, labels = [], []
    for mode in modes:
        t0 = time.perf_counter()
        m = jax.device_get(run(key, params[mode]))
        summary = _summary(m, spec, env.action_low, env.action_high)
        summary["wall_s"] = time.perf_counter() - t0  # the first mode's includes the compile
        report["modes"][mode] = summary
        for e in range(min(strip_episodes, episodes)):
            row, lab = _strip(m["images"][e], m["goal_images"][e], m["steps_to_success"][e],
                              strip_frames)  # fmt: skip
            rows.append(row)
            labels += [f"ep{e} {mode} goal"] + lab[1:]
    if out is not None:
        out_dir = pathlib.Path(out)
        out_dir.mkdir(parents=True, exist_ok=True)
        tmp = out_dir / "manipulation.json.tmp"
        tmp.write_text(json.dumps(report, indent=1))
        os.replace(tmp, out_dir / "manipulation.json")
        if rows:
            width = max(len(r) for r in rows)
            if all(len(r) == width for r in rows):
                scale = max(2, 128 // rows[0].shape[1])
                save_image_grid(np.stack(rows), out_dir / "closed_loop.png", scale=scale,
                                labels=labels)  # fmt: skip
    return report
