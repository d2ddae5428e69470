"""Cross-Entropy Method (CEM) planner, evosax-style and purely functional (CompACT Sec. H,
Algorithm 1; NWM's planning protocol).

One CEM iteration samples N candidates from a diagonal Gaussian N(mean, std^2) over the
decision vector (a plan's parameters, e.g. the straight-line endpoint (u_x, u_y, phi) of
`parametrize.StraightLine` or a whole action sequence [H, A]), scores each by the mean cost
of M stochastic world-model rollouts, keeps the K cheapest (the elites) and refits the
Gaussian to them:

    mean <- (1/K) sum_k e_k,   std <- sqrt((1/K) sum_k (e_k - mean)^2)      (Alg. 1, l. 23-24)

optionally smoothed with the previous distribution (`momentum`), then clipped to
[min_std, max_std]. Paper defaults: N = 80, K = 5, I = 1, M = 3, H = 8.

API (key first; state in, state out):

* `make_params(init_mean, init_std, ...) -> CEMParams`: the optimiser's settings. Sizes that
  fix array shapes (population N, elites K, iterations I, rollouts M) are *static* fields of
  the same pytree (``struct.field(pytree_node=False)``), so one object travels through
  `jit`/`vmap`, and changing a size recompiles while sweeping a traced field (stds, bounds,
  momentum) does not. The decision shape S is the (static) shape of ``init_mean``; the
  horizon H belongs to the parametrisation that maps a decision to actions (`parametrize`).
* `init(key, params) -> CEMState`, `ask(key, state, params) -> (candidates, state)`,
  `tell(candidates, costs, state, params) -> (state, metrics)`.
* `plan(key, params, rollout_fn, cost_fn, state) -> (state, info)`: I iterations of
  ask -> rollout -> cost -> tell under one `lax.scan`.
* `minimize(key, cost_fn, mean, std, *, population, elites, iterations) -> (best, mean, std)`:
  the same update for any cost function of the candidates; jittable and vmappable.
* `warm_start(state, params)`: shift the previous plan by one step for MPC.

Non-finite costs (NaN, +-inf) and candidates with non-finite entries count as +inf: they are
never elites while a finite one exists, and the refit uses only the finite elites. If no
candidate of an iteration is finite, the distribution is kept unchanged and the iteration's
``all_nonfinite`` metric is True; no output is ever NaN (given a finite initial state).

Nothing here is jitted: jit the caller (one jit per entry point, e.g. the agent's ``act``).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from wmplan.planning.costs import mean_over_rollouts

RolloutFn = Callable[[jax.Array, jax.Array], Any]
CostFn = Callable[[Any], jax.Array]
RefitFn = Callable[[jax.Array], jax.Array]

# Static sizes per preset (STYLE: tiny = CPU tests, paper = CompACT Sec. H / NWM).
PRESETS: dict[str, dict[str, int]] = {
    "paper": {"population": 80, "elites": 5, "iterations": 1, "rollouts": 3},
    "small": {"population": 64, "elites": 8, "iterations": 3, "rollouts": 2},
    "tiny": {"population": 16, "elites": 4, "iterations": 2, "rollouts": 1},
}


@struct.dataclass
class CEMParams:
    """CEM settings: traced tunables plus static sizes (build with `make_params`).

    S below is the decision shape, ``init_mean.shape`` (static).
    """

    init_mean: jax.Array  # f32 [*S]  initial mean (also the default of `warm_start`'s tail)
    init_std: jax.Array  # f32 [*S]  initial std (and the std `warm_start` resets to)
    lower: jax.Array  # f32 [*S]  lower bound of the candidates (-inf: unbounded)
    upper: jax.Array  # f32 [*S]  upper bound of the candidates (+inf: unbounded)
    min_std: jax.Array  # f32 [*S]  floor of the refit std (keeps exploring)
    max_std: jax.Array  # f32 [*S]  ceiling of the refit std
    momentum: jax.Array  # f32 []  new = momentum * old + (1 - momentum) * refit; 0 = Alg. 1
    population: int = struct.field(pytree_node=False, default=80)  # N candidates / iteration
    elites: int = struct.field(pytree_node=False, default=5)  # K <= N kept for the refit
    iterations: int = struct.field(pytree_node=False, default=1)  # I iterations of `plan`
    rollouts: int = struct.field(pytree_node=False, default=3)  # M rollouts per candidate

    @property
    def shape(self) -> tuple[int, ...]:
        """The decision shape S."""
        return tuple(self.init_mean.shape)


@struct.dataclass
class CEMState:
    """Search distribution and the best candidate seen so far (no PRNG key: keys are passed
    to `ask`/`plan` explicitly)."""

    mean: jax.Array  # f32 [*S]
    std: jax.Array  # f32 [*S]
    best: jax.Array  # f32 [*S]  cheapest finite candidate so far (init_mean before any)
    best_cost: jax.Array  # f32 []  its cost (+inf before any finite cost)
    iteration: jax.Array  # i32 []  number of `tell` calls since `init`/`warm_start`


# -- validation ------------------------------------------------------------------------------
def _check_int(name: str, value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ValueError(f"{name} must be a static int >= {minimum}; got {value!r}")
    return int(value)


def _check_sizes(population: object, elites: object, iterations: object, rollouts: object):
    population = _check_int("population", population, 1)
    elites = _check_int("elites", elites, 1)
    if elites > population:
        raise ValueError(f"elites must be <= population ({population}); got {elites}")
    _check_int("iterations", iterations, 1)
    _check_int("rollouts", rollouts, 1)


def _as_field(name: str, value: Any, shape: tuple[int, ...], what: str) -> jax.Array:
    """f32 array of `shape` from a scalar or an array of exactly `shape`."""
    x = jnp.asarray(value, jnp.float32)
    if x.ndim != 0 and x.shape != shape:
        raise ValueError(
            f"{name} must be a scalar or have shape {list(shape)} ({what}); got {list(x.shape)}"
        )
    return jnp.broadcast_to(x, shape)


def _check_params(params: CEMParams) -> None:
    if not isinstance(params, CEMParams):
        raise ValueError(f"params must be a CEMParams (see make_params); got {type(params)}")
    _check_sizes(params.population, params.elites, params.iterations, params.rollouts)
    shape = params.shape
    for name in ("init_std", "lower", "upper", "min_std", "max_std"):
        value = getattr(params, name)
        if tuple(jnp.shape(value)) != shape:
            raise ValueError(
                f"params.{name} must have the decision shape {list(shape)} of init_mean; got "
                f"{list(jnp.shape(value))} (build params with make_params)"
            )


def _check_state(state: CEMState, params: CEMParams) -> None:
    if not isinstance(state, CEMState):
        raise ValueError(f"state must be a CEMState (see init); got {type(state)}")
    for name in ("mean", "std", "best"):
        if tuple(jnp.shape(getattr(state, name))) != params.shape:
            raise ValueError(
                f"state.{name} must have the decision shape {list(params.shape)}; got "
                f"{list(jnp.shape(getattr(state, name)))}"
            )


# -- construction ----------------------------------------------------------------------------
def make_params(
    init_mean: jax.Array,
    init_std: jax.Array | float,
    *,
    population: int = 80,
    elites: int = 5,
    iterations: int = 1,
    rollouts: int = 3,
    lower: jax.Array | float | None = None,
    upper: jax.Array | float | None = None,
    min_std: jax.Array | float = 1e-6,
    max_std: jax.Array | float = math.inf,
    momentum: jax.Array | float = 0.0,
) -> CEMParams:
    """Validated `CEMParams` (defaults: the paper's N = 80, K = 5, I = 1, M = 3).

    Args:
      init_mean: f32 [*S] initial mean; its shape S is the decision shape.
      init_std: f32 scalar or [*S] (> 0).
      population, elites, iterations, rollouts: static ints N >= 1, 1 <= K <= N, I >= 1,
        M >= 1 (or ``**PRESETS[name]``).
      lower, upper: scalar or f32 [*S] candidate bounds (None: unbounded); candidates are
        clipped to them.
      min_std, max_std: scalar or f32 [*S] clip of the refit std.
      momentum: f32 scalar in [0, 1): weight of the previous mean/std in the update.

    Returns:
      CEMParams with every traced field broadcast to [*S] (momentum f32 []).

    Raises:
      ValueError naming the argument: bad sizes (e.g. elites > population, population < 1),
      or a std / bound whose shape is neither scalar nor S.
    """
    _check_sizes(population, elites, iterations, rollouts)
    init_mean = jnp.asarray(init_mean, jnp.float32)
    shape = tuple(init_mean.shape)
    what = "one value per decision entry"
    std = _as_field("init_std", init_std, shape, what)
    lo = _as_field("lower", -jnp.inf if lower is None else lower, shape, what)
    hi = _as_field("upper", jnp.inf if upper is None else upper, shape, what)
    momentum = jnp.asarray(momentum, jnp.float32)
    if momentum.ndim != 0:
        raise ValueError(f"momentum must be a scalar; got shape {list(momentum.shape)}")
    return CEMParams(
        init_mean=init_mean,
        init_std=std,
        lower=lo,
        upper=hi,
        min_std=_as_field("min_std", min_std, shape, what),
        max_std=_as_field("max_std", max_std, shape, what),
        momentum=momentum,
        population=int(population),
        elites=int(elites),
        iterations=int(iterations),
        rollouts=int(rollouts),
    )


def init(key: jax.Array, params: CEMParams) -> CEMState:
    """Initial search state: mean = init_mean, std = clip(init_std, min_std, max_std).

    Args:
      key: PRNG key; unused (initialisation is deterministic), kept for the evosax signature.
      params: CEMParams.

    Returns:
      CEMState with best = init_mean, best_cost = +inf, iteration = 0.
    """
    del key
    _check_params(params)
    return CEMState(
        mean=params.init_mean,
        std=jnp.clip(params.init_std, params.min_std, params.max_std),
        best=params.init_mean,
        best_cost=jnp.asarray(jnp.inf, jnp.float32),
        iteration=jnp.zeros((), jnp.int32),
    )


# -- one iteration ---------------------------------------------------------------------------
def ask(key: jax.Array, state: CEMState, params: CEMParams) -> tuple[jax.Array, CEMState]:
    """Sample N candidates ``clip(mean + std * eps, lower, upper)``, eps ~ N(0, I).

    Args:
      key: PRNG key.
      state: CEMState.
      params: CEMParams.

    Returns:
      (candidates f32 [N, *S], state): the state is returned unchanged (evosax signature).
    """
    _check_params(params)
    _check_state(state, params)
    shape = params.shape
    # One flat draw: multi-axis random draws compile markedly slower on CPU.
    eps = jax.random.normal(key, (params.population * math.prod(shape),), jnp.float32)
    candidates = state.mean + state.std * eps.reshape((params.population, *shape))
    return jnp.clip(candidates, params.lower, params.upper), state


def _masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of x f32 [P] over mask bool [P]; +inf when the mask is empty (never NaN)."""
    n = jnp.sum(mask)
    total = jnp.sum(jnp.where(mask, x, 0.0))
    return jnp.where(n > 0, total / jnp.maximum(n, 1), jnp.inf)


def tell(
    candidates: jax.Array,
    costs: jax.Array,
    state: CEMState,
    params: CEMParams,
    *,
    refit_fn: RefitFn | None = None,
) -> tuple[CEMState, dict[str, jax.Array]]:
    """Select the K cheapest candidates and refit the Gaussian to them (Alg. 1, l. 21-24).

    Args:
      candidates: f32 [N, *S] (from `ask`).
      costs: f32 [N] (lower is better; already averaged over the M rollouts). Non-finite costs,
        and candidates with a non-finite entry, count as +inf.
      state: CEMState.
      params: CEMParams.
      refit_fn: optional map of elites f32 [K, *S] -> f32 [K, *S] applied before the refit
        (the best candidate is kept unmapped). Identity by default; see
        `parametrize.StraightLine.refit` for NWM's yaw quirk.

    Returns:
      (state, metrics). metrics (f32 [] unless noted): ``best_cost`` (so far),
      ``iter_best_cost`` and ``iter_best`` f32 [*S] (this iteration's cheapest candidate,
      Alg. 1 l. 26; the old mean if none is finite), ``elite_cost`` and ``mean_cost`` (mean
      finite cost of the elites / of all candidates; +inf if none), ``elite_indices``
      i32 [K] (ascending cost), ``num_nonfinite`` i32 [], ``all_nonfinite`` bool [],
      ``std_mean`` (mean of the new std).
    """
    _check_params(params)
    _check_state(state, params)
    n, k, shape = params.population, params.elites, params.shape
    candidates = jnp.asarray(candidates)
    costs = jnp.asarray(costs)
    if candidates.shape != (n, *shape):
        raise ValueError(
            f"candidates must have shape [population, *S] = {[n, *shape]}; got "
            f"{list(candidates.shape)}"
        )
    if costs.shape != (n,):
        raise ValueError(f"costs must have shape [population] = [{n}]; got {list(costs.shape)}")
    candidates = candidates.astype(jnp.float32)
    costs = costs.astype(jnp.float32)
    axes = tuple(range(1, candidates.ndim))
    finite = jnp.isfinite(costs) & jnp.all(jnp.isfinite(candidates), axis=axes)  # bool [N]
    safe_costs = jnp.where(finite, costs, jnp.inf)  # f32 [N]

    _, elite_idx = jax.lax.top_k(-safe_costs, k)  # i32 [K], cheapest first
    elite_ok = finite[elite_idx]  # bool [K]
    num_ok = jnp.sum(elite_ok)
    all_nonfinite = num_ok == 0
    elites = candidates[elite_idx]  # f32 [K, *S]
    fit = elites if refit_fn is None else jnp.asarray(refit_fn(elites), jnp.float32)
    if fit.shape != elites.shape:
        raise ValueError(
            f"refit_fn must map elites {list(elites.shape)} to the same shape; got "
            f"{list(fit.shape)}"
        )
    ok = elite_ok.reshape((k,) + (1,) * len(shape))
    fit = jnp.where(ok, fit, 0.0)  # zero weight must not turn NaN * 0 into NaN
    weight = ok / jnp.maximum(num_ok, 1)
    new_mean = jnp.sum(weight * fit, axis=0)  # f32 [*S]
    new_var = jnp.sum(weight * jnp.where(ok, jnp.square(fit - new_mean), 0.0), axis=0)
    new_std = jnp.sqrt(new_var)
    m = params.momentum
    mean = m * state.mean + (1.0 - m) * new_mean
    std = m * state.std + (1.0 - m) * new_std
    mean = jnp.where(all_nonfinite, state.mean, mean)
    std = jnp.clip(jnp.where(all_nonfinite, state.std, std), params.min_std, params.max_std)

    iter_best_cost = safe_costs[elite_idx[0]]
    iter_best = jnp.where(all_nonfinite, state.mean, candidates[elite_idx[0]])
    improved = iter_best_cost < state.best_cost  # False when inf
    new_state = CEMState(
        mean=mean,
        std=std,
        best=jnp.where(improved, iter_best, state.best),
        best_cost=jnp.where(improved, iter_best_cost, state.best_cost),
        iteration=state.iteration + 1,
    )
    metrics = {
        "best_cost": new_state.best_cost,
        "iter_best_cost": iter_best_cost,
        "iter_best": iter_best,
        "elite_cost": _masked_mean(safe_costs[elite_idx], elite_ok),
        "mean_cost": _masked_mean(safe_costs, finite),
        "elite_indices": elite_idx.astype(jnp.int32),
        "num_nonfinite": jnp.sum(~finite).astype(jnp.int32),
        "all_nonfinite": all_nonfinite,
        "std_mean": jnp.mean(std),
    }
    return new_state, metrics


def repeat_rollouts(candidates: jax.Array, rollouts: int) -> jax.Array:
    """Repeat each candidate M times, candidate-major: [N, *S] -> [N * M, *S].

    Row ``n * M + m`` is rollout m of candidate n, the layout `costs.mean_over_rollouts`
    expects for flat costs [N * M] (NWM repeats rollout-major; reshape accordingly).
    """
    _check_int("rollouts", rollouts, 1)
    return jnp.repeat(candidates, rollouts, axis=0)


def plan(
    key: jax.Array,
    params: CEMParams,
    rollout_fn: RolloutFn,
    cost_fn: CostFn,
    state: CEMState,
    *,
    refit_fn: RefitFn | None = None,
) -> tuple[CEMState, dict[str, jax.Array]]:
    """Run I CEM iterations under one `lax.scan` (CompACT Algorithm 1, l. 5-25).

    Iteration i uses ``k_ask, k_rollout = jax.random.split(jax.random.split(key, I)[i])``:

        candidates, state = ask(k_ask, state, params)               # f32 [N, *S]
        predictions = rollout_fn(k_rollout, candidates)             # N * M rollouts
        costs = mean_over_rollouts(cost_fn(predictions), M)         # f32 [N]
        state, metrics = tell(candidates, costs, state, params)

    Args:
      key: PRNG key.
      params: CEMParams (N, K, I, M are static).
      rollout_fn: ``(key, candidates f32 [N, *S]) -> predictions``, a pytree whose leaves
        have a leading axis N * M (candidate-major, see `repeat_rollouts`) or two leading
        axes [N, M]: M stochastic world-model rollouts of each candidate (the rollout_fn maps
        decisions to actions with the parametrisation's ``to_actions``).
      cost_fn: ``predictions -> costs`` f32 [N * M] or [N, M] (lower is better), e.g.
        `costs.latent_cost` of the final predicted tokens against the goal tokens.
      state: CEMState (from `init` or `warm_start`).
      refit_fn: optional elite map, see `tell`.

    Returns:
      (state, info): info is `tell`'s metrics stacked over iterations, each [I, ...].
      The plan to execute is ``state.best`` (cheapest candidate seen) or ``state.mean``
      (what NWM executes); the last iteration's cheapest is ``info["iter_best"][-1]``.
    """
    _check_params(params)
    _check_state(state, params)
    n, m = params.population, params.rollouts

    def one_iteration(state: CEMState, key_i: jax.Array):
        k_ask, k_rollout = jax.random.split(key_i)
        candidates, state = ask(k_ask, state, params)
        predictions = rollout_fn(k_rollout, candidates)
        raw = jnp.asarray(cost_fn(predictions))
        if raw.shape not in ((n * m,), (n, m)):
            raise ValueError(
                f"cost_fn must return costs of shape [N * M] = [{n * m}] or [N, M] = "
                f"[{n}, {m}] (M = params.rollouts); got {list(raw.shape)}"
            )
        costs = mean_over_rollouts(raw, m)  # f32 [N]
        return tell(candidates, costs, state, params, refit_fn=refit_fn)

    keys = jax.random.split(key, params.iterations)
    return jax.lax.scan(one_iteration, state, keys)


def minimize(
    key: jax.Array,
    cost_fn: Callable[[jax.Array], jax.Array],
    mean: jax.Array,
    std: jax.Array | float,
    *,
    population: int,
    elites: int,
    iterations: int,
    lower: jax.Array | float | None = None,
    upper: jax.Array | float | None = None,
    min_std: jax.Array | float = 1e-6,
    max_std: jax.Array | float = math.inf,
    momentum: jax.Array | float = 0.0,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Minimise ``cost_fn`` with CEM (the update of `plan` with M = 1 and no world model).

    Jittable (with the sizes static) and vmappable over independent problems, e.g.
    ``jax.vmap(lambda k, m, t: minimize(k, partial(cost, t), m, 1.0, ...))(keys, means, ts)``.

    Args:
      key: PRNG key.
      cost_fn: candidates f32 [population, *mean.shape] -> costs f32 [population].
      mean: f32 [*S] initial mean.
      std: f32 scalar or [*S] initial std.
      population, elites, iterations: static ints (N >= 1, 1 <= K <= N, I >= 1).
      lower, upper, min_std, max_std, momentum: see `make_params`.

    Returns:
      (best, final_mean, final_std), each f32 [*S]: the cheapest finite candidate evaluated
      (the initial mean if none was finite) and the final search distribution.
    """
    params = make_params(
        mean,
        std,
        population=population,
        elites=elites,
        iterations=iterations,
        rollouts=1,
        lower=lower,
        upper=upper,
        min_std=min_std,
        max_std=max_std,
        momentum=momentum,
    )
    state = init(key, params)
    state, _ = plan(key, params, lambda _, candidates: candidates, cost_fn, state)
    return state.best, state.mean, state.std


def warm_start(
    state: CEMState,
    params: CEMParams,
    *,
    steps: int = 1,
    fill: jax.Array | float | None = None,
    shift_fn: Callable[[jax.Array, int], jax.Array] | None = None,
    reset_std: bool = True,
) -> CEMState:
    """Receding-horizon warm start: the previous plan's mean, shifted by the executed steps.

    By default the decision is a sequence [H, ...] and is shifted along axis 0:
    ``mean[steps:]`` followed by `steps` rows of `fill` (default: the tail of
    ``params.init_mean``, i.e. the parametrisation's default action, zero for symmetric
    bounds). A parametrisation with another layout passes its own ``shift_fn`` (e.g.
    `parametrize.StraightLine.shift`, which keeps the same endpoint).

    Args:
      state: CEMState after planning.
      params: CEMParams.
      steps: static int >= 0, number of executed steps (<= H for sequences).
      fill: scalar or f32 [*S[1:]] row appended per shifted-in step (sequence shift only).
      shift_fn: optional ``(mean f32 [*S], steps) -> f32 [*S]``.
      reset_std: std := clip(init_std) (default); else the previous std, shifted the same
        way with ``init_std`` rows appended.

    Returns:
      CEMState with the shifted mean, best = that mean, best_cost = +inf, iteration = 0.
    """
    _check_params(params)
    _check_state(state, params)
    steps = _check_int("steps", steps, 0)
    shape = params.shape

    if shift_fn is not None:
        mean = jnp.asarray(shift_fn(state.mean, steps), jnp.float32)
        if mean.shape != shape:
            raise ValueError(
                f"shift_fn must return the decision shape {list(shape)}; got {list(mean.shape)}"
            )
        old_std = state.std
    else:
        if not shape:
            raise ValueError(
                "warm_start shifts a sequence decision [H, ...]; for a scalar decision pass a "
                "shift_fn"
            )
        if steps > shape[0]:
            raise ValueError(f"steps must be <= the horizon {shape[0]}; got {steps}")
        if fill is None:
            tail = params.init_mean  # the default action rows
        else:
            row = _as_field("fill", fill, shape[1:], "one row of the decision")
            tail = jnp.broadcast_to(row, shape)
        keep = shape[0] - steps
        mean = jnp.concatenate([state.mean[steps:], tail[keep:]], axis=0)
        old_std = jnp.concatenate([state.std[steps:], params.init_std[keep:]], axis=0)
    std = params.init_std if reset_std else old_std
    return CEMState(
        mean=mean,
        std=jnp.clip(std, params.min_std, params.max_std),
        best=mean,
        best_cost=jnp.asarray(jnp.inf, jnp.float32),
        iteration=jnp.zeros((), jnp.int32),
    )
