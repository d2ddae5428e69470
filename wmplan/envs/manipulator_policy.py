"""The scripted exploration policy of the `manipulator` task: `ManipulatorExploration` (data
collection: per episode either smooth random control, an Ornstein-Uhlenbeck process on the
ctrls, or reach-grasp-bring by a proportional controller on closed-form reach angles).

The task itself (`ManipulatorEnv`, `ManipulatorConfig`, the model, `reach_angles`) is in
wmplan/envs/manipulator.py, whose `ManipulatorEnv.exploration_policy()` returns this policy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from wmplan.envs.base import ScriptedPolicy, wrap_angle
from wmplan.envs.manipulator import ManipulatorEnv, reach_angles


class ManipulatorExploration(ScriptedPolicy):
    """Scripted exploration for `manipulator` data collection.

    Per episode one of two behaviours (the second with probability `p_reach`):
    * smooth random control: an Ornstein-Uhlenbeck process on the 5 ctrls, which sweeps the
      arm through its workspace and knocks the ball about;
    * reach-grasp-bring: a proportional controller (gains from the motor gears and joint
      damping, see `__init__`) drives root and elbow to the closed-form 2-link reach angles
      (`reach_angles`) for a point above the ball, then onto it, closes the hand when the
      pinch site is within 3 cm, and then carries the ball toward the target; shoulder and
      wrist are held near straight. OU noise is added throughout. This is the behaviour a
      bring-ball planner asks the world model about (arm moving with the ball in hand), which
      random control alone almost never produces; it needs no Jacobian.
    """

    def __init__(self, env: ManipulatorEnv, p_reach: float = 0.5, noise: float = 0.3):
        self.env = env
        self.p_reach = p_reach
        self.noise = noise
        # The arm joints are damping-dominated: under ctrl u a joint turns at about
        # gear * u / damping rad/s. Half the deadbeat gain for one control period closes
        # half the angle error per step, without the overshoot a PD on this slow loop has.
        m = env.mj_model
        gear = m.actuator_gear[:4, 0]
        damping = m.dof_damping[env._arm_dof[:4]]
        self._gain = (0.5 * damping / (gear * env.dt)).astype(np.float32)

    def init(self, key, state):
        return {
            "reach_mode": jax.random.bernoulli(key, self.p_reach),  # bool []
            "ou": jnp.zeros(5),  # f32 [5] OU state
            "grasped": jnp.int32(0),  # i32 []: steps the hand has been closed near the ball
        }

    def act(self, key, state, ps):
        env = self.env
        k_ou, _ = jax.random.split(key)
        ou = ps["ou"] - 0.15 * ps["ou"] + 0.4 * jax.random.normal(k_ou, (5,))
        ou = jnp.clip(ou, -1.0, 1.0)

        data = state.pipeline_state
        q = data.qpos[env._arm_qpos[:4]]
        ball = env.ball_pos(data)
        near = state.metrics["hand_ball_dist"] < 0.03
        grasped = jnp.where(near, ps["grasped"] + 1, 0)
        holding = grasped >= 3
        above = ball + jnp.array([0.0, 0.08])
        aim = jnp.where(state.metrics["hand_ball_dist"] < 0.1, ball, above)
        aim = jnp.where(holding, state.info["goal"], aim)
        root, elbow = reach_angles(aim)
        target = jnp.array([root, 0.0, elbow, 0.0])
        err = target - q
        err = err.at[0].set(wrap_angle(err[0]))  # only the root turns freely; the rest hit limits
        ctrl = jnp.clip(jnp.asarray(self._gain) * err, -1.0, 1.0)
        grasp = jnp.where(near, 1.0, -1.0)
        reach = jnp.concatenate([ctrl, grasp[None]]) + self.noise * ou

        action = jnp.where(ps["reach_mode"], reach, ou)
        action = jnp.clip(action, env.action_low, env.action_high)
        return action, {**ps, "ou": ou, "grasped": grasped}
