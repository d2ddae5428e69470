"""Plan latency against the compute floor: one `Agent.act` (CEM over a nav world model),
broken down as in CompACT Fig. 1, with FLOPs, the matmul floor and peak memory (Fig. 8).

For each world-model size (`tiny`, `small`, `paper`, `scaled` = CompACT Sec. K's 750M-class
model), token count (8 / 16 CompACT, 64 / 256 target tokens; `wmplan.bench.models`), head and
cost, an `Agent` over random weights with the planner of CompACT Sec. H / NWM (default CEM
N = 80, K = 5, I = 1, M = 3, H = 8, straight-line plans) is compiled ahead of time and timed
(compile reported separately; warm-up, then median and spread over `--repeats` calls under
`block_until_ready`):

* `act`: one `act_with(params, state, obs, None, key)`, the whole jitted MPC step; with
  `--agents B` a `vmap` of it over B agents planning at once;
* the parts, where one act is faster than `--breakdown-max-s`: `encode` (the observation),
  `rollout` (the world model's N*M rollouts over H frames, one history broadcast to the rows
  inside the program, as `act` does), `decode` (pixel cost: the N*M final frames), `cost`
  (Eq. 3 latent distance, or the pixel MSE of the decoded frames), and `rest` = act -
  I x (rollout + decode + cost) - encode: CEM bookkeeping and launch overhead.

Each row also holds the FLOPs per plan counted from the shapes (`wmplan.bench.flops`), XLA's
count of the loop-free pieces (lowered HLO at the plan's batch and at batch 1, compiled at
batch 1) as a check, the matmul ceiling measured in the same run (`wmplan.bench.ceiling`),
the floor = FLOPs / ceiling of the compute dtype and the measured time over it; unless
`--no-xla-compiled`, the bytes the rollouts move (`bytes`, XLA's bytes accessed of one
unmasking iteration and one frame's history K/V and conditioning compiled at the plan's
rows, times their trip counts) against the memory bandwidth measured in the same run
(`memory_floor`); the compiled act's `memory_analysis()` (temp + argument + output - alias
bytes) and, on GPU, the device's `peak_bytes_in_use` after the act (a process high-water
mark: it is recorded as this plan's only when this plan raised it). A configuration that
fails (e.g. out of device memory) is recorded with its error and the sweep goes on.

    wmplan bench planning --preset paper --out runs/bench/planning_paper
    python -m benchmarks.planning --presets small --tokens 8 16 --out bench.json
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wmplan.bench import ceiling as ceiling_lib
from wmplan.bench import flops as flops_lib
from wmplan.bench import table, timing, xla
from wmplan.bench.models import Models, ModelSpec, build
from wmplan.planning import costs
from wmplan.planning.agent import Agent, AgentConfig


@dataclasses.dataclass(frozen=True)
class PlanSpec:
    """One plan to time: the models and the planner's sizes."""

    models: ModelSpec
    cost: str = "latent"
    parametrization: str = "straight_line"
    population: int = 80
    elites: int = 5
    iterations: int = 1
    rollouts: int = 3
    horizon: int = 8
    agents: int = 1
    tok_steps: int | None = None

    @property
    def rows(self) -> int:
        """World-model rows per plan call: agents x N x M."""
        return self.agents * self.population * self.rollouts

    def agent_config(self) -> AgentConfig:
        return AgentConfig(
            parametrization=self.parametrization,
            horizon=self.horizon,
            population=self.population,
            elites=min(self.elites, self.population),
            iterations=self.iterations,
            rollouts=self.rollouts,
            cost=self.cost,
            decode_steps=self.tok_steps if self.cost == "pixel" else None,
        )

    def facts(self) -> dict[str, Any]:
        fields = (
            "cost",
            "parametrization",
            "population",
            "elites",
            "iterations",
            "rollouts",
            "horizon",
            "agents",
            "tok_steps",
        )
        return {**{k: getattr(self, k) for k in fields}, "rows": self.rows}


@dataclasses.dataclass
class Settings:
    """How to time: repeats, budget, XLA options, the run's ceiling, what else to measure."""

    repeats: int = 20
    budget_s: float = 120.0
    options: dict | None = None
    ceiling: dict | None = None
    breakdown_max_s: float = 30.0
    xla_compiled: bool = True
    seed: int = 0

    def time(self, fn, *args) -> dict[str, Any]:
        return timing.timed_program(
            fn, *args, repeats=self.repeats, budget_s=self.budget_s, options=self.options
        )


