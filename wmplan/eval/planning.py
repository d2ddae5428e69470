"""Planning evaluation with the NWM protocol (CompACT Sec. H, Tab. 4) and closed loop.

Open-loop trajectory planning (NWM / CompACT): on held-out trajectories take a start frame t
(with its τ - 1 predecessors as history) and the goal frame t + H (H = 8); plan one H-step
trajectory with CEM from the start observation toward the goal observation; integrate the
planned waypoint deltas into poses in the start frame and compare them with the true poses
of frames t + 1 .. t + H expressed in the same frame:

* ATE: translation RMSE over the H + 1 poses (the start included), no alignment (evo's APE);
* RPE: translation RMSE of the pose-to-pose increments with delta = 1 frame (evo's RPE);

both through `wmplan.eval.metrics.ate` / `rpe`. All start/goal pairs are planned at once
(`jax.vmap` of `Agent.act_with`); the plan latency is the median wall time of one jitted
`agent.act` (batch 1, compile excluded).

Two references come with every report, both on the same pairs: standing still at the start
pose (what a plan has to beat) and the oracle plan (`oracle_trajectories`: the same CEM
aimed at the true goal position, what a perfect world model and cost would give this search).

Closed loop (`wmplan.planning.mpc.closed_loop`): reset held-out nav episodes, re-plan every
step, report the success rate (goal within `tolerance` metres) and steps to success.

Pictures: planned vs true trajectories (with the oracle plan), and the predicted final
frames of the best and the worst candidate of a plan (CompACT Fig. 9) next to the start and
goal frames.
"""

from __future__ import annotations

import json
import os
import pathlib
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wmplan.data.format import Dataset
from wmplan.data.loader import WindowLoader
from wmplan.eval.metrics import ate, rpe
from wmplan.eval.plots import save_image_grid
from wmplan.planning import cem, mpc
from wmplan.planning.agent import Agent, AgentConfig, AgentState
from wmplan.planning.costs import pose_distance
from wmplan.planning.parametrize import integrate_actions


def _nanmean(x: np.ndarray) -> float | None:
    """Mean of the finite entries; None (JSON null) when there are none."""
    x = np.asarray(x, np.float64)
    return float(np.mean(x[np.isfinite(x)])) if np.isfinite(x).any() else None


def relative_poses(poses: np.ndarray) -> np.ndarray:
    """Poses f32 [..., T, 3] (world x, y, yaw) -> the same poses in the frame of pose 0."""
    p = np.asarray(poses, np.float64)
    d = p[..., :2] - p[..., :1, :2]
    c, s = np.cos(p[..., :1, 2]), np.sin(p[..., :1, 2])
    x = c * d[..., 0] + s * d[..., 1]
    y = -s * d[..., 0] + c * d[..., 1]
    yaw = np.angle(np.exp(1j * (p[..., 2] - p[..., :1, 2])))
    return np.stack([x, y, yaw], -1).astype(np.float32)


def _pairs(data: Dataset, context: int, horizon: int, count: int, seed: int):
    kw = dict(context=context, horizon=horizon, seed=seed, keys=("image", "pose"), prefetch=0)
    n = min(count, WindowLoader(data, batch_size=1, **kw).num_windows)
    return next(iter(WindowLoader(data, batch_size=n, drop_remainder=False, **kw).epoch(0)))


def _start_states(agent: Agent, frames: jax.Array, goal_frames: jax.Array):
    """(AgentStates whose history holds frames[:, :τ-1] (the last frame is `act`'s obs),
    the tokens of all τ frames i32 [B, τ, N])."""
    tok_params, _ = agent.params
    b, tau = frames.shape[:2]
    tokens = agent.tokenizer.encode(tok_params, frames.reshape(-1, *frames.shape[2:]))
    tokens = tokens.reshape(b, tau, -1)  # i32 [B, τ, N]
    history = jnp.concatenate([tokens[:, :1], tokens[:, :-1]], axis=1)  # act drops the first
    goal = agent.tokenizer.encode(tok_params, goal_frames)  # i32 [B, N]
    mean = jnp.broadcast_to(agent.cem_params.init_mean, (b, *agent.cem_params.init_mean.shape))
    state = AgentState(history=history, goal=goal, mean=mean, step=jnp.zeros((b,), jnp.int32))
    return state, tokens


# Pairs planned at once: bounds the world model's batch (pairs x P x M rollouts x N tokens);
# 256-token frames at the paper's P x M = 240 would otherwise need ~8 GiB a pair.
_TOKEN_ROWS_PER_CALL = 1 << 17


