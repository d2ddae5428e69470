"""Functional environment interface shared by every wmplan task (brax-style).

`State` is brax's own `flax.struct.dataclass` (`pipeline_state`, `obs`, `reward`, `done`,
`metrics`, `info`), so brax's training wrappers (episode limits, auto-reset, vmap) apply to
wmplan tasks unchanged. What wmplan adds:

* `obs` is a dict: ``{"image": u8 [H, W, 3], "pose": f32 [3], "proprio": f32 [P], ...}``.
* Every task is an `MjxEnv`: an MJX model, a control period made of `n_substeps` physics
  steps, a batched JAX renderer, and per-episode scene parameters (`info["scene"]`) that
  replace model fields, so one compiled program steps many different layouts at once.
* Action checks at the boundary (`validate_action`), since NaN actions would silently
  poison a whole batched rollout.
"""

from __future__ import annotations

import abc
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs import base as brax_base
from brax.envs.wrappers import training as brax_training
from flax import struct
from mujoco import mjx

State = brax_base.State
Wrapper = brax_base.Wrapper


@struct.dataclass
class Scene:
    """Per-episode model fields that vary between layouts (one row per geom).

    Replacing these fields of the shared `mjx.Model` inside the jitted step lets a vmapped
    batch hold a different layout in every environment without recompiling.
    """

    geom_pos: jax.Array  # f32 [G, 3]
    geom_quat: jax.Array  # f32 [G, 4]
    geom_size: jax.Array  # f32 [G, 3]
    geom_rgba: jax.Array  # f32 [G, 4]
    geom_rbound: jax.Array  # f32 [G]  bounding-sphere radius used by collision culling
    floor_tiles: jax.Array  # f32 [T, T, 3] colours of the floor's tile pattern


def box_rbound(size: jax.Array) -> jax.Array:
    """Bounding-sphere radius of boxes with half-sizes `size` f32 [..., 3] -> f32 [...]."""
    return jnp.linalg.norm(size, axis=-1)


class MjxEnv(brax_base.Env):
    """Base class of the MJX tasks.

    Subclasses build `self.mj_model` (a `mujoco.MjModel`) and call `super().__init__`; they
    implement `reset` and `step` in terms of `_physics_step`, `_render` and `_model`.
    """

    name: str = "base"

    def __init__(self, mj_model: mujoco.MjModel, config: Any, n_substeps: int):
        if n_substeps < 1:
            raise ValueError(f"n_substeps must be >= 1, got {n_substeps}")
        self.config = config
        self.mj_model = mj_model
        self.mjx_model = mjx.put_model(mj_model)
        self.n_substeps = int(n_substeps)

    # -- brax.Env API ------------------------------------------------------------------
    @property
    def dt(self) -> float:
        """Control period in seconds (one `step`)."""
        return float(self.mj_model.opt.timestep) * self.n_substeps

    @property
    def action_size(self) -> int:
        return int(self.action_low.shape[0])

    @property
    def observation_size(self) -> dict[str, tuple[int, ...]]:
        return {k: tuple(v.shape) for k, v in self.observation_spec().items()}

    @property
    def backend(self) -> str:
        return "mjx"

    # -- wmplan additions ----------------------------------------------------------------
    @property
    @abc.abstractmethod
    def action_low(self) -> np.ndarray:
        """f32 [A] lower action bound."""

    @property
    @abc.abstractmethod
    def action_high(self) -> np.ndarray:
        """f32 [A] upper action bound."""

    @abc.abstractmethod
    def observe(self, state: State) -> dict[str, jax.Array]:
        """The observation of `state` rendered afresh (no physics step)."""

    def observation_spec(self) -> dict[str, jax.ShapeDtypeStruct]:
        """Shapes and dtypes of one (unbatched) observation, without running the env."""
        state = jax.eval_shape(self.reset, jax.random.key(0))
        return {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in state.obs.items()}

    def validate_action(self, action: Any) -> jax.Array:
        """Checks an action's shape (statically) and returns it as f32.

        Raises:
          ValueError: if `action` does not end in `[action_size]`.
        """
        action = jnp.asarray(action, dtype=jnp.float32)
        if action.ndim < 1 or action.shape[-1] != self.action_size:
            raise ValueError(
                f"action must have shape [..., {self.action_size}] for task '{self.name}', "
                f"got shape {tuple(action.shape)}"
            )
        return action

    def prepare_action(self, action: Any) -> tuple[jax.Array, jax.Array]:
        """`validate_action` then `sanitize_action`: (action f32 [A] clipped, invalid f32 [])."""
        action = self.validate_action(action)
        return sanitize_action(action, self.action_low, self.action_high, self.name)

    def _model(self, scene: Scene | None) -> mjx.Model:
        """The shared MJX model with this episode's scene fields swapped in."""
        if scene is None:
            return self.mjx_model
        return self.mjx_model.replace(
            geom_pos=scene.geom_pos,
            geom_quat=scene.geom_quat,
            geom_size=scene.geom_size,
            geom_rgba=scene.geom_rgba,
            geom_rbound=scene.geom_rbound,
        )

    def _physics_step(self, model: mjx.Model, data: mjx.Data, ctrl_fn) -> mjx.Data:
        """Runs `n_substeps` MJX steps under `lax.fori_loop`.

        Args:
          model: the (scene-specific) MJX model.
          data: MJX data at the start of the control period.
          ctrl_fn: `(data, substep: i32) -> ctrl f32 [nu]`, evaluated before every substep so
            that controllers can close the loop at the physics rate.
        """

        def body(i, d):
            d = d.replace(ctrl=ctrl_fn(d, i))
            return mjx.step(model, d)

        return jax.lax.fori_loop(0, self.n_substeps, body, data)


