"""`push`: planar pushing of a free block on a table to a goal pose, simulated in MJX.

The manipulation setting of CompACT (Sec. D, closed-loop manipulation; Sec. G.2, the
block-causal manipulation world model): a world model predicts frames from the image and the
end-effector action, and the planner searches action sequences whose predicted final frame
matches a goal image (`goal_obs`). Here the robot is a spherical end effector ("pusher") that
moves in the table plane; the action is its displacement (dx, dy) for the next control step
(0.1 s). The task is to push a rectangular block to a goal position and yaw.

Physics (all choices measured on CPU with MuJoCo's C engine and MJX, batch 32 x 150 steps of
full-speed pushing into the block):
* The block is a box on a `freejoint`, with real MJX contacts and Coulomb friction (pyramidal
  cone, condim 3) against the table plane, so sliding, sticking and rotation under
  off-centre pushes all come from the contact solver.
* The pusher is a sphere on slide-x/slide-y joints at the block's mid-height. contype /
  conaffinity let it hit the block but not the table. Its contact with the block is
  frictionless (condim 1 via `priority`) and stiffer (solref 0.01) than the default, which
  keeps penetration under 3 mm at full speed.
* Drive: velocity actuators (kv = 50 N s/m, pusher mass 0.1 kg) under the `implicitfast`
  integrator, which treats the actuator damping implicitly so the stiff servo is stable. Every
  substep asks for the velocity `(target - pusher) / time_left`, target = pose at step start +
  action, so in free space the pusher lands on the commanded displacement (error < 1 mm). No
  force limit: MJX's implicitfast folds kv into the mass matrix even when the force saturates
  (see nav.py), which would make a force-limited servo chatter.
* timestep 0.005 s x 20 substeps = 0.1 s control, Newton solver with 8 iterations and 8
  line-search iterations. 0.01 s steps (with any solref) let the block tip and even sink
  through the table under fast pushes, and fewer than 8 iterations blew up; at 0.005 / 8 the
  block tilts < 2 degrees and never leaves the table plane.
* No walls: the pusher's joint ranges keep it within `workspace` of the centre, and the block
  moves only when pushed, so its centre stays within workspace + pusher radius + block
  half-length + a short slide (0.26 m the most measured in exploration rollouts); the
  rendered table extends to `_TABLE_HALF`. Wall planes cost 2.5x the step time (16 more
  contacts), and with the unlimited-force pusher a block squeezed against a wall popped up.
  The price: a block pushed far out can end up where the pusher cannot get behind it
  (`PushExploration` avoids that; a planner may not).

The scripted exploration policy, `PushExploration`, is in wmplan/envs/push_policy.py (it
imports this module's geometry; `PushEnv.exploration_policy` imports it on first use).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from wmplan.envs import render
from wmplan.envs.base import MjxEnv, ScriptedPolicy, State, positions

BLOCK_HALF = (0.05, 0.025, 0.02)  # block half-extents (m): 10 x 5 x 4 cm
PUSHER_RADIUS = 0.02
_TABLE_HALF = 0.42  # rendered table half-extent (m); the physics plane is infinite
_PUSHER_KV = 50.0
_MAX_SPEED = 2.0  # m/s, the velocity actuators' ctrlrange


@dataclasses.dataclass(frozen=True)
class PushConfig:
    """Configuration of the `push` task (see `PushEnv.default_config`)."""

    image_size: int = 64  # fixed camera: image_size x image_size RGB
    fovy: float = 45.0  # vertical field of view of the fixed camera, degrees
    camera_elevation: float = 60.0  # degrees above the table plane
    camera_distance: float = 0.8  # metres from the table centre
    floor_tiles: int = 8  # table pattern: floor_tiles x floor_tiles checker
    control_dt: float = 0.1  # seconds per action
    physics_dt: float = 0.005
    solver_iterations: int = 8  # Newton iterations (and line-search iterations)
    max_step: float = 0.05  # |dx|, |dy| bound of the action (m per control step)
    workspace: float = 0.25  # pusher centre stays in [-workspace, workspace]^2 (joint range)
    block_range: float = 0.1  # start and goal block centres in [-block_range, block_range]^2
    goal_tolerance: float = 0.02  # metres, block centre to goal centre, for success
    yaw_tolerance: float = 0.2  # radians (mod pi: the block is symmetric), for success
    park_xy: tuple = (0.22, 0.22)  # where the pusher stands in goal_obs

    def validate(self) -> None:
        def need(ok: bool, field: str, what: str):
            if not ok:
                raise ValueError(
                    f"push config: {field} must be {what}, got {getattr(self, field)!r}"
                )

        need(8 <= self.image_size <= 1024, "image_size", "in [8, 1024]")
        need(10.0 <= self.fovy < 120.0, "fovy", "in [10, 120) degrees")
        need(15.0 <= self.camera_elevation <= 90.0, "camera_elevation", "in [15, 90] degrees")
        need(0.2 <= self.camera_distance <= 5.0, "camera_distance", "in [0.2, 5] m")
        need(1 <= self.floor_tiles <= 64, "floor_tiles", "in [1, 64]")
        need(0.0 < self.physics_dt <= 0.01, "physics_dt", "in (0, 0.01] s")
        ratio = self.control_dt / self.physics_dt if self.physics_dt > 0 else 0.0
        need(
            abs(ratio - round(ratio)) < 1e-6 and round(ratio) >= 1,
            "control_dt",
            "a positive multiple of physics_dt",
        )
        need(1 <= self.solver_iterations <= 100, "solver_iterations", "in [1, 100]")
        need(0.0 < self.max_step <= 0.1, "max_step", "in (0, 0.1] m")
        need(0.15 <= self.workspace <= 0.3, "workspace", "in [0.15, 0.3] m")
        # The pusher must be able to get behind a block anywhere in the start/goal region.
        need(
            0.0 <= self.block_range <= self.workspace - 0.1,
            "block_range",
            "in [0, workspace - 0.1] m",
        )
        need(self.goal_tolerance > 0, "goal_tolerance", "> 0")
        need(self.yaw_tolerance > 0, "yaw_tolerance", "> 0")
        need(
            len(self.park_xy) == 2 and all(abs(v) <= self.workspace for v in self.park_xy),
            "park_xy",
            "two numbers inside the workspace",
        )


def _camera_axes(elevation_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Camera position direction (unit, from the table centre) and `xyaxes` for a camera
    in front of the table (at -y) looking at its centre from `elevation_deg` above it."""
    e = math.radians(elevation_deg)
    back = np.array([0.0, -math.cos(e), math.sin(e)])  # camera z axis (it looks along -z)
    x = np.array([1.0, 0.0, 0.0])
    y = np.cross(back, x)
    return back, np.concatenate([x, y])


