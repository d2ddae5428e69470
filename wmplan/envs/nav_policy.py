"""The scripted exploration policy of the `nav` task: `NavExploration` (data collection:
per episode either smooth random motion, an Ornstein-Uhlenbeck process on the action, or
goal-directed motion toward random free waypoints).

The task itself (`NavEnv`, `NavConfig`, the layouts) is in wmplan/envs/nav.py, whose
`NavEnv.exploration_policy()` returns this policy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from wmplan.envs.base import ScriptedPolicy
from wmplan.envs.nav import NavEnv


class NavExploration(ScriptedPolicy):
    """Scripted exploration for `nav` data collection.

    Per episode one of two behaviours (probability `p_waypoint` for the second):
    * smooth random motion: an Ornstein-Uhlenbeck process on the action with a forward bias,
      so the data covers turning on the spot, arcs, strafing and reversing;
    * goal-directed motion toward random free waypoints (turn toward it, drive when roughly
      facing it, plus noise), with a new waypoint on arrival or when stuck, so the data covers
      the purposeful trajectories a planner asks the world model about.
    """

    def __init__(self, env: NavEnv, p_waypoint: float = 0.5, noise: float = 0.15):
        self.env = env
        self.p_waypoint = p_waypoint
        self.noise = noise

    def _waypoint(self, key, state):
        return self.env.free_positions(key, state.info["scene"], 1, 0.35)[0]

    def init(self, key, state):
        k_mode, k_wp = jax.random.split(key)
        return {
            "waypoint_mode": jax.random.bernoulli(k_mode, self.p_waypoint),
            "ou": jnp.zeros(3),
            "waypoint": self._waypoint(k_wp, state),
            "last_pose": state.obs["pose"],
        }

    def act(self, key, state, ps):
        env = self.env
        high = jnp.asarray(env.action_high)
        k_ou, k_wp, k_n = jax.random.split(key, 3)
        # Smooth random: OU with mean (0.4 * max forward, 0, 0).
        mu = jnp.array([0.4, 0.0, 0.0]) * high
        ou = ps["ou"] + 0.3 * (mu - ps["ou"]) + 0.35 * high * jax.random.normal(k_ou, (3,))
        ou = jnp.clip(ou, -high, high)
        # Waypoint following in the robot frame.
        pose = state.obs["pose"]
        stuck = jnp.linalg.norm(pose[:2] - ps["last_pose"][:2]) < 0.02
        delta = ps["waypoint"] - pose[:2]
        arrived = jnp.linalg.norm(delta) < 0.3
        waypoint = jnp.where(arrived | stuck, self._waypoint(k_wp, state), ps["waypoint"])
        delta = waypoint - pose[:2]
        c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
        local = jnp.array([c * delta[0] + s * delta[1], -s * delta[0] + c * delta[1]])
        heading = jnp.arctan2(local[1], local[0])
        fwd = jnp.clip(local[0], 0.0, high[0]) * jnp.clip(jnp.cos(heading), 0.0, 1.0)
        goal_act = jnp.array([fwd, 0.3 * jnp.clip(local[1], -high[1], high[1]), heading])
        goal_act = goal_act + self.noise * high * jax.random.normal(k_n, (3,))
        action = jnp.where(ps["waypoint_mode"], goal_act, ou)
        action = jnp.clip(action, -high, high)
        new = {**ps, "ou": ou, "waypoint": waypoint, "last_pose": pose}
        return action, new
