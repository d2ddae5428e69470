"""`nav`: a mobile robot in procedurally generated rooms, simulated in MJX.

The NWM/CompACT navigation setting (CompACT Sec. G.1, NWM): 4 Hz control, the action is the
waypoint delta (dx, dy, dyaw) in the robot's own frame for the next 0.25 s, the observation is
an egocentric RGB image. Layouts are drawn from a seed: an arena split into up to four rooms by
two interior walls with doorways, coloured box obstacles, wall colours, and a floor of coloured
tiles whose hue differs per room, so that places can be recognised from images. Train and
held-out layouts come from disjoint id ranges (`layout_split`).

Physics: the robot is a sphere on planar joints (slide x, slide y, hinge yaw) driven by
force-limited motors. Every physics substep a deadbeat controller asks for the velocity
`(waypoint - pose) / time_left`, so in free space the robot lands on the commanded waypoint at
the end of the control period; walls and obstacles are real MJX contacts that stop it. (MJX's
`implicitfast` folds a velocity actuator's gain into the mass matrix even when its force
saturates, which made a stiff velocity servo both sluggish and able to push through walls;
the explicit motor drive has neither problem.)

All layouts share one compiled MJX model: the layout only changes geom positions, sizes,
orientations and colours, which `MjxEnv._model` swaps in from `state.info["scene"]` inside the
jitted step, so a vmapped batch steps a different layout in every environment.

The scripted exploration policy, `NavExploration`, is in wmplan/envs/nav_policy.py (it
imports `NavEnv` from here; `NavEnv.exploration_policy` imports it on first use).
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
from wmplan.envs.base import MjxEnv, Scene, ScriptedPolicy, State, box_rbound, positions, wrap_angle

# Layout ids at or above this are held out (never drawn with layout_split="train").
HELDOUT_OFFSET = 1_000_000

_WALL_HALF_THICKNESS = 0.05
_WALL_HALF_HEIGHT = 0.3
_NUM_SEGMENTS = 8
# MJX's sphere-box test (`sphere_convex` in 3.17) reports contacts only once the surfaces
# overlap and ignores geom margins, so the robot can sink into a wall by at most the distance
# it covers in one physics substep (< 4 cm at full speed) before the contact pushes it out.
# Walls are 10 cm thick and the robot 30 cm wide: it can never pass through.
_PALETTE = np.array(
    [
        [0.85, 0.20, 0.20],
        [0.20, 0.65, 0.25],
        [0.20, 0.35, 0.85],
        [0.90, 0.75, 0.15],
        [0.70, 0.25, 0.75],
        [0.15, 0.75, 0.75],
        [0.95, 0.50, 0.15],
        [0.55, 0.55, 0.55],
    ],
    np.float32,
)


@dataclasses.dataclass(frozen=True)
class NavConfig:
    """Configuration of the `nav` task (see `NavEnv.default_config`)."""

    image_size: int = 64  # egocentric camera: image_size x image_size RGB
    fovy: float = 80.0  # egocentric vertical field of view, degrees
    topdown: bool = False  # also render obs["topdown"] from a camera above the arena
    topdown_size: int = 64
    arena_half: float = 3.0  # the arena is [-arena_half, arena_half]^2 metres
    num_obstacles: int = 6
    door_width: float = 0.9
    floor_tiles: int = 12  # floor pattern: floor_tiles x floor_tiles coloured tiles
    robot_radius: float = 0.15
    camera_height: float = 0.25
    layout_seed: int = 0  # seeds the layout generator; a layout is (layout_seed, layout_id)
    layout_split: str = "train"  # "train": ids [0, num_layouts); "heldout": HELDOUT_OFFSET + ...
    num_layouts: int = 1000
    control_dt: float = 0.25  # seconds per action (4 Hz, as NWM)
    physics_dt: float = 0.025
    max_step: tuple = (0.3, 0.15, 0.6)  # |dx|, |dy| (m), |dyaw| (rad) per control step
    goal_tolerance: float = 0.3  # metres, for metrics["success"]

    def validate(self) -> None:
        def need(ok: bool, field: str, what: str):
            if not ok:
                raise ValueError(
                    f"nav config: {field} must be {what}, got {getattr(self, field)!r}"
                )

        need(8 <= self.image_size <= 1024, "image_size", "in [8, 1024]")
        need(8 <= self.topdown_size <= 1024, "topdown_size", "in [8, 1024]")
        need(10.0 <= self.fovy < 170.0, "fovy", "in [10, 170) degrees")
        need(self.arena_half >= 1.5, "arena_half", ">= 1.5 m")
        need(0 <= self.num_obstacles <= 32, "num_obstacles", "in [0, 32]")
        need(
            2 * self.robot_radius + 0.1 < self.door_width < self.arena_half,
            "door_width",
            "wider than the robot and narrower than half the arena",
        )
        need(1 <= self.floor_tiles <= 64, "floor_tiles", "in [1, 64]")
        need(0.05 <= self.robot_radius <= 0.5, "robot_radius", "in [0.05, 0.5] m")
        need(self.layout_split in ("train", "heldout"), "layout_split", "'train' or 'heldout'")
        need(1 <= self.num_layouts < HELDOUT_OFFSET, "num_layouts", f"in [1, {HELDOUT_OFFSET})")
        need(self.physics_dt > 0, "physics_dt", "> 0")
        ratio = self.control_dt / self.physics_dt if self.physics_dt > 0 else 0.0
        need(
            abs(ratio - round(ratio)) < 1e-6 and round(ratio) >= 1,
            "control_dt",
            "a positive multiple of physics_dt",
        )
        need(
            len(self.max_step) == 3 and all(m > 0 for m in self.max_step),
            "max_step",
            "three positive numbers (dx, dy, dyaw)",
        )
        need(self.goal_tolerance > 0, "goal_tolerance", "> 0")


def _mjcf(cfg: NavConfig) -> str:
    """The MJCF of the shared model; geom placements are placeholders the layout replaces."""
    r, t, h = cfg.arena_half, _WALL_HALF_THICKNESS, _WALL_HALF_HEIGHT
    walls = []
    for i, (x, y, sx, sy) in enumerate(
        [(0, r + t, r + 2 * t, t), (0, -r - t, r + 2 * t, t), (r + t, 0, t, r), (-r - t, 0, t, r)]
    ):
        walls.append(
            f'<geom name="outer{i}" type="box" pos="{x} {y} {h}" size="{sx} {sy} {h}" '
            f'class="wall"/>'
        )
    for i in range(_NUM_SEGMENTS):
        walls.append(
            f'<geom name="seg{i}" type="box" pos="0 0 -5" size="0.1 {t} {h}" class="wall"/>'
        )
    for i in range(cfg.num_obstacles):
        walls.append(
            f'<geom name="obst{i}" type="box" pos="0 0 -5" size="0.2 0.2 0.2" class="wall"/>'
        )
    # A topdown camera sees the whole arena: tan(fovy/2) = (r + margin) / height.
    top_h = 3.0 * r
    top_fovy = math.degrees(2 * math.atan((r + 0.3) / top_h))
    rr = cfg.robot_radius
    # The drive is a force-limited deadbeat velocity controller (see NavEnv.step): motors
    # whose force limit (40 m/s^2 of acceleration) keeps the drive weaker than the wall
    # contacts, whose impedance (solimp 0.99) lets at most ~1% of a push leak through.
    mass, inertia = 5.0, 0.05
    f_lin, f_yaw = 40.0 * mass, 400.0 * inertia
    return f"""