def plan_trajectories(
    agent: Agent, data: Dataset, *, pairs: int = 64, seed: int = 0
) -> dict[str, np.ndarray]:
    """Plans every start/goal pair at once; returns arrays (see `evaluate_planning`)."""
    h = agent.config.horizon
    tau = agent.world_model.context
    w = _pairs(data, tau, h, pairs, seed)
    images = jnp.asarray(w["image"])  # u8 [B, τ + H, S, S, 3]
    start_obs, goal_obs = images[:, tau - 1], images[:, tau - 1 + h]
    states, history = _start_states(agent, images[:, :tau], goal_obs)
    keys = jax.random.split(jax.random.key(seed), images.shape[0])
    cp = agent.cem_params
    rows = cp.population * cp.rollouts * agent.num_tokens  # token rows one pair rolls out
    chunk = max(1, _TOKEN_ROWS_PER_CALL // rows)

    @jax.jit
    def act(params, states, obs, keys):  # pairs in chunks of `chunk` (lax.map of a vmap)
        one = lambda x: agent.act_with(params, x[0], x[1], None, x[2])
        return jax.lax.map(one, (states, obs, keys), batch_size=chunk)

    _, _, info = act(agent.params, states, start_obs, keys)
    planned = integrate_actions(info["plan"])  # f32 [B, H, 3] in the start frame
    zero = jnp.zeros_like(planned[:, :1])
    pred = np.asarray(jnp.concatenate([zero, planned], axis=1))  # [B, H + 1, 3]
    truth = relative_poses(w["pose"][:, tau - 1 :])  # [B, H + 1, 3]
    return {
        "pred": pred,
        "truth": truth,
        "ate": np.asarray(ate(pred, truth)),
        "rpe": np.asarray(rpe(pred, truth)),
        "start_obs": np.asarray(start_obs),
        "goal_obs": np.asarray(goal_obs),
        "candidates": np.asarray(info["candidates"]),
        "candidate_costs": np.asarray(info["candidate_costs"]),
        "history": np.asarray(history),  # i32 [B, τ, N]: what the plan was made from
        "all_nonfinite": np.asarray(info["all_nonfinite"]),
    }


def _final_positions(parametrization: Any, decisions: jax.Array) -> jax.Array:
    """Decisions f32 [..., *S] -> the pose f32 [..., 3] their actions reach (no walls)."""
    return integrate_actions(parametrization.to_actions(decisions))[..., -1, :]


def oracle_trajectories(agent: Agent, truth: np.ndarray, seed: int = 0) -> np.ndarray:
    """What this planner returns with a perfect world model and cost: poses f32 [B, H + 1, 3].

    Each pair is planned with the agent's parametrisation and CEM settings (N, K, I, bounds,
    initial distribution, `execute`), a candidate's cost being the distance of the final
    position its actions reach (`integrate_actions`, no walls) from the true goal position
    (`pose_distance`). Its ATE is the floor a learned world model and image cost can reach
    under the protocol with this search; standing still is the ceiling it has to beat.

    Args:
      agent: supplies the planner (the world model and tokenizer are not used).
      truth: f32 [B, H + 1, 3] true poses in the start frame (`relative_poses`).
      seed: the CEM keys (one a pair).
    """
    truth = np.asarray(truth, np.float32)
    h = agent.config.horizon
    if truth.ndim != 3 or truth.shape[1:] != (h + 1, 3):
        raise ValueError(f"truth must be f32 [B, H + 1 = {h + 1}, 3]; got {list(truth.shape)}")
    cp, param = agent.cem_params, agent.parametrization

    def one(key, goal):  # goal f32 [3]: the true final pose
        def cost(candidates):  # f32 [N, *S] -> [N]
            return pose_distance(_final_positions(param, candidates), goal)

        best, mean, _ = cem.minimize(
            key, cost, cp.init_mean, cp.init_std, population=cp.population,
            elites=cp.elites, iterations=cp.iterations, lower=cp.lower, upper=cp.upper,
            min_std=cp.min_std, max_std=cp.max_std, momentum=cp.momentum,
        )  # fmt: skip
        return best if agent.config.execute == "best" else mean

    keys = jax.random.split(jax.random.key(seed + 3), truth.shape[0])
    decisions = jax.jit(jax.vmap(one))(keys, jnp.asarray(truth[:, -1]))  # f32 [B, *S]
    planned = integrate_actions(param.to_actions(decisions))  # f32 [B, H, 3]
    return np.asarray(jnp.concatenate([jnp.zeros_like(planned[:, :1]), planned], axis=1))


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 0..n-1 of a 1-d array, tied values sharing their mean rank."""
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    first = np.cumsum(counts) - counts  # rank of each distinct value's first occurrence
    return (first + (counts - 1) / 2)[inverse]


def cost_rank_correlation(
    agent: Agent, candidates: np.ndarray, costs: np.ndarray, truth: np.ndarray
) -> np.ndarray:
    """Does the world model with its cost order the candidates as the truth does?

    Per pair, Spearman's rank correlation between the candidates' planning costs and the
    distance of the final position each candidate's actions reach (`integrate_actions`, no
    walls) from the true goal position: 1 when the imagined futures rank the candidates as
    reality would, ~0 when the ranking is no better than chance. Candidates with a
    non-finite cost are left out; a pair with fewer than 3 finite ones gets NaN.

    Args:
      agent: supplies the parametrisation.
      candidates: f32 [B, P, *S] the last CEM iteration's decisions (`info["candidates"]`).
      costs: f32 [B, P] their costs (`info["candidate_costs"]`).
      truth: f32 [B, H + 1, 3] true poses in the start frame.

    Returns:
      f32 [B].
    """
    costs, truth = np.asarray(costs, np.float64), np.asarray(truth, np.float32)
    if costs.ndim != 2 or len(candidates) != len(costs) or len(truth) != len(costs):
        raise ValueError(
            f"candidates [B, P, ...], costs [B, P] and truth [B, H + 1, 3] must share B; got "
            f"{list(np.shape(candidates))}, {list(costs.shape)}, {list(truth.shape)}"
        )
    reached = _final_positions(agent.parametrization, jnp.asarray(candidates))  # [B, P, 3]
    dist = np.asarray(pose_distance(reached, jnp.asarray(truth[:, None, -1])))  # [B, P]
    out = np.full(len(costs), np.nan, np.float32)
    for i, (c, d) in enumerate(zip(costs, dist, strict=True)):
        ok = np.isfinite(c)
        if ok.sum() < 3:
            continue
        rc, rd = _ranks(c[ok]), _ranks(d[ok].astype(np.float64))
        rc, rd = rc - rc.mean(), rd - rd.mean()
        denom = np.sqrt(np.sum(rc**2) * np.sum(rd**2))
        out[i] = np.sum(rc * rd) / denom if denom > 0 else np.nan
    return out


def plan_latency(agent: Agent, obs: np.ndarray, goal: np.ndarray, repeats: int = 20) -> dict:
    """Median wall time of one `agent.act` (batch 1) after its compile, and its memory.

    Returns {"median_s", "compile_s" (lowering + compiling), "repeats", "timing" (ms:
    `wmplan.bench.timing.time_calls`' median, spread and warm-up), "memory": the compiled
    act's bytes as XLA plans them (`wmplan.bench.timing.memory`: temp, argument, output,
    alias, total; None where the backend has no analysis), "device_peak_bytes" (the device
    allocator's high-water mark after the timed acts, GPU only; it covers the whole process,
    so it is an upper bound)}.
    """
    from wmplan.bench.timing import device_peak_bytes, memory, time_calls

    state = agent.init(obs, goal)
    key = jax.random.key(0)
    t0 = time.perf_counter()
    act = agent.lower_act(state, obs, None, key).compile()
    compile_s = time.perf_counter() - t0
    calls = iter(range(repeats + 1))  # a fresh key a call: the warm-up's, then each repeat's
    timing = time_calls(
        lambda: act(agent.params, state, obs, None, jax.random.fold_in(key, next(calls))),
        repeats=repeats,
    )
    return {
        "median_s": timing["median_ms"] / 1e3,
        "compile_s": compile_s,
        "repeats": timing["repeats"],
        "timing": timing,
        "memory": memory(act),
        "device_peak_bytes": device_peak_bytes(),
    }


def plot_ate_latency(rows: list[dict[str, Any]], path: str | pathlib.Path) -> str | None:
    """CompACT Fig. 8 from planning rows (`evaluate_planning`'s reports with a "tokenizer"
    name): ATE against plan latency, bubble area ~ the act's memory, standing still and the
    oracle plan (the first row's: the same pairs) as lines (`wmplan.bench.plots.
    ate_latency_bubbles`). Returns the path written, or None when no row has a latency."""
    from wmplan.bench.plots import ate_latency_bubbles

    rows = [r for r in rows if (r.get("plan_latency") or {}).get("median_s")]
    points = [
        (f"{r['tokenizer']}\n{r['num_tokens']} tok", r["plan_latency"]["median_s"] * 1e3,
         r["ate"], (r["plan_latency"].get("memory") or {}).get("total") or 0)
        for r in rows
    ]  # fmt: skip
    lines = tuple(
        (label, rows[0][key])
        for key, label in (("ate_stand_still", "standing still"), ("ate_oracle", "oracle plan"))
        if rows and rows[0].get(key) is not None
    )
    device = f" ({rows[0]['device']})" if rows and rows[0].get("device") else ""
    return ate_latency_bubbles(
        points, path, lines=lines,
        title=f"ATE vs plan latency; bubble area = the act's memory{device}",
    )  # fmt: skip


def _candidate_frames(agent: Agent, result: dict, pairs: int, key: jax.Array) -> np.ndarray:
    """Decoded final predicted frames of the best and the worst candidate of the first
    `pairs` plans: u8 [pairs, 2, S, S, 3] (one jitted call)."""
    costs = result["candidate_costs"][:pairs]  # [B, P]
    finite = np.where(np.isfinite(costs), costs, -np.inf)
    picks = np.stack([np.argmin(costs, -1), np.argmax(finite, -1)], -1)  # [B, 2]
    cands = np.take_along_axis(result["candidates"][:pairs], picks[..., None], 1)  # [B, 2, S]
    history = np.repeat(result["history"][:pairs], 2, axis=0)  # [2 B, τ, N]

    def frames(params, cands, history, key):
        tok_params, wm_params = params
        actions = agent.parametrization.to_actions(cands.reshape(-1, *cands.shape[2:]))
        tokens = agent.world_model.rollout(wm_params, history, actions, key)[:, -1]
        kwargs = {} if agent.config.decode_steps is None else {"steps": agent.config.decode_steps}
        images = agent.tokenizer.decode(tok_params, tokens, key, **kwargs)  # [2 B, S, S, 3]
        return images.reshape(*cands.shape[:2], *images.shape[1:])

    return np.asarray(jax.jit(frames)(agent.params, cands, history, key))


def _plot_trajectories(result: dict, path: pathlib.Path, count: int = 8) -> None:
    import matplotlib.pyplot as plt

    from wmplan.bench.plots import save_figure  # (selects the Agg backend)

    n = min(count, len(result["pred"]))
    fig, axes = plt.subplots(1, n, figsize=(2.2 * n, 2.4), squeeze=False)
    for i, ax in enumerate(axes[0]):
        t, p = result["truth"][i], result["pred"][i]
        ax.plot(t[:, 0], t[:, 1], "o-", ms=2, color="k", label="true")
        ax.plot(p[:, 0], p[:, 1], "o-", ms=2, color="tab:red", label="planned")
        if "oracle" in result:
            o = result["oracle"][i]
            ax.plot(o[:, 0], o[:, 1], "--", lw=1, color="tab:gray", label="oracle plan")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"ATE {result['ate'][i]:.2f} m", fontsize=8)
        ax.tick_params(labelsize=6)
    axes[0][0].legend(fontsize=6)
    save_figure(fig, path)


def evaluate_closed_loop(
    agent: Agent,
    *,
    episodes: int,
    steps: int = 32,
    env_overrides: dict[str, Any] | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """Closed-loop goal reaching: `episodes` held-out MJX nav episodes of `steps` steps,
    re-planned every step (`mpc.closed_loop`, one jitted program).

    Returns {"episodes", "max_steps", "success_rate", "mean_steps_to_success" (None when no
    episode succeeded), "final_dist", "start_dist" (mean goal distances, metres),
    "wall_s_incl_compile"}.
    """
    from wmplan.envs import registry as env_registry

    overrides = {"image_size": agent.image_size, "layout_split": "heldout"}
    env = env_registry.make("nav", **{**overrides, **(env_overrides or {})})
    t0 = time.perf_counter()
    m = mpc.closed_loop(env, agent, jax.random.key(seed + 1), episodes=episodes, max_steps=steps)
    m = jax.device_get(m)
    wall = time.perf_counter() - t0
    to_success = np.asarray(m["steps_to_success"])
    reached = to_success[to_success >= 0]
    start_dist = np.linalg.norm(m["poses"][:, 0, :2] - m["goal"][:, :2], axis=-1)
    return {
        "episodes": episodes,
        "max_steps": steps,
        "success_rate": float(np.mean(m["success"])),
        "mean_steps_to_success": float(reached.mean()) if reached.size else None,
        "final_dist": float(np.mean(m["final_dist"])),
        "start_dist": float(np.mean(start_dist)),
        "wall_s_incl_compile": wall,
    }


def evaluate_planning(
    wm_run: str,
    data: str,
    out: str | None = None,
    *,
    config: AgentConfig | None = None,
    pairs: int = 64,
    closed_loop_episodes: int = 0,
    closed_loop_steps: int = 32,
    env_overrides: dict[str, Any] | None = None,
    latency_repeats: int = 20,
    seed: int = 0,
) -> dict[str, Any]:
    """NWM-protocol planning (ATE, RPE), plan latency and optional closed-loop success.

    Args:
      wm_run: a nav world-model run directory (`wmplan train world-model --kind nav`).
      data: held-out nav dataset with `image` and `pose` observations.
      out: folder for planning.json, trajectories.png and candidates.png (None: no files).
      config: the agent's planner config (default: the paper's N 80, K 5, I 1, M 3, H 8).
      pairs: start/goal pairs (windows of τ + H frames).
      closed_loop_episodes: held-out MJX episodes to run closed loop (0 = skip).
      closed_loop_steps: steps per closed-loop episode.
      env_overrides: nav env overrides for the closed loop (image size is set to match).
      latency_repeats: timed `act` calls.
      seed: picks windows, planning keys and episodes.

    Returns:
      {"ate", "rpe" (means, metres), "ate_stand_still", "rpe_stand_still" (the same pairs'
      errors of staying at the start pose: the baseline a plan has to beat), "ate_oracle",
      "rpe_oracle" (the same planner aimed at the true goal position, `oracle_trajectories`:
      the floor a world model can reach), "cost_rank_correlation" (mean over pairs of
      `cost_rank_correlation`; None if no pair had 3 finite costs) and its "..._per_pair",
      "ate_per_pair",
      "rpe_per_pair", "plan_latency", "closed_loop" (or None), "config"}.
    """
    agent = Agent.from_run(wm_run, config)
    ds = Dataset(data)
    result = plan_trajectories(agent, ds, pairs=pairs, seed=seed)
    latency = plan_latency(
        agent, result["start_obs"][0], result["goal_obs"][0], repeats=latency_repeats
    )
    still = np.zeros_like(result["truth"])
    result["oracle"] = oracle = oracle_trajectories(agent, result["truth"], seed=seed)
    rank_corr = cost_rank_correlation(
        agent, result["candidates"], result["candidate_costs"], result["truth"]
    )
    report: dict[str, Any] = {
        "run": str(wm_run),
        "device": jax.devices()[0].device_kind,
        "pairs": int(len(result["ate"])),
        "ate": float(np.mean(result["ate"])),
        "rpe": float(np.mean(result["rpe"])),
        # the reference a planner has to beat: standing still at the start pose
        "ate_stand_still": float(np.mean(ate(still, result["truth"]))),
        "rpe_stand_still": float(np.mean(rpe(still, result["truth"]))),
        # the floor: this CEM planning toward the true goal position (`oracle_trajectories`)
        "ate_oracle": float(np.mean(ate(oracle, result["truth"]))),
        "rpe_oracle": float(np.mean(rpe(oracle, result["truth"]))),
        # does the imagined future rank the candidates as the true one does? (1: yes, 0: chance)
        "cost_rank_correlation": _nanmean(rank_corr),
        "cost_rank_correlation_per_pair": [float(x) if np.isfinite(x) else None for x in rank_corr],
        "ate_per_pair": [float(x) for x in result["ate"]],
        "rpe_per_pair": [float(x) for x in result["rpe"]],
        "all_nonfinite_pairs": int(np.sum(result["all_nonfinite"])),
        "plan_latency": latency,
        "num_tokens": int(agent.num_tokens),
        "config": {k: getattr(agent.config, k) for k in ("population", "elites", "iterations",
                                                          "rollouts", "horizon", "cost")},
        "closed_loop": None,
    }  # fmt: skip
    if closed_loop_episodes:
        report["closed_loop"] = evaluate_closed_loop(
            agent, episodes=closed_loop_episodes, steps=closed_loop_steps,
            env_overrides=env_overrides, seed=seed,
        )  # fmt: skip
    if out is not None:
        out_dir = pathlib.Path(out)
        out_dir.mkdir(parents=True, exist_ok=True)
        tmp = out_dir / "planning.json.tmp"
        tmp.write_text(json.dumps(report, indent=1))
        os.replace(tmp, out_dir / "planning.json")
        _plot_trajectories(result, out_dir / "trajectories.png")
        shown = min(4, len(result["ate"]))
        best_worst = _candidate_frames(agent, result, shown, jax.random.key(seed + 2))
        rows = [
            np.stack([result["start_obs"][i], result["goal_obs"][i], *best_worst[i]])
            for i in range(shown)
        ]
        labels = ["start", "goal", "best cand.", "worst cand."]
        save_image_grid(np.stack(rows), out_dir / "candidates.png", scale=2, labels=labels)
    return report
