"""`manipulator`: dm_control's planar manipulator, bring-ball variant, in MJX.

A second manipulation setting for the CompACT-style pipeline (CompACT Sec. D, closed-loop
manipulation; Sec. G.2, the block-causal manipulation world model): a 4-link planar arm with
a two-finger hand must bring a ball to a target position; the planner is given the target as
a goal image (`goal_obs`). The model is dm_control's `manipulator.xml` with the peg, slot,
cup and target peg removed, exactly as `dm_control.suite.manipulator.make_model(use_peg=False,
insert=False)` does; the observation is its `fixed` camera (fovy 4 degrees at 16 m: an almost
orthographic side view of the 1.1 m tall arena).

Changes to the physics, all for MJX speed, measured against the original (timestep 0.001,
elliptic cone, 100 Newton iterations, every geom colliding) with MuJoCo's C engine (24
episodes x 200 steps of smooth random control) and with MJX (16 episodes x 100 steps of the
exploration policy, which grasps and flings the ball):
* Contacts are an explicit list of 37 `<pair>`s instead of all-pairs filtering (133 pairs,
  173 contact slots, 527 constraint rows in MJX; now 45 slots): ball against floor, walls,
  arm and hand; the lower arm and hand against the floor; the fingertips against the side
  walls. Dropped: arm self-collision and contacts that cannot happen (the background plane,
  the upper arm and the floor, ...). Pairs get the geoms' friction, solref and solimp (MuJoCo's
  `<pair>` defaults are softer; with them the ball sank 18 mm into the floor).
* timestep 0.0025 s, 20 substeps per 0.05 s control step (dm_control: 0.001 s, 0.01 s
  control), pyramidal friction cone (MJX has no elliptic cone for the condim-1 pairs), 8
  Newton iterations. Free-arm joint angles match the original within 3e-4 rad (median) after
  10 control steps (already at 0.005 s). The ball is the stiff part: at 0.005 s, contacts
  between hand, ball and floor spun and flung it (ball spin 99th percentile 271 rad/s, speed
  4.5 m/s, vs 84 rad/s and 2.0 m/s at 0.001 s); at 0.0025 s: 108 rad/s and 2.4 m/s. With 4
  iterations MJX's solver also failed to converge on some ball-wall-floor corner contacts
  that the C engine solved.
* The `target_ball` ghost is removed: the goal is given as `goal_obs`, not drawn into every
  frame. Colours are set on the geoms (the renderer draws no textures), the ball gets its own
  colour so that it stands out at 64 x 64, and a visual-only slab marks the floor (seen
  edge-on by the camera, the floor plane is invisible).

The scripted exploration policy, `ManipulatorExploration`, is in
wmplan/envs/manipulator_policy.py (it imports `ManipulatorEnv` and `reach_angles` from here;
`ManipulatorEnv.exploration_policy` imports it on first use).
"""

from __future__ import annotations

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from lxml import etree
from mujoco import mjx

from wmplan.envs import render
from wmplan.envs.base import MjxEnv, ScriptedPolicy, State, positions, wrap_angle

# dm_control probes for an OpenGL backend on import (GLFW warns without a display); wmplan
# renders in JAX and uses dm_control only for the model's XML.
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from dm_control.suite import common
    from dm_control.utils import xml_tools

ARM_JOINTS = (
    "arm_root", "arm_shoulder", "arm_elbow", "arm_wrist", "finger", "fingertip", "thumb",
    "thumbtip",
)  # fmt: skip
_HAND_GEOMS = (
    "hand", "palm1", "palm2", "thumb1", "thumb2", "thumbtip1", "thumbtip2", "finger1",
    "finger2", "fingertip1", "fingertip2",
)  # fmt: skip
_TIPS = ("fingertip1", "fingertip2", "thumbtip1", "thumbtip2")
BALL_RADIUS = 0.022
_ARM_BASE = (0.0, 0.4)  # (x, z) of the root joint
# Link lengths of the closed-form 2-link reach (`reach_angles`): root -> elbow (upper + middle
# arm, shoulder straight), elbow -> pinch site or grasp site (lower arm + hand, wrist straight).
_LINK1, _LINK2_PINCH, _LINK2_GRASP = 0.33, 0.21, 0.185
_GOAL_FINGERS = 0.8  # thumb / finger angle of the goal pose: closed on the ball


