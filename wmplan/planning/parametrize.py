"""Plan parametrisations: what CEM searches over and how a decision becomes actions.

Actions follow the nav task's convention (`wmplan.envs.nav`): a step is the waypoint delta
(dx, dy, dyaw) in the robot's own frame for the next 0.25 s; the env moves the robot by
(dx, dy) rotated by its heading at the start of the step, then turns it by dyaw
(`integrate_actions` is the same kinematics, without walls). Per-step bounds are the env's
``max_step`` = (0.3 m, 0.15 m, 0.6 rad).

* `StraightLine` (CompACT Sec. H, NWM): the trajectory is a straight line and only its
  endpoint is searched. Decision (u_x, u_y, phi): u is the total translation (metres, in the
  robot's frame when the plan starts), spread evenly over the H steps, and phi the total yaw
  change (radians), applied at the last step only. Because the heading does not change
  before the last step and the last step translates before it turns, the plan ends exactly
  at pose (u_x, u_y, phi) of the start frame.
* `FreeSequence`: the whole action sequence [H, A], kept inside the bounds by clipping
  (decision in action units) or by a tanh squash (decision unbounded).

NWM's yaw quirk (facebookresearch/nwm ``planning_eval.py``, also in CompACT's copy): NWM
samples phi in units of pi and puts ``phi * pi`` into the last action, but refits the CEM
mean to the elites' *last actions*, whose yaw is already ``phi * pi``; the next sampling round
and the executed final plan multiply by pi again, so the yaw that is executed is
``pi^2 * mean(phi)``: the angle is scaled twice. wmplan takes phi in radians and scales it
never (``nwm_yaw_quirk=False``, the default). ``StraightLine(nwm_yaw_quirk=True)``
reproduces NWM: `to_actions` uses ``phi * pi``, the bounds of phi are divided by pi, and
`refit` (pass it as ``refit_fn`` to `cem.plan`/`cem.tell`) maps elites to the radians NWM refits
to. NWM's other yaw term, the heading of the translation (``atan2(dy, dx)``) added at the first
step, is not reproduced: NWM's translations are given in the start frame, wmplan's in the
robot's current frame, where turning first would bend the straight line.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np

from wmplan.planning import cem

NAV_MAX_STEP: tuple[float, float, float] = (0.3, 0.15, 0.6)  # wmplan.envs.nav.NavConfig


@runtime_checkable
class Parametrization(Protocol):
    """What the planner needs from a parametrisation (S = `shape`, the decision shape)."""

    horizon: int  # H, static

    @property
    def shape(self) -> tuple[int, ...]:
        """Decision shape S."""

    @property
    def dim(self) -> int:
        """Number of decision entries, prod(S)."""

    @property
    def action_dim(self) -> int:
        """A, the size of one action."""

    def to_actions(self, decision: jax.Array) -> jax.Array:
        """Decisions f32 [..., *S] -> action sequences f32 [..., H, A]."""

    def bounds(self) -> tuple[jax.Array, jax.Array]:
        """(lower, upper) f32 [*S] of the decision (+-inf: unbounded)."""

    def default_mean(self) -> jax.Array:
        """Initial CEM mean f32 [*S]."""

    def default_std(self) -> jax.Array:
        """Initial CEM std f32 [*S]."""

    def refit(self, decisions: jax.Array) -> jax.Array:
        """Elites f32 [..., *S] -> the values the CEM distribution is refit to."""

    def shift(self, decision: jax.Array, steps: int) -> jax.Array:
        """The warm-start decision f32 [*S] after executing `steps` actions of `decision`."""


def _check_horizon(horizon: object) -> None:
    if isinstance(horizon, bool) or not isinstance(horizon, numbers.Integral) or horizon < 1:
        raise ValueError(f"horizon must be a static int >= 1; got {horizon!r}")


def _check_decision(decision: jax.Array, shape: tuple[int, ...]) -> jax.Array:
    decision = jnp.asarray(decision, jnp.float32)
    if decision.ndim < len(shape) or decision.shape[decision.ndim - len(shape) :] != shape:
        raise ValueError(
            f"decision must have shape [..., {', '.join(map(str, shape))}]; got "
            f"{list(decision.shape)}"
        )
    return decision


def _cem_params(p: Parametrization, overrides: dict) -> cem.CEMParams:
    lower, upper = p.bounds()
    kwargs = {"lower": lower, "upper": upper, **overrides}
    return cem.make_params(p.default_mean(), p.default_std(), **kwargs)


@dataclasses.dataclass(frozen=True)
class StraightLine:
    """NWM's straight-line plan: decision (u_x, u_y, phi) -> H actions (see module docstring).

    Attributes:
      horizon: H steps (paper: 8, i.e. 2 s at 4 Hz).
      max_step: per-step bounds (|dx|, |dy|, |dyaw|); the decision is bounded by
        (H |dx|, H |dy|, |dyaw|) since the translation is spread over H steps and the
        rotation is one step.
      nwm_yaw_quirk: False: phi in radians. True: reproduce NWM's double pi scaling.
      std_fraction: default std as a fraction of each bound.
    """

    horizon: int = 8
    max_step: tuple[float, float, float] = NAV_MAX_STEP
    nwm_yaw_quirk: bool = False
    std_fraction: float = 0.5

    def __post_init__(self):
        _check_horizon(self.horizon)
        if len(self.max_step) != 3 or not all(float(m) > 0 for m in self.max_step):
            raise ValueError(f"max_step must be three positive numbers; got {self.max_step!r}")
        object.__setattr__(self, "max_step", tuple(float(m) for m in self.max_step))
        if not float(self.std_fraction) > 0:
            raise ValueError(f"std_fraction must be > 0; got {self.std_fraction!r}")

    @property
    def shape(self) -> tuple[int]:
        """Decision shape S = (3,): (u_x, u_y, phi)."""
        return (3,)

    @property
    def dim(self) -> int:
        """Three decision entries."""
        return 3

    @property
    def action_dim(self) -> int:
        """A = 3: (dx, dy, dyaw)."""
        return 3

    @property
    def _yaw_scale(self) -> float:
        return math.pi if self.nwm_yaw_quirk else 1.0

    def to_actions(self, decision: jax.Array) -> jax.Array:
        """(u_x, u_y, phi) f32 [..., 3] -> actions f32 [..., H, 3].

        Every step is (u_x / H, u_y / H, 0) except the last, (u_x / H, u_y / H, phi)
        (phi * pi with the quirk). No clipping: CEM keeps decisions inside `bounds`.
        """
        decision = _check_decision(decision, self.shape)
        h = self.horizon
        step = jnp.broadcast_to(decision[..., None, :2] / h, (*decision.shape[:-1], h, 2))
        last = (jnp.arange(h) == h - 1).astype(jnp.float32)  # f32 [H]: rotate at the end
        yaw = decision[..., None, 2:3] * self._yaw_scale * last[:, None]  # [..., H, 1]
        return jnp.concatenate([step, yaw], axis=-1)

    def final_pose(self, decision: jax.Array) -> jax.Array:
        """Pose f32 [..., 3] reached in the start frame (= decision, yaw scaled if quirk)."""
        decision = _check_decision(decision, self.shape)
        return decision * jnp.array([1.0, 1.0, self._yaw_scale], jnp.float32)

    def bounds(self) -> tuple[jax.Array, jax.Array]:
        """(lower, upper) f32 [3] = -+(H max_dx, H max_dy, max_dyaw [/ pi with the quirk])."""
        mx, my, myaw = self.max_step
        upper = jnp.array([self.horizon * mx, self.horizon * my, myaw / self._yaw_scale])
        return -upper, upper

    def default_mean(self) -> jax.Array:
        """Zeros f32 [3]: stand still."""
        return jnp.zeros((3,), jnp.float32)

    def default_std(self) -> jax.Array:
        """std_fraction * upper bound, f32 [3]."""
        return self.std_fraction * self.bounds()[1]

    def refit(self, decisions: jax.Array) -> jax.Array:
        """Identity, or with the quirk NWM's refit target (u_x, u_y, phi * pi)."""
        decisions = _check_decision(decisions, self.shape)
        if not self.nwm_yaw_quirk:
            return decisions
        return decisions * jnp.array([1.0, 1.0, math.pi], jnp.float32)

    def shift(self, decision: jax.Array, steps: int = 1) -> jax.Array:
        """Same endpoint after `steps` executed actions: (u (H - k) / H, phi) for k < H.

        The executed steps moved the robot k/H of the way without turning, so the remaining
        translation, in the unchanged frame, is u (H - k) / H; from k >= H the plan is done
        and the default (zero) decision is returned.
        """
        decision = _check_decision(decision, self.shape)
        if isinstance(steps, bool) or not isinstance(steps, numbers.Integral) or steps < 0:
            raise ValueError(f"steps must be a static int >= 0; got {steps!r}")
        if steps >= self.horizon:
            return jnp.zeros_like(decision)
        scale = (self.horizon - steps) / self.horizon
        return decision * jnp.array([scale, scale, 1.0], jnp.float32)

    def cem_params(self, **overrides) -> cem.CEMParams:
        """`cem.make_params` with this parametrisation's mean, std and bounds."""
        return _cem_params(self, overrides)


