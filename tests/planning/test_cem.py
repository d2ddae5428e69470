"""CEM invariants: known minima of analytic costs, vmapped independent problems, ask/tell/plan
consistency, elite selection, NaN safety, warm starts and argument checks."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmplan.planning import cem, costs, parametrize

_N, _K = 8, 3  # small population / elites for exact checks

# Jitted once per params: eager dispatch compiles every op separately, which dominates on CPU.
_ask = jax.jit(cem.ask)
_tell = jax.jit(cem.tell, static_argnames="refit_fn")


def _params(shape=(2,), **kw):
    kw = {"population": _N, "elites": _K, "iterations": 1, "rollouts": 1, **kw}
    return cem.make_params(jnp.zeros(shape), 1.0, **kw)


def _finite_tree(tree) -> bool:
    leaves = [
        x for x in jax.tree.leaves(tree) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)
    ]
    return all(bool(jnp.all(~jnp.isnan(x))) for x in leaves)


# -- known minima ----------------------------------------------------------------------------
def test_quadratic_bowl_with_offset():
    # f(x) = sum_d w_d (x_d - t_d)^2 has its minimum 0 at t.
    target = jnp.array([1.0, -2.0, 3.0, 0.5, -0.7])
    w = jnp.array([1.0, 4.0, 0.5, 2.0, 1.0])
    cost = lambda x: jnp.sum(w * jnp.square(x - target), axis=-1)  # noqa: E731
    run = jax.jit(
        lambda key: cem.minimize(
            key, cost, jnp.zeros(5), 3.0, population=64, elites=16, iterations=40, momentum=0.5
        )
    )
    best, mean, std = run(jax.random.key(0))
    np.testing.assert_allclose(best, target, atol=1e-2)
    np.testing.assert_allclose(mean, target, atol=1e-2)
    assert best.shape == mean.shape == std.shape == (5,)
    assert float(cost(best)) < 1e-3


def test_shifted_rosenbrock():
    # f(x, y) = (1 - x')^2 + 10 (y' - x'^2)^2 with x' = x - 0.5, y' = y + 1: minimum 0 at
    # (1.5, 0). (b = 10 rather than 100: a diagonal Gaussian crawls along the b = 100 banana
    # valley for hundreds of iterations; the std floor keeps it moving along the valley.)
    shift = jnp.array([0.5, -1.0])

    def cost(p):
        x, y = (p - shift)[..., 0], (p - shift)[..., 1]
        return jnp.square(1 - x) + 10.0 * jnp.square(y - x**2)

    run = jax.jit(
        lambda key: cem.minimize(
            key,
            cost,
            jnp.zeros(2),
            1.0,
            population=64,
            elites=8,
            iterations=100,
            momentum=0.5,
            min_std=0.03,
        )  # fmt: skip
    )
    best, _, _ = run(jax.random.key(1))
    np.testing.assert_allclose(best, [1.5, 0.0], atol=2e-2)
    assert float(cost(best)) < 1e-3


def test_minimum_on_the_bound():
    # Unconstrained minimum t lies outside the box [-1, 1] x [0, 2] in both coordinates, so
    # the constrained one is clip(t) = (1, 0), on the bound; candidates never leave the box.
    target = jnp.array([3.0, -2.0])
    cost = lambda x: jnp.sum(jnp.square(x - target), axis=-1)  # noqa: E731
    params = cem.make_params(
        jnp.array([0.0, 1.0]),
        1.0,
        population=32,
        elites=4,
        iterations=15,
        rollouts=1,
        lower=jnp.array([-1.0, 0.0]),
        upper=jnp.array([1.0, 2.0]),
    )
    run = jax.jit(lambda key, state: cem.plan(key, params, lambda _, c: c, cost, state))
    state, info = run(jax.random.key(2), cem.init(None, params))
    np.testing.assert_allclose(state.best, [1.0, 0.0], atol=1e-4)
    assert info["iter_best"].shape == (15, 2)
    assert bool(jnp.all(info["iter_best"] >= params.lower)) and bool(
        jnp.all(info["iter_best"] <= params.upper)
    )


def test_straight_line_plan_reaches_goal_pose():
    # Rollout: the nav kinematics of the parametrised plan, M = 2 noisy copies; cost: distance
    # of the final pose to the goal. The straight line ends at (u_x, u_y, phi), so the optimum
    # decision is the goal pose itself (inside the bounds (2.4, 1.2, 0.6)).
    line = parametrize.StraightLine(horizon=8)
    goal = jnp.array([1.6, -0.5, 0.4])
    m = 2
    params = line.cem_params(population=64, elites=8, iterations=12, rollouts=m, momentum=0.3)

    def rollout_fn(key, candidates):  # [N, 3] -> final poses [N * M, 3]
        actions = line.to_actions(cem.repeat_rollouts(candidates, m))  # [N * M, H, 3]
        poses = parametrize.integrate_actions(actions)[:, -1]
        return poses + 1e-3 * jax.random.normal(key, poses.shape)

    cost_fn = functools.partial(costs.pose_distance, goal=goal, yaw_weight=1.0)
    run = jax.jit(lambda key, state: cem.plan(key, params, rollout_fn, cost_fn, state))
    state, info = run(jax.random.key(3), cem.init(None, params))
    np.testing.assert_allclose(state.mean, goal, atol=3e-2)
    final = parametrize.integrate_actions(line.to_actions(state.best))[-1]
    np.testing.assert_allclose(final, goal, atol=3e-2)
    assert info["best_cost"].shape == (12,)
    assert bool(jnp.all(jnp.diff(info["best_cost"]) <= 0))  # best so far never worsens


def test_minimize_vmapped_over_independent_problems():
    targets = jnp.array([[1.0, 2.0], [-3.0, 0.5], [0.0, -1.5]])
    means = jnp.array([[0.0, 0.0], [-1.0, 1.0], [2.0, 2.0]])

    def solve(key, mean, target):
        cost = lambda x: jnp.sum(jnp.square(x - target), axis=-1)  # noqa: E731
        return cem.minimize(
            key, cost, mean, 3.0, population=32, elites=8, iterations=30, momentum=0.5
        )

    keys = jax.random.split(jax.random.key(4), 3)
    best, mean, std = jax.jit(jax.vmap(solve))(keys, means, targets)
    assert best.shape == mean.shape == std.shape == (3, 2)
    np.testing.assert_allclose(best, targets, atol=1e-2)


# -- ask / tell / plan -----------------------------------------------------------------------
def test_plan_equals_manual_ask_tell_loop():
    iters, m = 3, 2
    params = _params((2, 3), population=12, elites=4, iterations=iters, rollouts=m)
    target = jnp.arange(6.0).reshape(2, 3) / 4

    def rollout_fn(key, candidates):  # [N, 2, 3] -> [N, M, 2, 3], stochastic
        noise = 0.1 * jax.random.normal(key, (candidates.shape[0], m, 2, 3))
        return candidates[:, None] + noise

    def cost_fn(pred):  # [N, M, 2, 3] -> [N, M]
        return jnp.sum(jnp.square(pred - target), axis=(-2, -1))

    key = jax.random.key(5)
    state0 = cem.init(key, params)
    plan = jax.jit(lambda k, s: cem.plan(k, params, rollout_fn, cost_fn, s))
    state, info = plan(key, state0)

    ask, tell = jax.jit(cem.ask), jax.jit(cem.tell)  # jitted only to keep the test fast
    evaluate = jax.jit(lambda k, c: costs.mean_over_rollouts(cost_fn(rollout_fn(k, c)), m))
    manual = state0
    for i, key_i in enumerate(jax.random.split(key, iters)):
        k_ask, k_rollout = jax.random.split(key_i)
        cands, manual = ask(k_ask, manual, params)
        manual, metrics = tell(cands, evaluate(k_rollout, cands), manual, params)
        np.testing.assert_allclose(info["best_cost"][i], metrics["best_cost"], rtol=1e-6)
        np.testing.assert_array_equal(info["elite_indices"][i], metrics["elite_indices"])
    for name in ("mean", "std", "best", "best_cost"):
        np.testing.assert_allclose(getattr(state, name), getattr(manual, name), rtol=1e-5)
    assert int(state.iteration) == iters


def test_ask_samples_population_within_bounds():
    params = _params((3,), lower=-0.5, upper=0.25)
    cands, state = _ask(jax.random.key(6), cem.init(None, params), params)
    assert cands.shape == (_N, 3) and cands.dtype == jnp.float32
    assert float(cands.min()) >= -0.5 and float(cands.max()) <= 0.25
    assert state is not None


def test_tell_keeps_k_elites_and_refits_to_them():
    params = _params((2,), min_std=0.0)
    cands = jnp.arange(_N * 2, dtype=jnp.float32).reshape(_N, 2)
    c = jnp.array([5.0, 1.0, 7.0, 0.5, 3.0, 9.0, 2.0, 8.0])  # cheapest: rows 3, 1, 6
    state, metrics = _tell(cands, c, cem.init(None, params), params)
    np.testing.assert_array_equal(metrics["elite_indices"], [3, 1, 6])
    elites = cands[jnp.array([3, 1, 6])]
    np.testing.assert_allclose(state.mean, elites.mean(0), rtol=1e-6)
    np.testing.assert_allclose(state.std, elites.std(0), rtol=1e-6)  # 1/K, Alg. 1 l. 24
    np.testing.assert_allclose(state.best, cands[3])
    assert float(state.best_cost) == 0.5 and float(metrics["iter_best_cost"]) == 0.5
    np.testing.assert_allclose(metrics["elite_cost"], (0.5 + 1.0 + 2.0) / 3, rtol=1e-6)
    assert int(metrics["num_nonfinite"]) == 0 and not bool(metrics["all_nonfinite"])


def test_momentum_and_std_clip():
    params = _params((2,), momentum=0.5, min_std=0.3, max_std=0.6)
    state0 = cem.init(None, params)  # mean 0, std clip(1.0) = 0.6
    cands = jnp.tile(jnp.array([[2.0, -2.0]]), (_N, 1))  # elites identical: refit std 0
    state, _ = _tell(cands, jnp.arange(_N, dtype=jnp.float32), state0, params)
    np.testing.assert_allclose(state.mean, [1.0, -1.0])  # 0.5 * 0 + 0.5 * 2
    np.testing.assert_allclose(state.std, [0.3, 0.3])  # 0.5 * 0.6 + 0.5 * 0 = 0.3


def test_refit_fn_reproduces_nwm_yaw_quirk():
    line = parametrize.StraightLine(horizon=4, nwm_yaw_quirk=True)
    params = line.cem_params(population=_N, elites=_K, rollouts=1)
    cands = jnp.tile(jnp.array([[0.4, 0.0, 0.1]]), (_N, 1))
    state, _ = _tell(cands, jnp.zeros(_N), cem.init(None, params), params, refit_fn=line.refit)
    np.testing.assert_allclose(state.mean[2], 0.1 * math.pi, rtol=1e-6)  # refit to radians
    np.testing.assert_allclose(state.best, cands[0])  # best stays a raw decision
    # Executing the new mean scales by pi a second time: pi^2 * 0.1 rad.
    np.testing.assert_allclose(line.to_actions(state.mean)[-1, 2], 0.1 * math.pi**2, rtol=1e-6)


# -- NaN safety ------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [jnp.nan, jnp.inf, -jnp.inf])
def test_all_nonfinite_costs_keep_the_distribution(bad):
    params = _params((2,))
    state0 = cem.init(None, params)
    cands, _ = _ask(jax.random.key(7), state0, params)
    state, metrics = _tell(cands, jnp.full(_N, bad), state0, params)
    assert bool(metrics["all_nonfinite"]) and int(metrics["num_nonfinite"]) == _N
    np.testing.assert_array_equal(state.mean, state0.mean)
    np.testing.assert_array_equal(state.std, state0.std)
    np.testing.assert_array_equal(metrics["iter_best"], state0.mean)
    assert _finite_tree(state) and _finite_tree(metrics)
    assert float(state.best_cost) == math.inf


def test_nonfinite_costs_and_candidates_are_never_elites():
    params = _params((2,), min_std=0.0)
    cands = jnp.arange(_N * 2, dtype=jnp.float32).reshape(_N, 2)
    cands = cands.at[2, 0].set(jnp.nan)  # a NaN candidate with the lowest cost
    c = jnp.array([jnp.nan, 4.0, -1.0, -jnp.inf, 3.0, jnp.inf, 9.0, jnp.nan])
    state, metrics = _tell(cands, c, cem.init(None, params), params)
    np.testing.assert_array_equal(metrics["elite_indices"], [4, 1, 6])
    np.testing.assert_allclose(state.mean, cands[jnp.array([4, 1, 6])].mean(0))
    assert int(metrics["num_nonfinite"]) == 5 and not bool(metrics["all_nonfinite"])
    assert _finite_tree(state) and _finite_tree(metrics)


def test_fewer_finite_than_elites_refits_to_the_finite_ones():
    params = _params((2,), min_std=0.0)
    cands = jnp.arange(_N * 2, dtype=jnp.float32).reshape(_N, 2)
    c = jnp.full(_N, jnp.nan).at[5].set(1.0)  # one finite candidate, K = 3
    state, metrics = _tell(cands, c, cem.init(None, params), params)
    np.testing.assert_allclose(state.mean, cands[5])
    np.testing.assert_allclose(state.std, [0.0, 0.0])
    np.testing.assert_allclose(metrics["elite_cost"], 1.0)


def test_plan_with_nan_costs_returns_finite_outputs():
    # Half the plane is "invalid" (NaN cost): CEM must still find the minimum in the valid
    # half and never return NaN; an everywhere-NaN cost leaves the initial mean.
    target = jnp.array([1.0, 1.0])

    def half_nan(x):
        c = jnp.sum(jnp.square(x - target), axis=-1)
        return jnp.where(x[..., 0] > 0, c, jnp.nan)

    run = functools.partial(cem.minimize, population=32, elites=8, iterations=20, momentum=0.5)
    best, mean, std = jax.jit(lambda k: run(k, half_nan, jnp.zeros(2), 1.0))(jax.random.key(8))
    assert _finite_tree((best, mean, std))
    np.testing.assert_allclose(best, target, atol=0.1)

    all_nan = lambda x: jnp.full(x.shape[:1], jnp.nan)  # noqa: E731
    best, mean, std = jax.jit(lambda k: run(k, all_nan, jnp.ones(2), 1.0))(jax.random.key(9))
    np.testing.assert_array_equal(best, [1.0, 1.0])
    np.testing.assert_array_equal(mean, [1.0, 1.0])
    assert _finite_tree(std)


# -- warm start ------------------------------------------------------------------------------
def test_warm_start_shifts_sequences():
    seq = parametrize.FreeSequence(horizon=4)
    params = seq.cem_params(population=_N, elites=_K, rollouts=1)
    mean = jnp.arange(12.0).reshape(4, 3) / 100
    state = cem.init(None, params).replace(mean=mean, std=jnp.full((4, 3), 0.01))
    warm = cem.warm_start(state, params)
    np.testing.assert_allclose(warm.mean[:3], mean[1:])
    np.testing.assert_allclose(warm.mean[3], jnp.zeros(3))  # default action of the bounds
    np.testing.assert_allclose(warm.std, params.init_std)
    np.testing.assert_allclose(warm.best, warm.mean)
    assert float(warm.best_cost) == math.inf and int(warm.iteration) == 0

    warm2 = cem.warm_start(state, params, steps=2, fill=jnp.array([0.1, 0.0, 0.0]), reset_std=False)
    np.testing.assert_allclose(warm2.mean[:2], mean[2:])
    np.testing.assert_allclose(warm2.mean[2:], [[0.1, 0.0, 0.0]] * 2)
    np.testing.assert_allclose(warm2.std[:2], 0.01)
    np.testing.assert_allclose(warm2.std[2:], params.init_std[2:])
    # The parametrisation's own shift is the same operation.
    np.testing.assert_allclose(cem.warm_start(state, params, shift_fn=seq.shift).mean, warm.mean)


def test_warm_start_straight_line_keeps_the_endpoint():
    line = parametrize.StraightLine(horizon=8)
    params = line.cem_params(rollouts=1)
    state = cem.init(None, params).replace(mean=jnp.array([1.6, -0.8, 0.3]))
    warm = cem.warm_start(state, params, steps=2, shift_fn=line.shift)
    np.testing.assert_allclose(warm.mean, [1.2, -0.6, 0.3], rtol=1e-6)  # 6/8 of u, same phi
    scalar = cem.make_params(0.0, 1.0, rollouts=1)
    with pytest.raises(ValueError, match="sequence"):
        cem.warm_start(cem.init(None, scalar), scalar)


# -- jit behaviour ---------------------------------------------------------------------------
def test_traced_fields_do_not_retrace():
    traces = []

    @jax.jit
    def run(key, params):
        traces.append(1)
        state = cem.init(key, params)
        return cem.plan(key, params, lambda _, c: c, lambda c: jnp.sum(c**2, -1), state)[0]

    p = _params((3,), iterations=2)
    run(jax.random.key(0), p)
    run(jax.random.key(0), p.replace(init_std=p.init_std * 0.5, momentum=jnp.float32(0.3)))
    assert len(traces) == 1
    run(jax.random.key(0), _params((3,), iterations=3))  # a static size: a new program
    assert len(traces) == 2


# -- argument checks -------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"population": 4, "elites": 5}, "elites"),
        ({"population": 0, "elites": 1}, "population"),
        ({"population": 4, "elites": 0}, "elites"),
        ({"population": 4.0, "elites": 2}, "population"),
        ({"iterations": 0}, "iterations"),
        ({"rollouts": 0}, "rollouts"),
    ],
)
def test_bad_sizes_raise(kwargs, name):
    assert cem.make_params(jnp.zeros(2), 1.0, **cem.PRESETS["paper"]).population == 80
    with pytest.raises(ValueError, match=name):
        cem.make_params(jnp.zeros(2), 1.0, **kwargs)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="init_std"):
        cem.make_params(jnp.zeros((2, 3)), jnp.ones(3))
    with pytest.raises(ValueError, match="lower"):
        cem.make_params(jnp.zeros(2), 1.0, lower=jnp.zeros(3))
    with pytest.raises(ValueError, match="init_std"):
        cem.minimize(
            jax.random.key(0), lambda c: c.sum(-1), jnp.zeros(2), jnp.ones(4),
            population=4, elites=2, iterations=1,
        )  # fmt: skip
    with pytest.raises(ValueError, match="elites"):
        cem.minimize(
            jax.random.key(0), lambda c: c.sum(-1), jnp.zeros(2), 1.0,
            population=4, elites=8, iterations=1,
        )  # fmt: skip
    params = _params((2,))
    state = cem.init(None, params)
    cands, _ = cem.ask(jax.random.key(0), state, params)
    with pytest.raises(ValueError, match="costs"):
        cem.tell(cands, jnp.zeros(_N + 1), state, params)
    with pytest.raises(ValueError, match="candidates"):
        cem.tell(cands[:, :1], jnp.zeros(_N), state, params)
    with pytest.raises(ValueError, match="state.mean"):
        cem.ask(jax.random.key(0), state.replace(mean=jnp.zeros(3)), params)
    with pytest.raises(ValueError, match="cost_fn"):
        cem.plan(jax.random.key(0), params, lambda _, c: c, lambda c: c, state)  # [N, 2]
    with pytest.raises(ValueError, match="rollouts"):
        cem.plan(
            jax.random.key(0), _params((2,), rollouts=3), lambda _, c: c, lambda c: c[:, 0], state
        )