def inputs(m: Models, spec: PlanSpec, seed: int) -> dict[str, Any]:
    """Random observation / goal images and the parts' inputs of `spec` (host-drawn)."""
    rng = np.random.default_rng(seed)
    size, n, b = m.tok.image_size, spec.models.tokens, spec.rows
    obs, goal = rng.integers(0, 256, (2, size, size, 3), dtype=np.uint8)
    bound = np.asarray(AgentConfig().max_step, np.float32)
    return {
        "obs": jnp.asarray(obs),
        "goal": jnp.asarray(goal),
        "history": jnp.asarray(rng.integers(0, m.wm.vocab_size, (m.wm.context, n)), jnp.int32),
        "actions": jnp.asarray(rng.uniform(-bound, bound, (b, spec.horizon, 3)), jnp.float32),
        "predicted": jnp.asarray(
            rng.integers(0, m.tok.vocab_size, (b, spec.horizon, n)), jnp.int32
        ),
        "key": jax.random.key(seed),
    }


def act_program(agent: Agent, state, obs, key, agents: int):
    """(fn, args) of one plan: `act_with` at batch 1, or vmapped over `agents` agents."""

    def act(params, s, o, k):
        return agent.act_with(params, s, o, None, k)

    if agents == 1:
        return act, (agent.params, state, obs, key)
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (agents, *x.shape)), state)
    many = jnp.broadcast_to(obs, (agents, *obs.shape))
    return jax.vmap(act, in_axes=(None, 0, 0, 0)), (
        agent.params,
        states,
        many,
        jax.random.split(key, agents),
    )


def _floor(flops: float, t: dict | None, dtype: str, ceiling: dict | None) -> dict:
    ms = t["median_ms"] if t else None
    return ceiling_lib.against_floor(flops, ms, ceiling_lib.ceiling_tflops(ceiling, dtype))


def time_parts(m: Models, spec: PlanSpec, x: dict, st: Settings, shared: dict) -> dict:
    """The breakdown's parts (module docstring); `shared` caches the rollout and encode
    timings of a (models, rows, horizon) group across costs."""
    tok, wm, b = m.tok, m.wm, spec.rows
    key = ("rollout", spec.rows, spec.horizon)
    if key not in shared:

        def rollout(params, history, actions, k):
            return wm.rollout(params, jnp.broadcast_to(history, (b, *history.shape)), actions, k)

        shared[key] = st.time(rollout, m.wm_params, x["history"], x["actions"], x["key"])
    enc_key = ("encode", spec.agents)
    if enc_key not in shared:
        images = jnp.broadcast_to(x["obs"], (spec.agents, *x["obs"].shape))
        shared[enc_key] = st.time(tok.encode, m.tok_params, images)
    parts = {"encode": shared[enc_key], "rollout": shared[key], "decode": None}
    if spec.cost == "latent":
        parts["cost"] = st.time(
            lambda p, g: costs.latent_cost(tok.fsq, p, g), x["predicted"], x["predicted"][0, -1]
        )
        return parts
    kwargs = {} if spec.tok_steps is None else {"steps": spec.tok_steps}
    frames = x["predicted"][:, -1]
    parts["decode"] = st.time(
        lambda p, f, k: tok.decode(p, f, k, **kwargs), m.tok_params, frames, x["key"]
    )
    images = jnp.zeros((b, 1, tok.image_size, tok.image_size, 3), jnp.uint8)
    metric = spec.agent_config().pixel_metric
    parts["cost"] = st.time(
        lambda i, g: jnp.mean(costs.pixel_cost(i, g, metric=metric), -1), images, x["goal"]
    )
    return parts


def xla_checks(m: Models, spec: PlanSpec, st: Settings, shared: dict) -> dict:
    """XLA's count of the loop-free pieces against the analytic one (`xla.check_nav`,
    `xla.check_tokenizer`): at the plan's batch (lowered only) and at batch 1 (compiled
    too, once per models: `shared` caches it)."""
    abstract = jax.eval_shape(lambda: m.wm_params)
    if "xla_batch1" not in shared:
        tok_abstract = jax.eval_shape(lambda: m.tok_params)
        shared["xla_batch1"] = {
            "batch1": xla.check_nav(m.wm, abstract, 1, compiled=st.xla_compiled),
            "tokenizer_batch1": xla.check_tokenizer(m.tok, tok_abstract, 1),
        }
    return {"rows": xla.check_nav(m.wm, abstract, spec.rows), **shared["xla_batch1"]}


def rollout_bytes(m: Models, spec: PlanSpec) -> dict[str, Any]:
    """XLA's bytes of the plan's rollouts (`xla.nav_bytes` at the plan's rows): one
    iteration, one frame's history K/V and conditioning ("history"), and per plan
    `rollout` = I x H x (S x iteration + history) with S the world model's unmasking steps
    (encode, decode and the cost are not in it)."""
    b = xla.nav_bytes(m.wm, jax.eval_shape(lambda: m.wm_params), spec.rows)
    steps = m.wm.config.num_decode_steps
    total = None
    if b["iteration"] is not None and b["history"] is not None:
        total = spec.iterations * spec.horizon * (steps * b["iteration"] + b["history"])
    return {**b, "steps": steps, "rollout": total}