def positions(model: mjx.Model, data: mjx.Data) -> mjx.Data:
    """Body, geom, site and camera poses from `qpos`, for observing a state that was set rather
    than simulated. `mjx.kinematics` alone leaves the camera poses (`cam_xpos`, `cam_xmat`)
    stale, hence `mjx.camlight`; it compiles in a fraction of `mjx.forward`'s time."""
    return mjx.camlight(model, mjx.kinematics(model, data))


def wrap_angle(a: jax.Array) -> jax.Array:
    """Wraps angles to [-pi, pi)."""
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def scene_from_model(mj_model: mujoco.MjModel, floor_tiles: np.ndarray) -> Scene:
    """The scene fields as the compiled model holds them (a default, unrandomised scene)."""
    return Scene(
        geom_pos=jnp.asarray(mj_model.geom_pos, jnp.float32),
        geom_quat=jnp.asarray(mj_model.geom_quat, jnp.float32),
        geom_size=jnp.asarray(mj_model.geom_size, jnp.float32),
        geom_rgba=jnp.asarray(mj_model.geom_rgba, jnp.float32),
        geom_rbound=jnp.asarray(mj_model.geom_rbound, jnp.float32),
        floor_tiles=jnp.asarray(floor_tiles, jnp.float32),
    )


def sanitize_action(action: jax.Array, low: np.ndarray, high: np.ndarray, task: str):
    """Clips an action f32 [A] to its bounds and neutralises non-finite entries.

    Outside jit (a concrete array) a NaN/inf action raises at once. Inside jit it cannot
    raise, so the non-finite action is replaced by zeros and flagged: the returned
    `invalid` f32 [] is 1.0 there, and tasks report it as `metrics["invalid_action"]`.

    Returns:
      (action f32 [A] clipped, invalid f32 [])
    """
    if not isinstance(action, jax.core.Tracer):
        bad = ~np.isfinite(np.asarray(action))
        if bad.any():
            raise ValueError(f"action for task '{task}' must be finite, got {np.asarray(action)!r}")
    finite = jnp.all(jnp.isfinite(action))
    action = jnp.where(finite, action, 0.0)
    action = jnp.clip(action, jnp.asarray(low), jnp.asarray(high))
    return action, 1.0 - finite.astype(jnp.float32)


class ScriptedPolicy(abc.ABC):
    """A scripted exploration policy for data collection: pure functions of (key, state).

    `init(key, state) -> pstate` and `act(key, state, pstate) -> (action f32 [A], pstate)`;
    both are vmapped over environments by the collector.
    """

    @abc.abstractmethod
    def init(self, key: jax.Array, state: State) -> Any:
        """Policy state at the start of an episode."""

    @abc.abstractmethod
    def act(self, key: jax.Array, state: State, pstate: Any) -> tuple[jax.Array, Any]:
        """The next action and policy state."""


def wrap_for_episodes(env: brax_base.Env, episode_length: int, auto_reset: bool = True):
    """Episode limit (and optionally auto-reset) with brax's own wrappers."""
    if episode_length < 1:
        raise ValueError(f"episode_length must be >= 1, got {episode_length}")
    env = brax_training.EpisodeWrapper(env, episode_length, action_repeat=1)
    if auto_reset:
        env = brax_training.AutoResetWrapper(env)
    return env
