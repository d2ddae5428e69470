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
# Exploration: pre-push points lie this far (pusher centre to block face) behind the block.
_STANDOFF = PUSHER_RADIUS + 0.025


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
        return PushExploration(self)


# Block faces in the block frame: outward normals (+x, -x, +y, -y) and tangents.
_FACE_NORMAL = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]], np.float32)
_FACE_TANGENT = np.stack([-_FACE_NORMAL[:, 1], _FACE_NORMAL[:, 0]], -1)
_FACE_DEPTH = np.array([BLOCK_HALF[0], BLOCK_HALF[0], BLOCK_HALF[1], BLOCK_HALF[1]], np.float32)
_FACE_HALF_LEN = np.array([BLOCK_HALF[1], BLOCK_HALF[1], BLOCK_HALF[0], BLOCK_HALF[0]], np.float32)


# Corners of the box the approach goes round, counter-clockwise, and every route over up to
# three consecutive (adjacent) corners, padded by repeating the last: [P, 3] corner ids.
_CORNER_SIGNS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]], np.float32)
_CORNER_PATHS = np.array(
    [[i, i, i] for i in range(4)]
    + [[i, (i + s) % 4, (i + s) % 4] for i in range(4) for s in (1, 3)]
    + [[i, (i + s) % 4, (i + 2 * s) % 4] for i in range(4) for s in (1, 3)],
    np.int32,
)


def _segment_hits_box(a: jax.Array, b: jax.Array, half: jax.Array) -> jax.Array:
    """Whether the segment a -> b (f32 [2] each) meets the box [-half, half] (f32 [2]):
    bool [] (slab method)."""
    d = b - a
    safe = jnp.where(jnp.abs(d) < 1e-9, 1e-9, d)
    t0, t1 = (-half - a) / safe, (half - a) / safe
    lo = jnp.max(jnp.minimum(t0, t1))
    hi = jnp.min(jnp.maximum(t0, t1))
    # Axes the segment runs parallel to: inside the slab or never.
    parallel_ok = jnp.all((jnp.abs(d) >= 1e-9) | (jnp.abs(a) <= half))
    return parallel_ok & (lo <= hi) & (hi >= 0.0) & (lo <= 1.0)