<mujoco model="wmplan_nav">
  <option timestep="{cfg.physics_dt}" integrator="Euler" cone="pyramidal"
          iterations="8" ls_iterations="8" gravity="0 0 0"
          solver="CG" jacobian="sparse">
    <!-- CG and the sparse mass-matrix factorisation keep LAPACK's batched Cholesky out of
         the step: on 2-core CPUs it was seen to deadlock XLA's thread pool. -->
    <!-- The robot's parent is the world body; without this its contacts with the
         (world-body) walls would be filtered out. -->
    <flag filterparent="disable"/>
  </option>
  <asset><material name="matte" rgba="1 1 1 1"/></asset>
  <default>
    <default class="wall">
      <geom contype="0" conaffinity="1" condim="1" material="matte" rgba="0.8 0.8 0.8 1"
            solimp="0.99 0.999 0.001" solref="0.02 1"/>
    </default>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="{r} {r} 0.1" contype="0" conaffinity="0"
          material="matte" rgba="0.6 0.6 0.6 1"/>
    {"".join(walls)}
    <camera name="topdown" pos="0 0 {top_h}" xyaxes="1 0 0 0 1 0" fovy="{top_fovy}"/>
    <body name="robot" pos="0 0 {rr}">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="{mass}" diaginertia="{inertia} {inertia} {inertia}"/>
      <geom name="robot" type="sphere" size="{rr}" contype="1" conaffinity="0" condim="1"
            material="matte" rgba="0.95 0.95 0.95 1"/>
      <geom name="nose" type="box" pos="{rr} 0 0" size="{rr / 2} {rr / 4} {rr / 4}"
            contype="0" conaffinity="0" material="matte" rgba="0.1 0.1 0.1 1"/>
      <camera name="ego" pos="{rr * 0.5} 0 {cfg.camera_height - rr}" xyaxes="0 -1 0 0.26 0 0.97"
              fovy="{cfg.fovy}"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="fx" joint="x" ctrllimited="true" ctrlrange="-{f_lin} {f_lin}"/>
    <motor name="fy" joint="y" ctrllimited="true" ctrlrange="-{f_lin} {f_lin}"/>
    <motor name="tyaw" joint="yaw" ctrllimited="true" ctrlrange="-{f_yaw} {f_yaw}"/>
  </actuator>