def bench_plan(m: Models, spec: PlanSpec, st: Settings, shared: dict | None = None) -> dict:
    """One row: act timing, parts, FLOPs, floor, memory (module docstring)."""
    shared = {} if shared is None else shared
    row: dict[str, Any] = {**m.facts(), **spec.facts(), "error": None}
    row.update(act=None, parts=None, rest_ms=None, breakdown_skipped=None)
    cfg = spec.agent_config()
    f = flops_lib.plan(m.tok, m.wm, cfg, agents=spec.agents)
    row["flops"] = f.as_dict()
    try:
        x = inputs(m, spec, st.seed)
        agent = Agent(m.tok, m.tok_params, m.wm, m.wm_params, cfg, compiler_options=st.options)
        state = agent.init(x["obs"], x["goal"])
        fn, args = act_program(agent, state, x["obs"], x["key"], spec.agents)
        peak_before = timing.device_peak_bytes()
        compiled, info = timing.compile_program(fn, *args, options=st.options)
        row["act"] = {
            **timing.time_calls(lambda: compiled(*args), repeats=st.repeats, budget_s=st.budget_s),
            **info,
        }
        shared["act"] = {"compiled": compiled, "args": args}  # the last plan's (sweeps reuse it)
        peak = timing.device_peak_bytes()
        row["device_peak_bytes"] = peak if peak is not None and peak != peak_before else None
        row["device_peak_after"] = peak
        row["floor"] = _floor(f.total, row["act"], m.spec.dtype, st.ceiling)
        row["xla"] = xla_checks(m, spec, st, shared)
        if st.xla_compiled:
            row["bytes"] = rollout_bytes(m, spec)
            row["memory_floor"] = ceiling_lib.against_bandwidth(
                row["bytes"]["rollout"],
                row["act"]["median_ms"],
                ceiling_lib.ceiling_gbps(st.ceiling),
            )
        if st.breakdown_max_s <= 0:
            row["breakdown_skipped"] = "not asked"
            return row
        if row["act"]["median_ms"] > st.breakdown_max_s * 1e3:
            row["breakdown_skipped"] = f"act > --breakdown-max-s {st.breakdown_max_s}"
            return row
        parts = time_parts(m, spec, x, st, shared)
        row["parts"] = parts
        part_flops = {
            "encode": f.encode,
            "rollout": f.rollout / spec.iterations,
            "decode": f.decode / spec.iterations,
            "cost": 0.0,
        }
        row["parts_floor"] = {
            k: _floor(part_flops[k], t, m.spec.dtype, st.ceiling) for k, t in parts.items() if t
        }
        per_iteration = sum(
            parts[k]["median_ms"] for k in ("rollout", "decode", "cost") if parts[k]
        )
        row["rest_ms"] = (
            row["act"]["median_ms"] - spec.iterations * per_iteration - parts["encode"]["median_ms"]
        )
    except Exception as e:  # e.g. out of device memory: keep the sweep going
        row["error"] = error_row(e)["error"]
    return row


# -- the `planning` command -------------------------------------------------------------------


def error_row(e: Exception, **facts) -> dict[str, Any]:
    """The row of a configuration that failed before `bench_plan` (e.g. out of memory)."""
    return {"tokenizer": None, **facts, "error": f"{type(e).__name__}: {str(e)[:800]}"}


def settings_from_args(args, ceiling: dict | None) -> Settings:
    return Settings(
        repeats=args.repeats,
        budget_s=args.budget_s,
        options=timing.compiler_options(args.xla_backend_opt_level),
        ceiling=ceiling,
        breakdown_max_s=getattr(args, "breakdown_max_s", 0.0),
        xla_compiled=not args.no_xla_compiled,
        seed=args.seed,
    )


def plan_spec(args, models: ModelSpec, cost: str, **changes) -> PlanSpec:
    fields = (
        "parametrization",
        "population",
        "elites",
        "iterations",
        "rollouts",
        "horizon",
        "agents",
        "tok_steps",
    )
    spec = PlanSpec(models=models, cost=cost, **{k: getattr(args, k) for k in fields})
    return dataclasses.replace(spec, **changes)