@dataclasses.dataclass(frozen=True)
class FreeSequence:
    """A free action sequence: decision f32 [H, A].

    Attributes:
      horizon: H steps.
      low, high: per-step bounds f32 [A] (default: the nav task's max_step).
      squash: "clip": the decision is in action units and bounded by [low, high] (CEM clips
        its samples; `to_actions` clips too). "tanh": the decision is unbounded and
        ``to_actions = centre + half_range * tanh(decision)``, so every decision is feasible
        and the Gaussian stays smooth near the bounds.
      std_fraction: default std, as a fraction of the half range ("clip", action units) or
        times 2 ("tanh", pre-squash units; 1.0 by default).
    """

    horizon: int = 8
    low: tuple[float, ...] = tuple(-m for m in NAV_MAX_STEP)
    high: tuple[float, ...] = NAV_MAX_STEP
    squash: str = "clip"
    std_fraction: float = 0.5

    def __post_init__(self):
        _check_horizon(self.horizon)
        low, high = tuple(map(float, self.low)), tuple(map(float, self.high))
        if not low or len(low) != len(high):
            raise ValueError(
                f"low and high must be non-empty and of equal length; got "
                f"{self.low!r} and {self.high!r}"
            )
        if not all(lo < hi for lo, hi in zip(low, high, strict=True)):
            raise ValueError(f"low must be < high entrywise; got {low} and {high}")
        if self.squash == "tanh" and not np.all(np.isfinite([low, high])):
            raise ValueError("low and high must be finite with squash='tanh'")
        if self.squash not in ("clip", "tanh"):
            raise ValueError(f"squash must be 'clip' or 'tanh'; got {self.squash!r}")
        if not float(self.std_fraction) > 0:
            raise ValueError(f"std_fraction must be > 0; got {self.std_fraction!r}")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)

    @property
    def shape(self) -> tuple[int, int]:
        """Decision shape S = (H, A)."""
        return (self.horizon, len(self.low))

    @property
    def dim(self) -> int:
        """H * A."""
        return self.horizon * len(self.low)

    @property
    def action_dim(self) -> int:
        """A."""
        return len(self.low)

    def _low_high(self) -> tuple[jax.Array, jax.Array]:
        return jnp.asarray(self.low, jnp.float32), jnp.asarray(self.high, jnp.float32)

    def to_actions(self, decision: jax.Array) -> jax.Array:
        """Decision f32 [..., H, A] -> actions f32 [..., H, A] inside [low, high]."""
        decision = _check_decision(decision, self.shape)
        low, high = self._low_high()
        if self.squash == "clip":
            return jnp.clip(decision, low, high)
        return (high + low) / 2 + (high - low) / 2 * jnp.tanh(decision)

    def bounds(self) -> tuple[jax.Array, jax.Array]:
        """(low, high) broadcast to [H, A] ("clip"), or -+inf ("tanh")."""
        if self.squash == "tanh":
            inf = jnp.full(self.shape, jnp.inf, jnp.float32)
            return -inf, inf
        low, high = self._low_high()
        return jnp.broadcast_to(low, self.shape), jnp.broadcast_to(high, self.shape)

    def default_mean(self) -> jax.Array:
        """The centre of the bounds ("clip") or zeros ("tanh", which maps to the centre)."""
        if self.squash == "tanh":
            return jnp.zeros(self.shape, jnp.float32)
        low, high = self._low_high()
        return jnp.broadcast_to((low + high) / 2, self.shape)

    def default_std(self) -> jax.Array:
        """std_fraction * half range ("clip") or 2 * std_fraction ("tanh"), f32 [H, A]."""
        if self.squash == "tanh":
            return jnp.full(self.shape, 2.0 * self.std_fraction, jnp.float32)
        low, high = self._low_high()
        return jnp.broadcast_to(self.std_fraction * (high - low) / 2, self.shape)

    def refit(self, decisions: jax.Array) -> jax.Array:
        """Identity."""
        return _check_decision(decisions, self.shape)

    def shift(self, decision: jax.Array, steps: int = 1) -> jax.Array:
        """Drop the first `steps` rows, append `default_mean` rows: f32 [H, A]."""
        decision = _check_decision(decision, self.shape)
        if isinstance(steps, bool) or not isinstance(steps, numbers.Integral) or steps < 0:
            raise ValueError(f"steps must be a static int >= 0; got {steps!r}")
        steps = min(int(steps), self.horizon)
        tail = self.default_mean()[self.horizon - steps :]
        return jnp.concatenate([decision[steps:], tail], axis=0)

    def cem_params(self, **overrides) -> cem.CEMParams:
        """`cem.make_params` with this parametrisation's mean, std and bounds."""
        return _cem_params(self, overrides)


