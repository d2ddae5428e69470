"""The scripted exploration policy of the `push` task: `PushExploration` (data collection:
smooth random motion, or pushes from a chosen face of the block, reached by a route round it)
and its block-frame geometry (face normals / tangents, the corner routes, `_segment_hits_box`).

The task itself (`PushEnv`, `PushConfig`, the block geometry) is in wmplan/envs/push.py, whose
`PushEnv.exploration_policy()` returns this policy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from wmplan.envs.base import ScriptedPolicy
from wmplan.envs.push import BLOCK_HALF, PUSHER_RADIUS, PushEnv

# Exploration: pre-push points lie this far (pusher centre to block face) behind the block.
_STANDOFF = PUSHER_RADIUS + 0.025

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