def model_spec(args, size: str, tokens: int, head: str, **changes) -> ModelSpec:
    spec = ModelSpec(
        size=size,
        tokens=tokens,
        head=head,
        dtype=args.dtype,
        wm_steps=args.wm_steps,
        steps_cap=args.wm_steps_cap or None,
        tokenizer_preset=args.tokenizer_preset,
        attention=getattr(args, "attention", "xla"),
    )
    return dataclasses.replace(spec, **changes)


def measure_ceiling(args) -> dict | None:
    if args.ceiling_size == 0:
        return None
    c = ceiling_lib.ceilings(args.ceiling_size, repeats=args.repeats)
    print(
        f"matmul ceiling ({c['size']}^3): "
        + ", ".join(f"{k} {c[k]['tflops']:.1f} TFLOP/s" for k in ceiling_lib.PRECISIONS)
        + f"; memory {c['memory']['gbps']:.0f} GB/s",
        flush=True,
    )
    return c


def run(args) -> dict:
    """`wmplan bench planning`: the breakdown table, JSON and pictures (module docstring)."""
    from wmplan.bench import closed_loop, plots

    json_path, prefix = timing.output_paths(args.out, "planning")
    if args.closed_loop_episodes > 0:
        closed_loop.first_chunk(args)  # a bad --closed-loop-devices fails before any work
    report = {
        **timing.report_header(),
        "args": timing.arguments(args),
        "results": [],
        "closed_loop": None,
    }
    print(f"device: {report['device']} ({report['platform']}), jax {report['jax']}", flush=True)
    report["ceiling"] = ceiling = measure_ceiling(args)
    st = settings_from_args(args, ceiling)
    print(table.header(), flush=True)
    for size in args.presets:
        for tokens in args.tokens:
            for head in args.heads:
                mspec = model_spec(args, size, tokens, head)
                try:
                    m = build(mspec, args.seed)
                except Exception as e:  # e.g. out of device memory at init
                    for cost in args.costs:
                        row = error_row(e, size=size, tokens=tokens, head=head, cost=cost)
                        report["results"].append(row)
                        print(table.line(row), flush=True)
                    continue
                shared: dict = {}
                for cost in args.costs:
                    row = bench_plan(m, plan_spec(args, mspec, cost), st, shared)
                    report["results"].append(row)
                    print(table.line(row), flush=True)
                    timing.write_json(report, json_path)  # partial results survive a timeout
                del m, shared
                jax.clear_caches()
    if args.closed_loop_episodes > 0:
        spec = model_spec(
            args, args.closed_loop_preset, args.closed_loop_tokens, args.closed_loop_head
        )
        cfg = plan_spec(args, spec, args.closed_loop_cost)

        def progress(summary: dict) -> None:  # a run killed mid-way keeps its rate so far
            report["closed_loop"] = {**summary, "partial": True}
            timing.write_json(report, json_path)
            if summary["chunks"] == 0:
                print(f"closed loop: compiled + first chunk of {summary['chunk']} episodes in "
                      f"{summary['compile_s']:.1f} s", flush=True)  # fmt: skip
            else:
                print(f"closed loop: chunk {summary['chunks']}/{summary['planned_chunks']}, "
                      f"{summary['wall_s']:.1f} s, {summary['wall_s_per_chunk']:.2f} s a chunk",
                      flush=True)  # fmt: skip

        print(f"closed loop: {args.closed_loop_episodes} episodes, compiling", flush=True)
        c = closed_loop.bench_closed_loop(
            spec, args, cfg.agent_config(), st.options, progress, ceiling
        )
        report["closed_loop"] = {**c, "partial": False}
        fl, mf = c["floor"]["fraction"], c["memory_floor"]["fraction"]
        print(
            f"closed loop: {c['episodes_run']} episodes x {c['steps']} steps "
            f"({c['preset']}, {c['tokens']} tokens, {c['cost']}, chunk {c['chunk']}): "
            f"{c['wall_s']:.1f} s after compile ({c['compile_s']:.1f} s), "
            f"{c['episodes_per_s']:.1f} episodes/s, {c['acts_per_s']:.0f} acts/s, "
            f"{'-' if fl is None else f'{fl:.0%}'} of the matmul ceiling, "
            f"{'-' if mf is None else f'{mf:.0%}'} of the bandwidth (rollouts), "
            f"goal (1000 in <= 120 s): {c['meets_goal']}",
            flush=True,
        )
    if json_path:
        report["plots"] = plots.planning_plots(report, prefix, ate_json=args.ate_json)
        timing.write_json(report, json_path)
        print("wrote", json_path, *report["plots"], sep="\n  ")
    return report


def main(argv=None) -> dict:
    """`python -m benchmarks.planning` / `wmplan bench planning` with `argv`."""
    from wmplan.bench import cli

    return run(cli.parser("planning").parse_args(argv))