@dataclasses.dataclass(frozen=True)
class ManipulatorConfig:
    """Configuration of the `manipulator` task (see `ManipulatorEnv.default_config`)."""

    image_size: int = 64  # the `fixed` camera: image_size x image_size RGB
    control_dt: float = 0.05  # seconds per action (ctrl held for control_dt / physics_dt)
    physics_dt: float = 0.0025
    solver_iterations: int = 8  # Newton iterations (and line-search iterations)
    goal_tolerance: float = 0.03  # ball centre to target (m), for success
    ball_x_range: tuple = (-0.4, 0.4)  # initial ball position (it drops onto the floor)
    ball_z_range: tuple = (0.05, 0.5)
    target_x_range: tuple = (-0.4, 0.4)  # target ball position (dm_control's ranges)
    target_z_range: tuple = (0.1, 0.4)

    def validate(self) -> None:
        def need(ok: bool, field: str, what: str):
            if not ok:
                raise ValueError(
                    f"manipulator config: {field} must be {what}, got {getattr(self, field)!r}"
                )

        need(8 <= self.image_size <= 1024, "image_size", "in [8, 1024]")
        need(0.0 < self.physics_dt <= 0.005, "physics_dt", "in (0, 0.005] s")
        ratio = self.control_dt / self.physics_dt if self.physics_dt > 0 else 0.0
        need(
            abs(ratio - round(ratio)) < 1e-6 and round(ratio) >= 1,
            "control_dt",
            "a positive multiple of physics_dt",
        )
        need(1 <= self.solver_iterations <= 100, "solver_iterations", "in [1, 100]")
        need(self.goal_tolerance > 0, "goal_tolerance", "> 0")
        for field, lo, hi in (
            ("ball_x_range", -0.5, 0.5),
            ("ball_z_range", BALL_RADIUS, 0.8),
            ("target_x_range", -0.5, 0.5),
            ("target_z_range", BALL_RADIUS, 0.8),
        ):
            r = getattr(self, field)
            need(
                len(r) == 2 and lo <= r[0] <= r[1] <= hi,
                field,
                f"(low, high) with {lo} <= low <= high <= {hi}",
            )


def _mjcf(cfg: ManipulatorConfig) -> str:
    """dm_control's manipulator.xml, bring-ball variant, with the changes listed above."""
    root = etree.XML(common.read_model("manipulator.xml"), etree.XMLParser(remove_blank_text=True))
    # make_model(use_peg=False, insert=False) removes these; target_ball goes too (a
    # contact-free ghost: the goal is shown by goal_obs instead).
    for name in ("peg", "target_peg", "slot", "cup", "target_ball"):
        body = xml_tools.find_element(root, "body", name)
        body.getparent().remove(body)
    opt = root.find("option")
    opt.set("timestep", str(cfg.physics_dt))
    opt.set("cone", "pyramidal")
    opt.set("iterations", str(cfg.solver_iterations))
    opt.set("ls_iterations", str(cfg.solver_iterations))
    default = root.find("default")
    default.find("geom").set("contype", "0")
    default.find("geom").set("conaffinity", "0")
    # The geom defaults (friction .7, solref .005 1, solimp .9 .97 .001) for explicit pairs.
    etree.SubElement(
        default, "pair", friction="0.7 0.7 0.005 0.0001 0.0001", solref="0.005 1",
        solimp="0.9 0.97 0.001",
    )  # fmt: skip
    contact = etree.SubElement(root, "contact")
    for g in ("floor", "wall1", "wall2", "upper_arm", "middle_arm", "lower_arm", *_HAND_GEOMS):
        etree.SubElement(contact, "pair", geom1="ball", geom2=g)
    for g in ("lower_arm", *_HAND_GEOMS):
        etree.SubElement(contact, "pair", geom1=g, geom2="floor", condim="1")
    for g in _TIPS:
        for wall in ("wall1", "wall2"):
            etree.SubElement(contact, "pair", geom1=g, geom2=wall, condim="1")
    # Colours for the ray-cast renderer (it draws no textures); the ball gets its own colour
    # (dm_control draws it like the arm) so it stands out at 64 x 64.
    for geom in root.iter("geom"):
        name = geom.get("name")
        if name in ("floor", "wall1", "wall2"):
            geom.set("rgba", "0.16 0.26 0.36 1")
        elif name == "background":
            geom.set("rgba", "0.22 0.32 0.42 1")
        elif name == "ball":
            geom.set("rgba", "0.95 0.75 0.2 1")
    # Visual only: the edge-on floor plane is invisible from the camera; a slab under it
    # shows where the floor is (instead of sky below the arena).
    etree.SubElement(
        root.find("worldbody"), "geom", name="floor_slab", type="box", pos="0 0 -0.2",
        size="1 0.2 0.2", rgba="0.1 0.15 0.2 1", contype="0", conaffinity="0",
    )  # fmt: skip
    return etree.tostring(root, encoding="unicode")