def _mjcf(cfg: PushConfig) -> str:
    """The MJCF of the push scene."""
    hx, hy, hz = BLOCK_HALF
    back, xyaxes = _camera_axes(cfg.camera_elevation)
    cam_pos = " ".join(f"{v:.5f}" for v in back * cfg.camera_distance)
    cam_axes = " ".join(f"{v:.5f}" for v in xyaxes)
    ws, it = cfg.workspace, cfg.solver_iterations
    # Collision bits: table 1, pusher 2, block 1|2, so the pusher hits only the block.
    return f"""
<mujoco model="wmplan_push">
  <option timestep="{cfg.physics_dt}" integrator="implicitfast" cone="pyramidal"
          solver="Newton" iterations="{it}" ls_iterations="{it}"/>
  <asset><material name="matte" rgba="1 1 1 1"/></asset>
  <worldbody>
    <geom name="table" type="plane" size="{_TABLE_HALF} {_TABLE_HALF} 0.01" material="matte"
          rgba="0.75 0.7 0.6 1" contype="1" conaffinity="1" condim="3" friction="0.5 0.005 0.0001"/>
    <camera name="fixed" pos="{cam_pos}" xyaxes="{cam_axes}" fovy="{cfg.fovy}"/>
    <body name="block" pos="0 0 {hz}">
      <freejoint name="block"/>
      <geom name="block" type="box" size="{hx} {hy} {hz}" mass="0.2" material="matte"
            rgba="0.85 0.2 0.15 1" contype="3" conaffinity="3" condim="3"
            friction="0.5 0.005 0.0001"/>
    </body>
    <body name="pusher" pos="0 0 {hz}">
      <joint name="pusher_x" type="slide" axis="1 0 0" limited="true" range="-{ws} {ws}"/>
      <joint name="pusher_y" type="slide" axis="0 1 0" limited="true" range="-{ws} {ws}"/>
      <geom name="pusher" type="sphere" size="{PUSHER_RADIUS}" mass="0.1" material="matte"
            rgba="0.15 0.3 0.85 1" contype="2" conaffinity="2" condim="1" priority="1"
            solref="0.01 1"/>
      <!-- Visual only: a finger rising from the pusher, so it shows at 64 x 64 pixels. -->
      <geom name="finger" type="capsule" fromto="0 0 0 0 0 0.07" size="0.012" mass="0"
            material="matte" rgba="0.15 0.3 0.85 1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator>
    <velocity name="vx" joint="pusher_x" kv="{_PUSHER_KV}" ctrllimited="true"
              ctrlrange="-{_MAX_SPEED} {_MAX_SPEED}"/>
    <velocity name="vy" joint="pusher_y" kv="{_PUSHER_KV}" ctrllimited="true"
              ctrlrange="-{_MAX_SPEED} {_MAX_SPEED}"/>
  </actuator>
</mujoco>
"""