</mujoco>
"""


def _yaw_quat(yaw: jax.Array) -> jax.Array:
    """Quaternion (w, x, y, z) of a rotation by `yaw` about z: f32 [...] -> f32 [..., 4]."""
    z = jnp.zeros_like(yaw)
    return jnp.stack([jnp.cos(yaw / 2), z, z, jnp.sin(yaw / 2)], axis=-1)


def box_clearance(points: jax.Array, centers: jax.Array, half: jax.Array, yaw: jax.Array):
    """2-D signed distance from points to yawed rectangles.

    Args:
      points: f32 [P, 2]; centers: f32 [G, 2]; half: f32 [G, 2] half-extents; yaw: f32 [G].
    Returns:
      f32 [P, G] signed distance (negative inside).
    """
    d = points[:, None, :] - centers[None]  # [P, G, 2]
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    local = jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)
    q = jnp.abs(local) - half
    outside = jnp.linalg.norm(jnp.maximum(q, 0.0), axis=-1)
    inside = jnp.minimum(jnp.max(q, axis=-1), 0.0)
    return outside + inside


class NavEnv(MjxEnv):
    """Mobile-robot navigation in procedurally generated rooms (see module docstring)."""

    name = "nav"

    @staticmethod
    def default_config() -> NavConfig:
        return NavConfig()

    def __init__(self, config: NavConfig | None = None):
        config = config or NavConfig()
        config.validate()
        mj_model = mujoco.MjModel.from_xml_string(_mjcf(config))
        super().__init__(mj_model, config, round(config.control_dt / config.physics_dt))
        name = lambda kind, n: mujoco.mj_name2id(mj_model, kind, n)  # noqa: E731
        g = mujoco.mjtObj.mjOBJ_GEOM
        self._floor = name(g, "floor")
        self._outer = np.array([name(g, f"outer{i}") for i in range(4)])
        self._segs = np.array([name(g, f"seg{i}") for i in range(_NUM_SEGMENTS)])
        self._obst = np.array([name(g, f"obst{i}") for i in range(config.num_obstacles)], int)
        self._robot_body = name(mujoco.mjtObj.mjOBJ_BODY, "robot")
        self._robot_geom = name(g, "robot")
        self._ego = name(mujoco.mjtObj.mjOBJ_CAMERA, "ego")
        self._top = name(mujoco.mjtObj.mjOBJ_CAMERA, "topdown")
        self._dof_inertia = np.array(
            [mj_model.body_mass[self._robot_body]] * 2
            + [mj_model.body_inertia[self._robot_body][2]],
            np.float32,
        )
        # Geoms the robot can hit: outer walls, wall segments, obstacles.
        self._solid = np.concatenate([self._outer, self._segs, self._obst]).astype(int)

    # -- bounds ------------------------------------------------------------------------
    @property
    def action_low(self) -> np.ndarray:
        return -np.asarray(self.config.max_step, np.float32)

    @property
    def action_high(self) -> np.ndarray:
        return np.asarray(self.config.max_step, np.float32)

    action_names = ("dx", "dy", "dyaw")

    # -- layouts -----------------------------------------------------------------------
    def layout_id_from_key(self, key: jax.Array) -> jax.Array:
        """Draws a layout id i32 [] from this config's split."""
        lid = jax.random.randint(key, (), 0, self.config.num_layouts)
        offset = HELDOUT_OFFSET if self.config.layout_split == "heldout" else 0
        return lid + offset

    def make_scene(self, layout_id: jax.Array) -> Scene:
        """The scene of layout `layout_id` (i32 []): a pure function of (layout_seed, id)."""
        cfg = self.config
        r, t, h = cfg.arena_half, _WALL_HALF_THICKNESS, _WALL_HALF_HEIGHT
        # threefry whatever the process default: a layout must be the same function of
        # (layout_seed, id) in every program, batched or not (rbg streams change under vmap).
        base = jax.random.key(cfg.layout_seed, impl="threefry2x32")
        key = jax.random.fold_in(base, layout_id)
        k_cross, k_door, k_keep, k_obs, k_col, k_tile = jax.random.split(key, 6)
        m = self.mj_model
        pos = jnp.asarray(m.geom_pos, jnp.float32)
        quat = jnp.asarray(m.geom_quat, jnp.float32)
        size = jnp.asarray(m.geom_size, jnp.float32)
        rgba = jnp.asarray(m.geom_rgba, jnp.float32)

        # Interior walls: a vertical line x = cx and a horizontal line y = cy crossing at
        # (cx, cy); each of the four half-lines from the crossing to the outer wall may exist
        # and has one doorway.
        cx, cy = jax.random.uniform(k_cross, (2,), minval=-0.3 * r, maxval=0.3 * r)
        # Half-lines: (start, end) along the line's axis, the fixed coordinate, axis (0=x, 1=y).
        starts = jnp.array([cy, cy, cx, cx])
        ends = jnp.array([r, -r, r, -r])
        fixed = jnp.array([cx, cx, cy, cy])
        along_y = jnp.array([True, True, False, False])  # first two run along y at x = cx
        length = jnp.abs(ends - starts)
        u = jax.random.uniform(k_door, (4,))
        margin = cfg.door_width / 2 + 0.15
        door = margin + u * jnp.maximum(length - 2 * margin, 0.0)  # door centre from start
        direction = jnp.sign(ends - starts)
        a0 = starts
        a1 = starts + direction * (door - cfg.door_width / 2)
        b0 = starts + direction * (door + cfg.door_width / 2)
        b1 = ends
        seg_lo = jnp.stack([a0, b0], 1).reshape(-1)  # [8]
        seg_hi = jnp.stack([a1, b1], 1).reshape(-1)
        seg_fixed = jnp.repeat(fixed, 2)
        seg_along_y = jnp.repeat(along_y, 2)
        keep = jnp.repeat(jax.random.bernoulli(k_keep, 0.8, (4,)), 2)
        mid = (seg_lo + seg_hi) / 2
        half_len = jnp.maximum(jnp.abs(seg_hi - seg_lo) / 2, 0.01)
        seg_x = jnp.where(seg_along_y, seg_fixed, mid)
        seg_y = jnp.where(seg_along_y, mid, seg_fixed)
        seg_z = jnp.where(keep, h, -10.0)  # removed walls go under the floor
        seg_pos = jnp.stack([seg_x, seg_y, seg_z], -1)
        seg_size = jnp.stack(
            [
                jnp.where(seg_along_y, t, half_len),
                jnp.where(seg_along_y, half_len, t),
                jnp.full_like(half_len, h),
            ],
            -1,
        )
        pos = pos.at[self._segs].set(seg_pos)
        size = size.at[self._segs].set(seg_size)

        # Obstacles: yawed boxes of random size and colour; some absent.
        n = cfg.num_obstacles
        ko = jax.random.split(k_obs, 5)
        o_xy = jax.random.uniform(ko[0], (n, 2), minval=-r + 0.5, maxval=r - 0.5)
        o_half = jax.random.uniform(ko[1], (n, 2), minval=0.12, maxval=0.35)
        o_hz = jax.random.uniform(ko[2], (n,), minval=0.1, maxval=0.4)
        o_yaw = jax.random.uniform(ko[3], (n,), minval=-jnp.pi, maxval=jnp.pi)
        o_keep = jax.random.bernoulli(ko[4], 0.85, (n,))
        o_pos = jnp.concatenate([o_xy, jnp.where(o_keep, o_hz, -10.0)[:, None]], -1)
        pos = pos.at[self._obst].set(o_pos)
        size = size.at[self._obst].set(jnp.concatenate([o_half, o_hz[:, None]], -1))
        quat = quat.at[self._obst].set(_yaw_quat(o_yaw))

        # Colours: walls from a shuffled palette, obstacles too, with jitter.
        palette = jnp.asarray(_PALETTE)
        kc = jax.random.split(k_col, 4)
        outer_c = palette[jax.random.permutation(kc[0], len(_PALETTE))[:4]]
        seg_c = jnp.repeat(palette[jax.random.randint(kc[1], (4,), 0, len(_PALETTE))], 2, 0)
        seg_c = 0.55 + 0.45 * seg_c  # interior walls lighter than outer ones
        obs_c = palette[jax.random.randint(kc[2], (n,), 0, len(_PALETTE))]
        obs_c = jnp.clip(obs_c + 0.1 * jax.random.normal(kc[3], obs_c.shape), 0.0, 1.0)
        alpha = lambda c, vis: jnp.concatenate([c, vis[:, None].astype(jnp.float32)], -1)  # noqa: E731
        rgba = rgba.at[self._outer].set(alpha(outer_c, jnp.ones(4, bool)))
        rgba = rgba.at[self._segs].set(alpha(seg_c, keep))
        rgba = rgba.at[self._obst].set(alpha(obs_c, o_keep))

        # Floor: tiles coloured by room (quadrant around the crossing) plus per-tile jitter.
        nt = cfg.floor_tiles
        centres = (jnp.arange(nt) + 0.5) / nt * 2 * r - r
        tx, ty = jnp.meshgrid(centres, centres, indexing="ij")
        room = (tx > cx).astype(jnp.int32) * 2 + (ty > cy).astype(jnp.int32)  # [nt, nt]
        kt = jax.random.split(k_tile, 2)
        room_hue = 0.35 + 0.4 * jax.random.uniform(kt[0], (4, 3))
        tiles = room_hue[room] + 0.12 * jax.random.uniform(kt[1], (nt, nt, 3), minval=-1.0)
        tiles = jnp.clip(tiles, 0.0, 1.0)

        rbound = (
            jnp.asarray(m.geom_rbound, jnp.float32)
            .at[self._solid]
            .set(box_rbound(size[self._solid]))
        )
        return Scene(pos, quat, size, rgba, rbound, tiles)

    def free_positions(self, key: jax.Array, scene: Scene, n: int, clearance: float):
        """Samples `n` positions f32 [n, 2] whose distance to every solid geom > clearance.

        Rejection sampling with a fixed budget of candidates (jittable); when every candidate
        of a draw is blocked (vanishingly rare) the one with the most room is used.
        """
        r = self.config.arena_half
        cand = jax.random.uniform(key, (n, 64, 2), minval=-r + 0.3, maxval=r - 0.3)
        ids = self._solid
        yaw = 2 * jnp.arctan2(scene.geom_quat[ids, 3], scene.geom_quat[ids, 0])
        visible = scene.geom_pos[ids, 2] > 0
        dist = jax.vmap(
            lambda p: box_clearance(p, scene.geom_pos[ids, :2], scene.geom_size[ids, :2], yaw)
        )(cand)  # [n, 64, G]
        dist = jnp.where(visible, dist, jnp.inf).min(-1)  # [n, 64]
        ok = dist > clearance
        best = jnp.where(ok.any(-1), jnp.argmax(ok, -1), jnp.argmax(dist, -1))
        return jnp.take_along_axis(cand, best[:, None, None], 1)[:, 0]

    # -- env API -----------------------------------------------------------------------
    def reset(self, key: jax.Array) -> State:
        """A new episode in a layout drawn from the configured split."""
        k_layout, k_rest = jax.random.split(key)
        return self.reset_to_layout(k_rest, self.layout_id_from_key(k_layout))

    def reset_to_layout(self, key: jax.Array, layout_id: jax.Array) -> State:
        """A new episode in layout `layout_id` (i32 []), start and goal drawn from `key`."""
        scene = self.make_scene(layout_id)
        k_pos, k_yaw = jax.random.split(key)
        start_goal = self.free_positions(k_pos, scene, 2, self.config.robot_radius + 0.15)
        yaws = jax.random.uniform(k_yaw, (2,), minval=-jnp.pi, maxval=jnp.pi)
        model = self._model(scene)
        data = mjx.make_data(model)
        data = data.replace(qpos=jnp.array([start_goal[0, 0], start_goal[0, 1], yaws[0]]))
        data = mjx.forward(model, data)
        goal = jnp.array([start_goal[1, 0], start_goal[1, 1], yaws[1]])
        info = {"scene": scene, "layout_id": jnp.asarray(layout_id, jnp.int32), "goal": goal}
        obs = self._obs(model, data, scene)
        metrics = self._metrics(data, goal, jnp.float32(0.0))
        zero = jnp.float32(0.0)
        return State(data, obs, -metrics["goal_dist"], zero, metrics, info)

    def step(self, state: State, action: jax.Array) -> State:
        """Moves the robot by the waypoint delta `action` f32 [3] = (dx, dy, dyaw)."""
        action, invalid = self.prepare_action(action)
        scene = state.info["scene"]
        model = self._model(scene)
        data = state.pipeline_state
        x, y, yaw = data.qpos[0], data.qpos[1], data.qpos[2]
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        target = jnp.array(
            [x + c * action[0] - s * action[1], y + s * action[0] + c * action[1], yaw + action[2]]
        )
        n, dt = self.n_substeps, self.mj_model.opt.timestep

        # Deadbeat velocity control toward the waypoint: the velocity that reaches it by the
        # end of the period, reached in one substep (force = inertia * dv / dt); the
        # actuators' ctrlrange clips the force.
        inertia = jnp.asarray(self._dof_inertia)

        v_max = 1.25 * jnp.asarray(self.config.max_step) / self.config.control_dt

        def ctrl_fn(d, i):
            v_des = jnp.clip((target - d.qpos[:3]) / ((n - i) * dt), -v_max, v_max)
            return inertia * (v_des - d.qvel[:3]) / dt

        data = self._physics_step(model, data, ctrl_fn)
        obs = self._obs(model, data, scene)
        metrics = self._metrics(data, state.info["goal"], invalid)
        return state.replace(
            pipeline_state=data, obs=obs, reward=-metrics["goal_dist"], metrics=metrics
        )

    # -- observations ------------------------------------------------------------------
    def pose(self, data: mjx.Data) -> jax.Array:
        """f32 [3] (x, y, yaw) with yaw wrapped to [-pi, pi)."""
        return jnp.array([data.qpos[0], data.qpos[1], wrap_angle(data.qpos[2])])

    def _obs(self, model: mjx.Model, data: mjx.Data, scene: Scene) -> dict[str, jax.Array]:
        cfg = self.config
        yaw = data.qpos[2]
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        vx, vy, wz = data.qvel[0], data.qvel[1], data.qvel[2]
        proprio = jnp.array([c, s, c * vx + s * vy, -s * vx + c * vy, wz])
        obs = {
            "image": self._render(model, data, scene, self._ego, cfg.image_size, ego=True),
            "pose": self.pose(data),
            "proprio": proprio,
        }
        if cfg.topdown:
            obs["topdown"] = self._render(model, data, scene, self._top, cfg.topdown_size, False)
        return obs

    def _render(self, model, data, scene, camera, size, ego):
        return render.render(
            model,
            data,
            camera,
            size,
            size,
            floor_tiles=scene.floor_tiles,
            floor_extent=self.config.arena_half,
            body_exclude=self._robot_body if ego else -1,
        )

    def observe(self, state: State) -> dict[str, jax.Array]:
        scene = state.info["scene"]
        return self._obs(self._model(scene), state.pipeline_state, scene)

    def goal_obs(self, state: State) -> dict[str, jax.Array]:
        """The observation the robot would have at its goal pose `state.info['goal']`."""
        scene = state.info["scene"]
        model = self._model(scene)
        data = state.pipeline_state.replace(qpos=state.info["goal"], qvel=jnp.zeros(3))
        data = positions(model, data)
        return self._obs(model, data, scene)

    def _metrics(self, data: mjx.Data, goal: jax.Array, invalid: jax.Array):
        pose = self.pose(data)
        dist = jnp.linalg.norm(pose[:2] - goal[:2])
        contact = data._impl.contact
        touching = jnp.any((contact.dist < 1e-3) & (contact.geom1 >= 0))
        return {
            "goal_dist": dist,
            "yaw_error": jnp.abs(wrap_angle(pose[2] - goal[2])),
            "success": (dist < self.config.goal_tolerance).astype(jnp.float32),
            "collision": touching.astype(jnp.float32),
            "invalid_action": jnp.asarray(invalid, jnp.float32),
        }

    def exploration_policy(self) -> ScriptedPolicy:
        from wmplan.envs.nav_policy import NavExploration  # it imports this module

        return NavExploration(self)