class ManipulatorEnv(MjxEnv):
    """dm_control planar manipulator, bring ball (see module docstring).

    Action f32 [5]: ctrl of the root, shoulder, elbow, wrist and grasp motors in [-1, 1].
    """

    name = "manipulator"
    action_names = ("root", "shoulder", "elbow", "wrist", "grasp")

    @staticmethod
    def default_config() -> ManipulatorConfig:
        return ManipulatorConfig()

    def __init__(self, config: ManipulatorConfig | None = None):
        config = config or ManipulatorConfig()
        config.validate()
        mj_model = mujoco.MjModel.from_xml_string(_mjcf(config), common.ASSETS)
        super().__init__(mj_model, config, round(config.control_dt / config.physics_dt))
        obj = mujoco.mjtObj
        ids = lambda kind, n: mujoco.mj_name2id(mj_model, kind, n)  # noqa: E731
        self._camera = ids(obj.mjOBJ_CAMERA, "fixed")
        self._hand_body = ids(obj.mjOBJ_BODY, "hand")
        self._ball_body = ids(obj.mjOBJ_BODY, "ball")
        self._pinch = ids(obj.mjOBJ_SITE, "pinch")
        self._arm_qpos = np.array(
            [mj_model.jnt_qposadr[ids(obj.mjOBJ_JOINT, j)] for j in ARM_JOINTS]
        )
        self._arm_dof = np.array([mj_model.jnt_dofadr[ids(obj.mjOBJ_JOINT, j)] for j in ARM_JOINTS])
        self._ball_qpos = np.array(
            [mj_model.jnt_qposadr[ids(obj.mjOBJ_JOINT, j)] for j in ("ball_x", "ball_z", "ball_y")]
        )
        self._ball_dof = np.array(
            [mj_model.jnt_dofadr[ids(obj.mjOBJ_JOINT, j)] for j in ("ball_x", "ball_z", "ball_y")]
        )
        # ball_x / ball_z slide from ref (.4, .4): world position = qpos (ref = body pos).
        limited = mj_model.jnt_limited[[ids(obj.mjOBJ_JOINT, j) for j in ARM_JOINTS]].astype(bool)
        rng = mj_model.jnt_range[[ids(obj.mjOBJ_JOINT, j) for j in ARM_JOINTS]]
        self._arm_low = np.where(limited, rng[:, 0], -np.pi).astype(np.float32)
        self._arm_high = np.where(limited, rng[:, 1], np.pi).astype(np.float32)
        # Geoms checked for overlap with the ball / the floor when sampling a start state.
        self._arm_geoms = np.array(
            [ids(obj.mjOBJ_GEOM, g) for g in ("upper_arm", "middle_arm", "lower_arm", *_HAND_GEOMS)]
        )
        self._low_geoms = np.array([ids(obj.mjOBJ_GEOM, g) for g in ("lower_arm", *_HAND_GEOMS)])

    # -- bounds ------------------------------------------------------------------------
    @property
    def action_low(self) -> np.ndarray:
        return self.mj_model.actuator_ctrlrange[:, 0].astype(np.float32)

    @property
    def action_high(self) -> np.ndarray:
        return self.mj_model.actuator_ctrlrange[:, 1].astype(np.float32)

    # -- env API -----------------------------------------------------------------------
    def reset(self, key: jax.Array) -> State:
        """Random arm angles (hand symmetrised, as dm_control), ball position and target.

        dm_control redraws until nothing penetrates; here 8 candidate arm poses are drawn and
        the first whose arm clears the ball and the floor is used (the one with most room if
        none does).
        """
        cfg = self.config
        k_arm, k_ball, k_target = jax.random.split(key, 3)
        n = 8
        arm = jax.random.uniform(
            k_arm, (n, len(ARM_JOINTS)), minval=self._arm_low, maxval=self._arm_high
        )
        arm = arm.at[:, 4].set(arm[:, 6])  # finger = thumb
        kbx, kbz = jax.random.split(k_ball)
        ball = jnp.stack(
            [
                jax.random.uniform(kbx, (), minval=cfg.ball_x_range[0], maxval=cfg.ball_x_range[1]),
                jax.random.uniform(kbz, (), minval=cfg.ball_z_range[0], maxval=cfg.ball_z_range[1]),
            ]
        )
        ktx, ktz = jax.random.split(k_target)
        target = jnp.stack(
            [
                jax.random.uniform(
                    ktx, (), minval=cfg.target_x_range[0], maxval=cfg.target_x_range[1]
                ),
                jax.random.uniform(
                    ktz, (), minval=cfg.target_z_range[0], maxval=cfg.target_z_range[1]
                ),
            ]
        )
        model = self.mjx_model
        qpos = jax.vmap(lambda a: self._qpos(a, ball))(arm)
        cand = jax.vmap(lambda q: mjx.kinematics(model, mjx.make_data(model).replace(qpos=q)))(qpos)
        room = jax.vmap(self._clearance)(cand)  # [n]
        ok = room > 0.005
        best = jnp.where(ok.any(), jnp.argmax(ok), jnp.argmax(room))
        data = mjx.camlight(model, jax.tree.map(lambda x: x[best], cand))
        return self._start(data, target)

    def reset_to(self, arm: jax.Array, ball: jax.Array, target: jax.Array) -> State:
        """An episode from arm joint angles f32 [8] (ARM_JOINTS order), ball (x, z) f32 [2]
        and target (x, z) f32 [2]; everything at rest."""
        model = self.mjx_model
        qpos = self._qpos(jnp.asarray(arm, jnp.float32), jnp.asarray(ball, jnp.float32))
        data = positions(model, mjx.make_data(model).replace(qpos=qpos))
        return self._start(data, jnp.asarray(target, jnp.float32))

    def _start(self, data: mjx.Data, target: jax.Array) -> State:
        model = self.mjx_model
        obs = self._obs(model, data)
        metrics = self._metrics(data, target, jnp.float32(0.0))
        info = {"goal": target}
        return State(data, obs, -metrics["ball_target_dist"], jnp.float32(0.0), metrics, info)

    def step(self, state: State, action: jax.Array) -> State:
        """Holds ctrl `action` f32 [5] for one control step (n_substeps physics steps)."""
        action, invalid = self.prepare_action(action)
        model = self.mjx_model
        data = self._physics_step(model, state.pipeline_state, lambda d, i: action)
        obs = self._obs(model, data)
        metrics = self._metrics(data, state.info["goal"], invalid)
        return state.replace(
            pipeline_state=data, obs=obs, reward=-metrics["ball_target_dist"], metrics=metrics
        )

    def goal_arm(self, target: jax.Array) -> jax.Array:
        """Arm joint angles f32 [8] holding the ball at `target` (x, z) f32 [2]: the grasp
        site on the target by closed-form 2-link IK (`reach_angles`), hand closed."""
        root, elbow = reach_angles(target, _LINK2_GRASP)
        fingers = _GOAL_FINGERS
        return jnp.array([root, 0.0, elbow, 0.0, fingers, 0.0, fingers, 0.0])

    def observe(self, state: State) -> dict[str, jax.Array]:
        return self._obs(self.mjx_model, state.pipeline_state)

    def goal_obs(self, state: State) -> dict[str, jax.Array]:
        """The observation of the goal configuration: the ball at the target
        `state.info['goal']`, held in the hand (`goal_arm`), at rest. The goal image is fixed
        for the episode and shows a state the bring task really ends in (the exploration
        policy produces such frames), not a ball floating on its own."""
        model = self.mjx_model
        target = state.info["goal"]
        qpos = self._qpos(self.goal_arm(target), target)
        data = state.pipeline_state.replace(
            qpos=qpos, qvel=jnp.zeros_like(state.pipeline_state.qvel)
        )
        data = positions(model, data)
        obs = self._obs(model, data)
        return {**obs, "proprio": obs["proprio"].at[-5:].set(0.0)}  # touch: not simulated

    # -- helpers -----------------------------------------------------------------------
    def _qpos(self, arm: jax.Array, ball: jax.Array) -> jax.Array:
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        qpos = qpos.at[self._arm_qpos].set(arm)
        return qpos.at[self._ball_qpos[:2]].set(ball)

    def _clearance(self, d: mjx.Data) -> jax.Array:
        """Smallest gap f32 [] between the arm and the ball, and the arm's low links and the
        floor, in data `d` after kinematics (capsule/sphere geometry)."""
        model = self.mjx_model
        ball = d.xpos[self._ball_body]

        def segments(ids):
            """Capsule (sphere: zero-length) axes of geoms `ids` (static): ends [G, 3] x 2."""
            capsule = np.asarray(model.geom_type)[ids] == int(mujoco.mjtGeom.mjGEOM_CAPSULE)
            half = jnp.where(capsule, model.geom_size[ids, 1], 0.0)[:, None]
            axis = d.geom_xmat[ids][:, :, 2]
            pos = d.geom_xpos[ids]
            return pos - half * axis, pos + half * axis, model.geom_size[ids, 0]

        a, b, r = segments(self._arm_geoms)
        ab = b - a
        t = jnp.clip(jnp.sum((ball - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-9), 0, 1)
        ball_gap = jnp.linalg.norm(ball - (a + t[:, None] * ab), axis=-1) - r - BALL_RADIUS
        a, b, r = segments(self._low_geoms)
        floor_gap = jnp.minimum(a[:, 2], b[:, 2]) - r
        gaps = jnp.concatenate([ball_gap, floor_gap])
        return jnp.min(gaps)

    def hand_pose(self, data: mjx.Data) -> jax.Array:
        """f32 [3] (hand x, hand z, hand angle): the angle of the hand's axis from vertical,
        positive toward -x (the arm joints' sense: rotation about -y)."""
        pos = data.xpos[self._hand_body]
        axis = data.xmat[self._hand_body][:, 2]
        return jnp.array([pos[0], pos[2], jnp.arctan2(-axis[0], axis[2])])

    def ball_pos(self, data: mjx.Data) -> jax.Array:
        """f32 [2] ball (x, z)."""
        return data.qpos[self._ball_qpos[:2]]

    def _obs(self, model: mjx.Model, data: mjx.Data) -> dict[str, jax.Array]:
        cfg = self.config
        angles = data.qpos[self._arm_qpos]
        touch = jnp.log1p(data.sensordata)  # 5 touch sensors, as dm_control
        proprio = jnp.concatenate(
            [jnp.cos(angles), jnp.sin(angles), data.qvel[self._arm_dof], touch]
        )
        image = render.render(
            model,
            data,
            self._camera,
            cfg.image_size,
            cfg.image_size,
            light_dir=(-0.3, 0.8, -0.6),  # from behind the camera and above
            ambient=0.4,
        )
        return {"image": image, "pose": self.hand_pose(data), "proprio": proprio}

    def _metrics(self, data: mjx.Data, target: jax.Array, invalid: jax.Array):
        ball = self.ball_pos(data)
        dist = jnp.linalg.norm(ball - target)
        pinch = data.site_xpos[self._pinch][jnp.array([0, 2])]
        return {
            "ball_target_dist": dist,
            "hand_ball_dist": jnp.linalg.norm(pinch - ball),
            "success": (dist < self.config.goal_tolerance).astype(jnp.float32),
            "invalid_action": jnp.asarray(invalid, jnp.float32),
        }

    def exploration_policy(self) -> ScriptedPolicy:
        from wmplan.envs.manipulator_policy import ManipulatorExploration  # imports this module

        return ManipulatorExploration(self)


def reach_angles(point: jax.Array, link2: float = _LINK2_PINCH) -> jax.Array:
    """Root and elbow angles f32 [2] that put the pinch site (or, with `link2` =
    `_LINK2_GRASP`, the grasp site) at `point` (x, z) f32 [2], with shoulder and wrist
    straight: closed-form 2-link inverse kinematics; targets beyond reach are clipped."""
    rel = point - jnp.asarray(_ARM_BASE)
    r = jnp.clip(jnp.linalg.norm(rel), abs(_LINK1 - link2) + 1e-3, _LINK1 + link2 - 1e-3)
    # Angles in the standard x-z sense (counter-clockwise from +x); a joint angle q points a
    # link along (-sin q, cos q), i.e. standard angle q + pi / 2.
    phi = jnp.arctan2(rel[1], rel[0])
    cos_a = (_LINK1**2 + r**2 - link2**2) / (2 * _LINK1 * r)
    alpha = jnp.arccos(jnp.clip(cos_a, -1.0, 1.0))
    cos_b = (_LINK1**2 + link2**2 - r**2) / (2 * _LINK1 * link2)
    bend = jnp.pi - jnp.arccos(jnp.clip(cos_b, -1.0, 1.0))
    root = wrap_angle(phi + alpha - jnp.pi / 2)
    return jnp.array([root, -bend])