def quat_yaw(quat: jax.Array) -> jax.Array:
    """Yaw (rotation about world z) of quaternions (w, x, y, z) f32 [..., 4] -> f32 [...]."""
    w, x, y, z = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def yaw_quat(yaw: jax.Array) -> jax.Array:
    """Quaternion (w, x, y, z) of a rotation by `yaw` about z: f32 [...] -> f32 [..., 4]."""
    z = jnp.zeros_like(yaw)
    return jnp.stack([jnp.cos(yaw / 2), z, z, jnp.sin(yaw / 2)], axis=-1)


def block_yaw_error(yaw: jax.Array, goal_yaw: jax.Array) -> jax.Array:
    """|yaw - goal_yaw| modulo pi (the block looks the same turned by pi), in [0, pi/2]."""
    return jnp.abs((yaw - goal_yaw + jnp.pi / 2) % jnp.pi - jnp.pi / 2)


def block_clearance(point: jax.Array, block_xy: jax.Array, yaw: jax.Array) -> jax.Array:
    """2-D signed distance from `point` f32 [..., 2] to the block's footprint (negative
    inside), the block at `block_xy` f32 [..., 2] with yaw f32 [...]."""
    d = point - block_xy
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    local = jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)
    q = jnp.abs(local) - jnp.asarray(BLOCK_HALF[:2])
    outside = jnp.linalg.norm(jnp.maximum(q, 0.0), axis=-1)
    return outside + jnp.minimum(jnp.max(q, axis=-1), 0.0)


