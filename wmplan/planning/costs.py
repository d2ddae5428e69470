"""Planning costs: goal distances of predicted frames and energy terms (CompACT Sec. H, Eq. 3).

* `latent_cost`: distance between the final predicted frame's tokens and the goal tokens in
  FSQ code space, ``d = (1/N) sum_n ||FSQ^-1(z_n) - FSQ^-1(g_n)||_1`` (Eq. 3; L2 option). It
  needs no decoding, which is what makes CompACT's planning fast.
* `pixel_cost`: MSE or 1 - SSIM between decoded predictions and the goal image.
* `lpips_cost`: LPIPS through a user-supplied callable (no weights are shipped or fetched).
* `energy`: a weighted sum of named cost terms, e.g. a goal distance plus
  `action_feasibility` (bound violations) plus `collision_penalty` (a clearance hook).
* `pose_distance`: distance of a pose (x, y, yaw) to a goal pose (oracle / test costs).
* `mean_over_rollouts`: the M-rollout average of Algorithm 1 (l. 19).

All functions are pure jnp (jittable, vmappable) and keep arbitrary leading axes.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp

from wmplan.eval import metrics as eval_metrics
from wmplan.tokenizers.fsq import FSQ


def _as_unit(images: jax.Array) -> jax.Array:
    """u8 images -> f32 in [0, 1]; float images are taken as already in [0, 1]."""
    if images.dtype == jnp.uint8:
        return images.astype(jnp.float32) / 255.0
    return images.astype(jnp.float32)


def _wrap_angle(a: jax.Array) -> jax.Array:
    """Wrap angles to [-pi, pi)."""
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


# -- rollouts --------------------------------------------------------------------------------
def mean_over_rollouts(costs: jax.Array, rollouts: int) -> jax.Array:
    """Average costs over the M stochastic rollouts of each candidate (Alg. 1, l. 19).

    Args:
      costs: f32 [N, M], or f32 [N * M] candidate-major (entry n * M + m is rollout m of
        candidate n, as `cem.repeat_rollouts` lays them out).
      rollouts: M, static int >= 1.

    Returns:
      f32 [N]. A non-finite rollout cost makes the candidate's mean non-finite, which the
      planner then treats as +inf.
    """
    if isinstance(rollouts, bool) or not isinstance(rollouts, int) or rollouts < 1:
        raise ValueError(f"rollouts must be a static int >= 1; got {rollouts!r}")
    costs = jnp.asarray(costs)
    if costs.ndim == 2 and costs.shape[1] == rollouts:
        return jnp.mean(costs.astype(jnp.float32), axis=1)
    if costs.ndim == 1 and costs.shape[0] % rollouts == 0:
        return jnp.mean(costs.astype(jnp.float32).reshape(-1, rollouts), axis=1)
    raise ValueError(
        f"costs must have shape [N * M] or [N, M] with M = rollouts = {rollouts}; got "
        f"{list(costs.shape)}"
    )


# -- goal distances --------------------------------------------------------------------------
def latent_cost(
    fsq: FSQ,
    predicted_tokens: jax.Array,
    goal_tokens: jax.Array,
    *,
    final_only: bool = True,
    ord: int = 1,
) -> jax.Array:
    """Latent goal distance on FSQ codes (CompACT Eq. 3).

    Args:
      fsq: the tokenizer's `FSQ` (its levels map indices to codes).
      predicted_tokens: int [..., H, N] predicted token indices of H frames.
      goal_tokens: int [N] goal token indices (or [..., N], broadcast against the leading
        axes of the predictions).
      final_only: True (paper): distance of the last frame only; False: mean over the H
        frames of each frame's distance.
      ord: 1 (Eq. 3, L1 over the code channels) or 2 (Euclidean); the per-token distances
        are averaged over the N tokens (`FSQ.distance`).

    Returns:
      f32 [...].
    """
    if not isinstance(fsq, FSQ):
        raise ValueError(f"fsq must be a wmplan.tokenizers.fsq.FSQ; got {type(fsq)}")
    predicted_tokens = jnp.asarray(predicted_tokens)
    goal_tokens = jnp.asarray(goal_tokens)
    if predicted_tokens.ndim < 2:
        raise ValueError(
            f"predicted_tokens must have shape [..., H, N]; got {list(predicted_tokens.shape)}"
        )
    if goal_tokens.ndim < 1 or goal_tokens.shape[-1] != predicted_tokens.shape[-1]:
        raise ValueError(
            f"goal_tokens must have shape [N] (or [..., N]) with N = "
            f"{predicted_tokens.shape[-1]} tokens of predicted_tokens; got "
            f"{list(goal_tokens.shape)}"
        )
    if final_only:
        return fsq.distance(predicted_tokens[..., -1, :], goal_tokens, ord=ord)
    per_frame = fsq.distance(predicted_tokens, goal_tokens[..., None, :], ord=ord)  # [..., H]
    return jnp.mean(per_frame, axis=-1)


def _check_images(decoded: jax.Array, goal: jax.Array) -> tuple[jax.Array, jax.Array]:
    decoded, goal = jnp.asarray(decoded), jnp.asarray(goal)
    if decoded.ndim < 3:
        raise ValueError(f"decoded must have shape [..., H, W, C]; got {list(decoded.shape)}")
    if goal.ndim < 3 or goal.shape[-3:] != decoded.shape[-3:]:
        raise ValueError(
            f"goal must have shape [H, W, C] = {list(decoded.shape[-3:])} of decoded (or "
            f"[..., H, W, C]); got {list(goal.shape)}"
        )
    return decoded, goal


def pixel_cost(decoded: jax.Array, goal: jax.Array, *, metric: str = "mse") -> jax.Array:
    """Pixel distance of decoded predictions to the goal image.

    Args:
      decoded: images [..., H, W, C], u8 or f32 in [0, 1].
      goal: image [H, W, C] (or [..., H, W, C], broadcast), u8 or f32 in [0, 1].
      metric: "mse" (mean squared error in [0, 1] units) or "ssim" (1 - SSIM, so that lower
        is better; `wmplan.eval.metrics.ssim`).

    Returns:
      f32 [...].
    """
    decoded, goal = _check_images(decoded, goal)
    if metric == "mse":
        diff = _as_unit(decoded) - _as_unit(goal)
        return jnp.mean(jnp.square(diff), axis=(-3, -2, -1))
    if metric == "ssim":
        shape = jnp.broadcast_shapes(decoded.shape, goal.shape)
        return 1.0 - eval_metrics.ssim(
            jnp.broadcast_to(decoded, shape), jnp.broadcast_to(goal, shape)
        )
    raise ValueError(f"metric must be 'mse' or 'ssim'; got {metric!r}")


LpipsFn = Callable[[jax.Array, jax.Array], jax.Array]


def lpips_cost(decoded: jax.Array, goal: jax.Array, lpips_fn: LpipsFn | None = None) -> jax.Array:
    """LPIPS distance (NWM's and CompACT's pixel-space cost) through a supplied network.

    wmplan ships no LPIPS weights and cannot download any: pass a callable that closes over
    weights loaded from a local file.

    Args:
      decoded: images [..., H, W, C], u8 or f32 in [0, 1].
      goal: image [H, W, C] (or [..., H, W, C], broadcast).
      lpips_fn: ``(a, b) -> f32 [B]`` on f32 images [B, H, W, C] scaled to [-1, 1] (the
        LPIPS convention).

    Returns:
      f32 [...].
    """
    if lpips_fn is None:
        raise ValueError(
            "lpips_fn must be a callable (a, b) -> f32 [B] on images in [-1, 1]; LPIPS needs "
            "pretrained weights, which wmplan does not ship or download: load them from a "
            "local file and pass the network as lpips_fn, or use pixel_cost / latent_cost"
        )
    decoded, goal = _check_images(decoded, goal)
    shape = jnp.broadcast_shapes(decoded.shape, goal.shape)
    a = jnp.broadcast_to(_as_unit(decoded) * 2.0 - 1.0, shape)
    b = jnp.broadcast_to(_as_unit(goal) * 2.0 - 1.0, shape)
    flat = jnp.asarray(lpips_fn(a.reshape((-1, *shape[-3:])), b.reshape((-1, *shape[-3:]))))
    return flat.astype(jnp.float32).reshape(shape[:-3])


def pose_distance(pose: jax.Array, goal: jax.Array, *, yaw_weight: float = 0.0) -> jax.Array:
    """``||xy - goal_xy||_2 + yaw_weight * |wrap(yaw - goal_yaw)|``.

    Args:
      pose: f32 [..., 3] (x, y, yaw).
      goal: f32 [3] (or [..., 3], broadcast).
      yaw_weight: metres per radian of heading error (0: position only).

    Returns:
      f32 [...].
    """
    pose, goal = jnp.asarray(pose, jnp.float32), jnp.asarray(goal, jnp.float32)
    if pose.ndim < 1 or pose.shape[-1] != 3:
        raise ValueError(f"pose must have shape [..., 3] (x, y, yaw); got {list(pose.shape)}")
    if goal.ndim < 1 or goal.shape[-1] != 3:
        raise ValueError(f"goal must have shape [3] (x, y, yaw); got {list(goal.shape)}")
    dist = jnp.linalg.norm(pose[..., :2] - goal[..., :2], axis=-1)
    return dist + yaw_weight * jnp.abs(_wrap_angle(pose[..., 2] - goal[..., 2]))


# -- energy terms ----------------------------------------------------------------------------
def energy(terms: Mapping[str, jax.Array], weights: Mapping[str, float | jax.Array]) -> jax.Array:
    """Weighted sum of named cost terms: ``sum_name weights[name] * terms[name]``.

    Args:
      terms: name -> f32 [...] (shapes broadcast), e.g. ``{"goal": latent_cost(...),
        "feasibility": action_feasibility(...), "collision": collision_penalty(...)}``.
      weights: name -> weight (Python float or traced f32 scalar, so sweeps do not
        recompile); exactly the keys of `terms`.

    Returns:
      f32 [...] (the broadcast shape of the terms).
    """
    if not terms:
        raise ValueError("terms must hold at least one cost term")
    if set(terms) != set(weights):
        raise ValueError(
            f"weights must have exactly the keys of terms; terms {sorted(terms)}, weights "
            f"{sorted(weights)}"
        )
    names = sorted(terms)
    total = jnp.asarray(weights[names[0]], jnp.float32) * jnp.asarray(terms[names[0]])
    for name in names[1:]:
        total = total + jnp.asarray(weights[name], jnp.float32) * jnp.asarray(terms[name])
    return total.astype(jnp.float32)


def action_feasibility(actions: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    """Squared bound violation ``sum_{t, a} (relu(a - high) + relu(low - a))^2``.

    Args:
      actions: f32 [..., H, A].
      low, high: f32 [A] (or broadcastable) per-step bounds, e.g. the env's action_low/high.

    Returns:
      f32 [...]; 0 for feasible plans.
    """
    actions = jnp.asarray(actions, jnp.float32)
    if actions.ndim < 2:
        raise ValueError(f"actions must have shape [..., H, A]; got {list(actions.shape)}")
    excess = jax.nn.relu(actions - high) + jax.nn.relu(low - actions)
    return jnp.sum(jnp.square(excess), axis=(-2, -1))


ClearanceFn = Callable[[jax.Array], jax.Array]


def collision_penalty(
    positions: jax.Array, clearance_fn: ClearanceFn, *, margin: float = 0.0
) -> jax.Array:
    """Collision hook: ``sum_t relu(margin - clearance(p_t))^2`` along a path.

    Args:
      positions: f32 [..., T, 2] (or [..., T, 3] poses; yaw is ignored), e.g. from
        `parametrize.integrate_actions` offset by the current pose.
      clearance_fn: points f32 [P, 2] -> signed distance f32 [P] to the nearest obstacle
        (negative inside), e.g. the min over geoms of `wmplan.envs.nav.box_clearance`.
      margin: clearance below which the penalty starts (e.g. the robot radius).

    Returns:
      f32 [...]; 0 for paths that keep `margin` clear of everything.
    """
    positions = jnp.asarray(positions, jnp.float32)
    if positions.ndim < 2 or positions.shape[-1] not in (2, 3):
        raise ValueError(
            f"positions must have shape [..., T, 2] or [..., T, 3]; got {list(positions.shape)}"
        )
    lead = positions.shape[:-1]
    clearance = jnp.asarray(clearance_fn(positions[..., :2].reshape(-1, 2)), jnp.float32)
    if clearance.shape != (positions[..., 0].size,):
        raise ValueError(
            f"clearance_fn must map points [P, 2] to f32 [P]; got {list(clearance.shape)} "
            f"for P = {positions[..., 0].size}"
        )
    violation = jax.nn.relu(margin - clearance.reshape(lead))
    return jnp.sum(jnp.square(violation), axis=-1)