# Sorted registry (STYLE 8).
PARAMETRIZATIONS: dict[str, type] = {"free": FreeSequence, "straight_line": StraightLine}


def integrate_actions(actions: jax.Array, start: jax.Array | None = None) -> jax.Array:
    """Poses after each step of ego-frame waypoint deltas (the nav env's kinematics).

    ``x += cos(yaw) dx - sin(yaw) dy; y += sin(yaw) dx + cos(yaw) dy; yaw += dyaw``, with the
    heading at the start of the step (as `NavEnv.step` sets its waypoint), ignoring walls.

    Args:
      actions: f32 [..., H, 3] (dx, dy, dyaw).
      start: f32 [3] or [..., 3] start pose (x, y, yaw); default the origin.

    Returns:
      f32 [..., H, 3] poses after steps 1..H (yaw unwrapped).
    """
    actions = jnp.asarray(actions, jnp.float32)
    if actions.ndim < 2 or actions.shape[-1] != 3:
        raise ValueError(f"actions must have shape [..., H, 3]; got {list(actions.shape)}")
    lead = actions.shape[:-2]
    pose = jnp.zeros((*lead, 3), jnp.float32) if start is None else jnp.asarray(start)
    if pose.ndim < 1 or pose.shape[-1] != 3:
        raise ValueError(f"start must have shape [3] or [..., 3]; got {list(pose.shape)}")
    pose = jnp.broadcast_to(pose.astype(jnp.float32), (*lead, 3))

    def step(pose: jax.Array, a: jax.Array):  # pose f32 [..., 3], a f32 [..., 3]
        c, s = jnp.cos(pose[..., 2]), jnp.sin(pose[..., 2])
        nxt = jnp.stack(
            [
                pose[..., 0] + c * a[..., 0] - s * a[..., 1],
                pose[..., 1] + s * a[..., 0] + c * a[..., 1],
                pose[..., 2] + a[..., 2],
            ],
            axis=-1,
        )
        return nxt, nxt

    _, poses = jax.lax.scan(step, pose, jnp.moveaxis(actions, -2, 0))  # [H, ..., 3]
    return jnp.moveaxis(poses, 0, -2)