class PushEnv(MjxEnv):
    """Push a block to a goal pose with a planar pusher (see module docstring).

    qpos = [block x, y, z, quat (4), pusher x, pusher y]; action f32 [2] = pusher (dx, dy).
    """

    name = "push"
    action_names = ("dx", "dy")

    @staticmethod
    def default_config() -> PushConfig:
        return PushConfig()

    def __init__(self, config: PushConfig | None = None):
        config = config or PushConfig()
        config.validate()
        mj_model = mujoco.MjModel.from_xml_string(_mjcf(config))
        super().__init__(mj_model, config, round(config.control_dt / config.physics_dt))
        ids = lambda kind, n: mujoco.mj_name2id(mj_model, kind, n)  # noqa: E731
        self._camera = ids(mujoco.mjtObj.mjOBJ_CAMERA, "fixed")
        self.pusher_body = ids(mujoco.mjtObj.mjOBJ_BODY, "pusher")
        tiles = np.indices((config.floor_tiles, config.floor_tiles)).sum(0) % 2
        light, dark = np.array([0.78, 0.72, 0.62]), np.array([0.66, 0.6, 0.5])
        self._tiles = np.where(tiles[..., None] == 1, dark, light).astype(np.float32)

    # -- bounds ------------------------------------------------------------------------
    @property
    def action_low(self) -> np.ndarray:
        return np.full(2, -self.config.max_step, np.float32)

    @property
    def action_high(self) -> np.ndarray:
        return np.full(2, self.config.max_step, np.float32)

    # -- env API -----------------------------------------------------------------------
    def sample_poses(self, key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Start block pose f32 [3] (x, y, yaw), pusher xy f32 [2] clear of it, goal f32 [3].

        The pusher is drawn from 16 candidates in the workspace, the first that clears the
        block by 1 cm (the one with the most room if none does: never seen in practice).
        """
        cfg = self.config
        k_block, k_goal, k_pusher = jax.random.split(key, 3)

        def pose(k):
            kxy, kyaw = jax.random.split(k)
            xy = jax.random.uniform(kxy, (2,), minval=-cfg.block_range, maxval=cfg.block_range)
            yaw = jax.random.uniform(kyaw, (), minval=-jnp.pi, maxval=jnp.pi)
            return jnp.concatenate([xy, yaw[None]])

        block, goal = pose(k_block), pose(k_goal)
        cand = jax.random.uniform(k_pusher, (16, 2), minval=-cfg.workspace, maxval=cfg.workspace)
        room = block_clearance(cand, block[None, :2], block[2]) - PUSHER_RADIUS
        ok = room > 0.01
        best = jnp.where(ok.any(), jnp.argmax(ok), jnp.argmax(room))
        return block, cand[best], goal

    def reset(self, key: jax.Array) -> State:
        """A new episode: random block pose, pusher position and goal block pose."""
        return self.reset_to(*self.sample_poses(key))

    def reset_to(self, block: jax.Array, pusher: jax.Array, goal: jax.Array) -> State:
        """An episode from a given layout: block pose f32 [3] (x, y, yaw) resting on the
        table, pusher position f32 [2], goal block pose f32 [3]; everything at rest."""
        block = jnp.asarray(block, jnp.float32)
        pusher = jnp.asarray(pusher, jnp.float32)
        goal = jnp.asarray(goal, jnp.float32)
        model = self.mjx_model
        data = mjx.make_data(model).replace(qpos=self._qpos(block, pusher))
        data = positions(model, data)
        obs = self._obs(model, data)
        metrics = self._metrics(data, goal, jnp.float32(0.0))
        info = {"goal": goal}
        return State(data, obs, -metrics["block_goal_dist"], jnp.float32(0.0), metrics, info)

    def step(self, state: State, action: jax.Array) -> State:
        """Moves the pusher by `action` f32 [2] = (dx, dy) metres over one control step."""
        action, invalid = self.prepare_action(action)
        model = self.mjx_model
        data = state.pipeline_state
        ws = self.config.workspace
        # Targets stay inside the joint range, so the servo never pushes into its limit.
        target = jnp.clip(data.qpos[7:9] + action, -ws + 1e-4, ws - 1e-4)
        n, dt = self.n_substeps, self.config.physics_dt

        def ctrl_fn(d, i):
            return (target - d.qpos[7:9]) / ((n - i) * dt)

        data = self._physics_step(model, data, ctrl_fn)
        obs = self._obs(model, data)
        metrics = self._metrics(data, state.info["goal"], invalid)
        return state.replace(
            pipeline_state=data, obs=obs, reward=-metrics["block_goal_dist"], metrics=metrics
        )

    def observe(self, state: State) -> dict[str, jax.Array]:
        return self._obs(self.mjx_model, state.pipeline_state)

    def goal_obs(self, state: State) -> dict[str, jax.Array]:
        """The observation of the goal configuration: the block at `state.info['goal']`
        (resting on the table, at rest) and the pusher parked at `config.park_xy`.

        The pusher is parked at a fixed workspace corner, not left where it is, so the goal
        image is the same for the whole episode and still looks like a training frame.
        """
        model = self.mjx_model
        qpos = self._qpos(state.info["goal"], jnp.asarray(self.config.park_xy, jnp.float32))
        data = state.pipeline_state.replace(
            qpos=qpos, qvel=jnp.zeros_like(state.pipeline_state.qvel)
        )
        return self._obs(model, positions(model, data))

    # -- helpers -----------------------------------------------------------------------
    def _qpos(self, block: jax.Array, pusher: jax.Array) -> jax.Array:
        """qpos f32 [9] from a block pose f32 [3] (x, y, yaw) and a pusher xy f32 [2]."""
        z = jnp.full((1,), BLOCK_HALF[2], jnp.float32)
        return jnp.concatenate([block[:2], z, yaw_quat(block[2]), pusher]).astype(jnp.float32)

    def block_pose(self, data: mjx.Data) -> jax.Array:
        """f32 [3] block (x, y, yaw), yaw in [-pi, pi)."""
        return jnp.concatenate([data.qpos[:2], quat_yaw(data.qpos[3:7])[None]])

    def _obs(self, model: mjx.Model, data: mjx.Data) -> dict[str, jax.Array]:
        cfg = self.config
        pusher = data.qpos[7:9]
        block = self.block_pose(data)
        proprio = jnp.concatenate(
            [pusher, block[:2], jnp.cos(block[2:]), jnp.sin(block[2:]), data.qvel[6:8]]
        )
        image = render.render(
            model,
            data,
            self._camera,
            cfg.image_size,
            cfg.image_size,
            floor_tiles=jnp.asarray(self._tiles),
            floor_extent=_TABLE_HALF,
        )
        return {"image": image, "pose": jnp.concatenate([pusher, jnp.zeros(1)]), "proprio": proprio}

    def _metrics(self, data: mjx.Data, goal: jax.Array, invalid: jax.Array):
        cfg = self.config
        block = self.block_pose(data)
        dist = jnp.linalg.norm(block[:2] - goal[:2])
        yaw_err = block_yaw_error(block[2], goal[2])
        # Touching: the pusher within 1 mm of the block's footprint (the block stays flat).
        gap = block_clearance(data.qpos[7:9], block[:2], block[2]) - PUSHER_RADIUS
        touching = gap < 1e-3
        success = (dist < cfg.goal_tolerance) & (yaw_err < cfg.yaw_tolerance)
        return {
            "block_goal_dist": dist,
            "block_yaw_error": yaw_err,
            "success": success.astype(jnp.float32),
            "contact": touching.astype(jnp.float32),
            "invalid_action": jnp.asarray(invalid, jnp.float32),
        }

    def exploration_policy(self) -> ScriptedPolicy:
        from wmplan.envs.push_policy import PushExploration  # it imports this module

        return PushExploration(self)