class PushExploration(ScriptedPolicy):
    """Scripted exploration for `push` data collection.

    Per episode one of two behaviours (the second with probability `p_push`):
    * smooth random motion: an Ornstein-Uhlenbeck process on the displacement, weakly pulled
      toward the table centre so the pusher does not idle against its joint limits;
    * pushing: pick a face of the block and a contact point on it (the face that pushes the
      block toward the goal with probability `p_goal`, else a random one), go around the
      block to a point just outside that face, then push the face for 3-10 steps at a random
      speed, tracking the face as the block moves and turns; repeat (with probability
      `p_same` on the same face, with a new contact point). Off-centre contacts make
      the block turn, so the data covers translation and rotation under contact, which is
      what a planner asks the world model about. Faces whose pre-push point the pusher
      cannot reach, or (for a block outside the start/goal region) that would carry the
      block further out, are not chosen, so the block stays where it can be pushed back.
    Both add Gaussian noise (`noise` x max_step). The geometry is done in the block frame,
    where the faces are axis-aligned.
    """

    def __init__(
        self,
        env: PushEnv,
        p_push: float = 0.7,
        p_goal: float = 0.5,
        p_same: float = 0.5,
        noise: float = 0.1,
    ):
        self.env = env
        self.p_same = p_same
        self.p_push = p_push
        self.p_goal = p_goal
        self.noise = noise

    @staticmethod
    def _frame(state):
        """Block centre f32 [2] and rotation f32 [2, 2] (block frame -> world)."""
        proprio = state.obs["proprio"]
        c, s = proprio[4], proprio[5]
        return proprio[2:4], jnp.array([[c, -s], [s, c]])

    def _new_push(self, key, state, prev_face=-1):
        """A fresh push: face i32 [], contact offset f32 [] (fraction of the face's half
        length), length i32 [] (steps), speed f32 [] (fraction of max_step)."""
        cfg = self.env.config
        k_face, k_goal, k_off, k_len, k_speed, k_keep = jax.random.split(key, 6)
        block, rot = self._frame(state)
        to_goal = state.info["goal"][:2] - block
        use_goal = jax.random.bernoulli(k_goal, self.p_goal) & (jnp.linalg.norm(to_goal) > 0.03)
        offset = jax.random.uniform(k_off, (), minval=-0.8, maxval=0.8)
        offset = jnp.where(use_goal, 0.3 * offset, offset)
        normal = jnp.asarray(_FACE_NORMAL) @ rot.T  # [4, 2] world outward normals
        pre_local = _FACE_NORMAL * (_FACE_DEPTH + _STANDOFF)[:, None] + (
            _FACE_TANGENT * (offset * _FACE_HALF_LEN)[:, None]
        )
        pre = block + pre_local @ rot.T  # [4, 2]
        push_dir = -normal
        ok = jnp.all(jnp.abs(pre) < cfg.workspace - 0.005, axis=-1)
        outside = jnp.abs(block) > cfg.block_range
        ok &= ~jnp.any(outside & (push_dir * jnp.sign(block) > 0), axis=-1)
        score = jnp.where(use_goal, push_dir @ to_goal, jax.random.uniform(k_face, (4,)))
        inward = push_dir @ -block  # fallback: the face that pushes toward the centre
        face = jnp.where(ok.any(), jnp.argmax(jnp.where(ok, score, -jnp.inf)), jnp.argmax(inward))
        # Often keep pushing the same face (no trip round the block), if it still qualifies.
        keep = (prev_face >= 0) & jax.random.bernoulli(k_keep, self.p_same)
        keep &= ok[jnp.maximum(prev_face, 0)]
        face = jnp.where(keep, prev_face, face)
        length = jax.random.randint(k_len, (), 3, 11)
        speed = jax.random.uniform(k_speed, (), minval=0.3, maxval=1.0)
        return face, offset, length, speed, use_goal & ok.any()

    def init(self, key, state):
        k_mode, k_push = jax.random.split(key)
        face, offset, length, speed, goal_push = self._new_push(k_push, state)
        return {
            "push_mode": jax.random.bernoulli(k_mode, self.p_push),  # bool []
            "ou": jnp.zeros(2),  # f32 [2] OU state (a displacement)
            "pushing": jnp.array(False),  # bool []: pushing, or approaching the face
            "timer": jnp.int32(0),  # i32 []: steps spent in the current phase
            "length": length,  # i32 []: steps the current push lasts
            "face": face,  # i32 []: pushed face (0..3: +x, -x, +y, -y in the block frame)
            "offset": offset,  # f32 []: contact point along the face, in [-1, 1]
            "speed": speed,  # f32 []: push speed as a fraction of max_step
            "goal_push": goal_push,  # bool []: pushing toward the goal (ends there)
        }

    def act(self, key, state, ps):
        env = self.env
        high = jnp.asarray(env.action_high)
        ws = env.config.workspace
        k_ou, k_new, k_noise = jax.random.split(key, 3)
        pusher = state.obs["proprio"][0:2]
        block, rot = self._frame(state)

        # Smooth random motion.
        ou = ps["ou"] - 0.15 * ps["ou"] + 0.35 * high * jax.random.normal(k_ou, (2,))
        ou = jnp.clip(ou, -high, high)
        ou_act = ou - 0.1 * pusher

        # Pushing, in the block frame (faces axis-aligned). The approach to the pre-push
        # point goes straight if that clears the block, else via the corner of a slightly
        # larger box that gives the shortest clear route (a visibility graph on 4 corners).
        face = ps["face"]
        n, t = jnp.asarray(_FACE_NORMAL)[face], jnp.asarray(_FACE_TANGENT)[face]
        depth, half = jnp.asarray(_FACE_DEPTH)[face], jnp.asarray(_FACE_HALF_LEN)[face]
        q = rot.T @ (pusher - block)
        contact_w = ps["offset"] * half
        pre = n * (depth + _STANDOFF) + t * contact_w
        keep_out = jnp.asarray(BLOCK_HALF[:2]) + PUSHER_RADIUS + 0.005
        corners = jnp.asarray(_CORNER_SIGNS) * (jnp.asarray(BLOCK_HALF[:2]) + PUSHER_RADIUS + 0.03)
        hits = jax.vmap(_segment_hits_box, (0, 0, None))
        direct = ~_segment_hits_box(q, pre, keep_out)
        leg_in = ~hits(jnp.broadcast_to(q, corners.shape), corners, keep_out)  # [4]
        leg_out = ~hits(corners, jnp.broadcast_to(pre, corners.shape), keep_out)
        reach = jnp.all(jnp.abs(block + corners @ rot.T) < ws, axis=-1)
        paths = jnp.asarray(_CORNER_PATHS)  # [P, 3] corner ids, consecutive ones adjacent
        pts = corners[paths]  # [P, 3, 2]
        cost = (
            jnp.linalg.norm(pts[:, 0] - q, axis=-1)
            + jnp.linalg.norm(pts[:, 1] - pts[:, 0], axis=-1)
            + jnp.linalg.norm(pts[:, 2] - pts[:, 1], axis=-1)
            + jnp.linalg.norm(pre - pts[:, 2], axis=-1)
        )
        valid = leg_in[paths[:, 0]] & leg_out[paths[:, 2]] & jnp.all(reach[paths], axis=-1)
        best = pts[jnp.argmin(jnp.where(valid, cost, jnp.inf))]  # [3, 2]
        # Skip waypoints already reached.
        near = jnp.linalg.norm(best - q, axis=-1) < 0.015
        via = jnp.where(near[0], jnp.where(near[1], best[2], best[1]), best[0])
        via = jnp.where(near[0] & near[1] & near[2], pre, via)
        # Touching the block (no corner visible): back off along the nearest face's normal.
        axis = jnp.argmax(jnp.abs(q) / jnp.asarray(BLOCK_HALF[:2]))
        back_off = q + 0.03 * jax.nn.one_hot(axis, 2) * jnp.sign(q)
        waypoint = jnp.where(direct, pre, jnp.where(valid.any(), via, back_off))
        arrived = ~ps["pushing"] & (jnp.linalg.norm(pre - q) < 0.02)
        pushing = ps["pushing"] | arrived
        # Pushing aims `push_depth` into the face, so the pusher follows the block (which
        # slides ahead after each step) and stays on the face as the block turns.
        push_depth = ps["speed"] * high[0]
        target = n * (depth + PUSHER_RADIUS - push_depth) + t * contact_w
        target = jnp.where(pushing, target, waypoint)
        push_act = block + rot @ target - pusher
        push_act = jnp.clip(pusher + push_act, -ws, ws) - pusher

        # A push ends after its length, when a push toward the goal gets there, or once it
        # would carry the block out of the start/goal region (the block must stay where the
        # pusher can get behind it); an approach gives up after 15 steps.
        timer = jnp.where(arrived, 0, ps["timer"] + 1)
        push_dir = -(rot @ n)
        ahead = block + 2 * push_depth * push_dir  # where the block is headed (it slides on)
        leaving = jnp.any(
            (jnp.abs(ahead) > env.config.block_range + 0.03) & (push_dir * jnp.sign(block) > 0)
        )
        passed = ps["goal_push"] & ((state.info["goal"][:2] - block) @ push_dir < 0.0)
        done = jnp.where(pushing, (timer >= ps["length"]) | leaving | passed, timer >= 15)
        new_face, new_off, new_len, new_speed, new_goal = self._new_push(k_new, state, face)

        # Scale (not clip per axis) so the approach keeps its direction round the block.
        push_act = push_act / jnp.maximum(1.0, jnp.max(jnp.abs(push_act) / high))
        action = jnp.where(ps["push_mode"], push_act, ou_act)
        action = action + self.noise * high * jax.random.normal(k_noise, (2,))
        action = jnp.clip(action, -high, high)
        new = {
            **ps,
            "ou": ou,
            "pushing": pushing & ~done,
            "timer": jnp.where(done, 0, timer),
            "length": jnp.where(done, new_len, ps["length"]),
            "face": jnp.where(done, new_face, face),
            "offset": jnp.where(done, new_off, ps["offset"]),
            "speed": jnp.where(done, new_speed, ps["speed"]),
            "goal_push": jnp.where(done, new_goal, ps["goal_push"]),
        }
        return action, new
