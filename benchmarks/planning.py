"""Planning latency: one `Agent.act` (CEM over a nav world model) and closed-loop throughput.

For each world-model preset, token count, head and cost it builds an `Agent` from random
weights (`random_params`; speed does not depend on them) with the planner of CompACT Sec. H
/ NWM (default: CEM N = 80 candidates, K = 5 elites, I = 1 iteration, M = 3 rollouts each,
H = 8 steps, straight-line plans) and times (compile excluded and reported; median, min and
max over `--repeats` calls, each under `block_until_ready`):

* `act`: one `agent.act(state, obs, None, key)` at batch 1, the whole jitted MPC step
  (encode the observation, I x (sample, N*M rollouts, cost, refit), pick the action; the
  goal tokens are kept from `init`, as in closed loop);
* `rollout`: the world model's `rollout` alone at batch N*M over H steps, jitted, with one
  history window broadcast to the N*M rows inside the program, as `act` does (XLA may then
  share work on the history between rows; a materialised [N*M, tau, N] history measured
  slower on CPU);
* `decode` (pixel cost only): decoding the N*M final frames with the tokenizer, jitted;
* `rest` = act - rollout - decode: encoding, the pixel distance, the goal decode of the
  pixel cost (`act` decodes the goal tokens every call), CEM bookkeeping, launch overhead.

Tokenizers (of the world model's preset unless `--tokenizer-preset`: `paper` means the
paper's 256x256 tokenizers; `--tokenizer-preset small` pairs a paper-size world model with
the 64x64 nav tokenizers): 8 / 16 tokens use the CompACT tokenizer (`num_tokens`
override; FSQ 8,8,8,5,5,5 = 64,000 ids); 64 / 256 tokens the target tokenizer (FSQ 8,5,5,5 =
1,000 ids) with `grid` = sqrt(tokens), i.e. at the `small` preset's 64x64 images grid 8 for
64 tokens (patches of 8x8 pixels, one more downsampling level than the preset's grid 16) and
the preset's own grid 16 for 256. Where a preset fixes `channel_mult` (`paper`: 5 levels for
256 -> 16), a grid needing more levels repeats the last multiplier (grid 8 at 256x256:
(1, 1, 2, 2, 4, 4)). The world model is `world_models.registry.for_tokenizer("nav", preset,
tok, 3)`, so the token count and vocabulary follow the tokenizer; `--heads` sweeps the full
V-way softmax against the factorised per-FSQ-channel head.

A call slower than `--budget-s / --repeats` gets fewer repeats (at least 3): a probe call
estimates the time first, and every timing records its `repeats`. The breakdown is skipped
when one `act` takes longer than `--breakdown-max-s` ("where cheap"). A config that fails
(e.g. out of device memory) is recorded with its error and the sweep goes on.

Closed loop (`--closed-loop-episodes`, 0 skips it): `mpc.make_closed_loop` on held-out `nav`
layouts, E episodes x T steps with the `--closed-loop-preset` / `--closed-loop-tokens`
agent, vmapped over a chunk of `--closed-loop-chunk` episodes per jitted call (the chunk is
halved on an out-of-memory error). The first chunk compiles (its time, which includes one
chunk's run, is `compile_s`); then all E episodes run as ceil(E / chunk) calls, timed
together: wall time, episodes/s and acts/s. No further chunk starts after
`--closed-loop-max-s` (then `stopped_early`, and the rate is over the chunks that ran).
Memory grows linearly with the chunk: XLA's CPU memory analysis of the `small` 8-token,
T = 32 program puts its temporaries at ~1 GB an episode with the full head ([240, 8, 64,000]
f32 logits per unmasking iteration) and ~0.4 GB with the factorised one, so the default
chunk of 32 fits an 80 GB card with either.

    python -m benchmarks.planning --presets small paper --tokens 8 16 64 256 \
        --costs latent pixel --heads full factorized --repeats 20 \
        --closed-loop-episodes 1000 --out benchmarks/results/planning_h100.json
"""

from __future__ import annotations

import argparse
import math
import time

from wmplan import runtime

runtime.configure()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import report_header, time_fn, write_report  # noqa: E402
from wmplan.envs import registry as env_registry  # noqa: E402
from wmplan.planning import mpc  # noqa: E402
from wmplan.planning.agent import Agent, AgentConfig  # noqa: E402
from wmplan.tokenizers import registry as tok_registry  # noqa: E402
from wmplan.world_models import registry as wm_registry  # noqa: E402

COMPACT_MAX_TOKENS = 16  # 8 / 16: CompACT tokens; more: a target tokenizer's grid
MIN_REPEATS = 3
GOAL_EPISODES, GOAL_WALL_S = 1000, 120.0  # the "1,000 episodes in <= 2 minutes"


def tokenizer_spec(preset: str, tokens: int, dtype: str) -> tuple[str, dict]:
    """(kind, overrides) of the tokenizer with `tokens` tokens per image at `preset`."""
    if tokens <= COMPACT_MAX_TOKENS:
        return "compact", {"num_tokens": tokens, "dtype": dtype}
    grid = math.isqrt(tokens)
    if grid * grid != tokens:
        raise ValueError(f"--tokens {tokens}: target tokens must be a square grid (64, 256)")
    base = tok_registry.make_config("target", preset)
    overrides = {"grid": grid, "dtype": dtype}
    factor = base.image_size // grid
    if base.channel_mult is not None and factor >= 1 and factor & (factor - 1) == 0:
        levels = factor.bit_length()  # log2(image_size / grid) + 1
        mult = tuple(base.channel_mult[:levels])
        overrides["channel_mult"] = mult + (mult[-1],) * (levels - len(mult))
    return "target", overrides


def _n_params(tree) -> int:
    return int(sum(x.size for x in jax.tree.leaves(tree)))


def random_params(init, seed: int, *args, scale: float = 0.02):
    """N(0, scale^2) arrays of the shapes `init(*args)` returns, drawn on the host: no init
    program is compiled (seconds even at the paper sizes), and the world model's adaLN-Zero
    gates and zero-initialised head are non-zero, so every layer does real work."""
    rng = np.random.default_rng(seed)

    def leaf(s):
        if not jnp.issubdtype(s.dtype, jnp.floating):
            return jnp.zeros(s.shape, s.dtype)
        return jnp.asarray((scale * rng.standard_normal(s.shape, np.float32)).astype(s.dtype))

    return jax.tree.map(leaf, jax.eval_shape(init, *args))


def build(preset: str, tokens: int, head: str, dtype: str, tok_preset: str | None, seed: int):
    """(tokenizer kind, tokenizer, its params, world model, its params), random weights."""
    kind, overrides = tokenizer_spec(tok_preset or preset, tokens, dtype)
    tok = tok_registry.make_tokenizer(kind, tok_preset or preset, **overrides)
    wm = wm_registry.for_tokenizer("nav", preset, tok, 3, head=head, dtype=dtype)
    images = jnp.zeros((1, tok.image_size, tok.image_size, 3), jnp.uint8)
    tok_params = random_params(tok.init, seed, jax.random.key(seed), images)
    wm_params = random_params(wm.init, seed + 1, jax.random.key(seed))
    return kind, tok, tok_params, wm, wm_params


def _skip_first(fn):
    """`fn`, except that the first call returns None at once: `time_fn`'s compile call,
    needless after a probe has compiled and warmed `fn`."""
    calls = []

    def wrapped(*args):
        if not calls:
            calls.append(1)
            return None
        return fn(*args)

    return wrapped


def _timed(fn, *args, repeats: int, budget_s: float) -> dict:
    """`time_fn` in ms; fewer repeats (>= MIN_REPEATS) when `repeats` calls would exceed
    `budget_s` (estimated from a probe call, which also gives the compile time)."""
    if budget_s > 0:
        probe = time_fn(fn, *args, repeats=1)
        n = repeats
        if probe["median_s"] * repeats > budget_s:
            n = min(repeats, max(MIN_REPEATS, int(budget_s / probe["median_s"])))
        t = time_fn(_skip_first(fn), *args, repeats=n)
        t["compile_s"] = probe["compile_s"]
    else:
        n, t = repeats, time_fn(fn, *args, repeats=repeats)
    return {
        "median_ms": t["median_s"] * 1e3,
        "min_ms": t["min_s"] * 1e3,
        "max_ms": t["max_s"] * 1e3,
        "compile_s": t["compile_s"],
        "repeats": n,
    }


def agent_config(args, cost: str) -> AgentConfig:
    return AgentConfig(
        parametrization=args.parametrization,
        horizon=args.horizon,
        population=args.population,
        elites=args.elites,
        iterations=args.iterations,
        rollouts=args.rollouts,
        cost=cost,
    )


def bench_group(args, preset: str, tokens: int, head: str, options):
    """Yields the rows of one (preset, tokens, head) for every cost; the rollout is timed once."""
    base = {"preset": preset, "tokens": tokens, "head": head, "tokenizer": None}
    try:
        kind, tok, tok_params, wm, wm_params = build(
            preset, tokens, head, args.dtype, args.tokenizer_preset, args.seed
        )
    except Exception as e:  # e.g. out of device memory at init
        for cost in args.costs:
            yield {**base, "cost": cost, "error": f"{type(e).__name__}: {str(e)[:800]}"}
        return
    rng = np.random.default_rng(args.seed)
    size = tok.image_size
    obs, goal = rng.integers(0, 256, (2, size, size, 3), dtype=np.uint8)
    key = jax.random.key(args.seed)
    b = args.population * args.rollouts
    history = jnp.asarray(rng.integers(0, wm.vocab_size, (wm.context, tokens)), jnp.int32)
    bound = np.asarray(AgentConfig().max_step, np.float32)
    actions = jnp.asarray(rng.uniform(-bound, bound, (b, args.horizon, 3)), jnp.float32)
    frames = jnp.asarray(rng.integers(0, tok.vocab_size, (b, tokens)), jnp.int32)

    def rollout(params, history, actions, key):  # as in `act`: one history, broadcast
        return wm.rollout(params, jnp.broadcast_to(history, (b, *history.shape)), actions, key)

    rollout = jax.jit(rollout, compiler_options=options)
    decode = jax.jit(tok.decode, compiler_options=options)
    common = {
        "preset": preset,
        "tokenizer_preset": args.tokenizer_preset or preset,
        "tokenizer": kind,
        "tokens": tokens,
        "vocab_size": int(tok.vocab_size),
        "image_size": int(size),
        "head": head,
        "dtype": args.dtype,
        "parametrization": args.parametrization,
        "population": args.population,
        "elites": args.elites,
        "iterations": args.iterations,
        "rollouts": args.rollouts,
        "horizon": args.horizon,
        "wm_decode_steps": int(wm.config.num_decode_steps),
        "tok_decode_steps": getattr(tok.config, "decode_steps", None),  # None: one pass
        "wm_params": _n_params(wm_params),
        "tok_params": _n_params(tok_params),
    }
    rollout_t = None
    for cost in args.costs:
        row = {**common, "cost": cost, "act": None, "rollout": None, "decode": None}
        row["rest_ms"] = row["breakdown_skipped"] = row["error"] = None
        try:
            agent = Agent(
                tok, tok_params, wm, wm_params, agent_config(args, cost), compiler_options=options
            )
            state = agent.init(obs, goal)
            row["act"] = _timed(
                agent.act, state, obs, None, key, repeats=args.repeats, budget_s=args.budget_s
            )
            if row["act"]["median_ms"] > args.breakdown_max_s * 1e3:
                row["breakdown_skipped"] = f"act > --breakdown-max-s {args.breakdown_max_s}"
            else:
                if rollout_t is None:
                    rollout_t = _timed(
                        rollout, wm_params, history, actions, key,
                        repeats=args.repeats, budget_s=args.budget_s,
                    )  # fmt: skip
                row["rollout"] = {**rollout_t, "batch": b}
                rest = row["act"]["median_ms"] - rollout_t["median_ms"]
                if cost == "pixel":
                    dec = _timed(
                        decode, tok_params, frames, key,
                        repeats=args.repeats, budget_s=args.budget_s,
                    )  # fmt: skip
                    row["decode"] = {**dec, "batch": b}
                    rest -= dec["median_ms"]
                row["rest_ms"] = rest
        except Exception as e:  # e.g. out of device memory: keep the sweep going
            row["error"] = f"{type(e).__name__}: {str(e)[:800]}"
        yield row


def _is_oom(e: Exception) -> bool:
    text = str(e)
    return "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower()


def bench_closed_loop(args, options) -> dict:
    """E episodes x T steps of closed-loop MPC on held-out nav layouts (module docstring)."""
    preset, tokens = args.closed_loop_preset, args.closed_loop_tokens
    kind, tok, tok_params, wm, wm_params = build(
        preset, tokens, args.closed_loop_head, args.dtype, args.tokenizer_preset, args.seed
    )
    config = agent_config(args, args.closed_loop_cost)
    agent = Agent(tok, tok_params, wm, wm_params, config, compiler_options=options)
    env = env_registry.make("nav", image_size=agent.image_size, layout_split="heldout")
    episodes, steps = args.closed_loop_episodes, args.closed_loop_steps
    chunk, halved = max(1, min(args.closed_loop_chunk, episodes)), []
    k_compile, key = jax.random.split(jax.random.key(args.seed + 1))
    while True:
        run = mpc.make_closed_loop(
            env, agent, episodes=chunk, max_steps=steps, compiler_options=options
        )
        try:
            t0 = time.perf_counter()
            jax.block_until_ready(run(k_compile))
            compile_s = time.perf_counter() - t0
            break
        except Exception as e:
            if not _is_oom(e) or chunk == 1:
                raise
            halved.append(chunk)
            chunk //= 2
    planned = -(-episodes // chunk)
    outs, t0 = [], time.perf_counter()
    for i in range(planned):
        outs.append(jax.block_until_ready(run(jax.random.fold_in(key, i))))
        if 0 < args.closed_loop_max_s < time.perf_counter() - t0:
            break  # out of time: the rate so far is still a measurement
    wall = time.perf_counter() - t0
    success = np.concatenate([np.asarray(o["success"]) for o in outs])
    nonfinite = np.concatenate([np.asarray(o["all_nonfinite"]) for o in outs])
    chunks = len(outs)
    run_episodes = chunks * chunk
    if run_episodes >= GOAL_EPISODES:
        meets_goal = wall <= GOAL_WALL_S
    else:  # stopped early after the goal's time: not met; too few episodes asked: unknown
        meets_goal = False if chunks < planned and wall > GOAL_WALL_S else None
    return {
        "preset": preset,
        "tokenizer": kind,
        "tokens": tokens,
        "head": args.closed_loop_head,
        "cost": args.closed_loop_cost,
        "population": config.population,
        "rollouts": config.rollouts,
        "horizon": config.horizon,
        "episodes": episodes,
        "episodes_run": run_episodes,  # whole chunks: >= episodes unless stopped early
        "steps": steps,
        "chunk": chunk,
        "chunks": chunks,
        "stopped_early": chunks < planned,  # --closed-loop-max-s reached
        "chunk_halved_from": halved,  # chunk sizes that ran out of memory
        "compile_s": compile_s,  # first chunk: compile + one chunk's run
        "wall_s": wall,
        "episodes_per_s": run_episodes / wall,
        "acts_per_s": run_episodes * steps / wall,
        "wall_s_per_1000_episodes": wall * GOAL_EPISODES / run_episodes,
        "meets_goal": meets_goal,  # the goal; None: fewer than 1,000 episodes asked
        "success_rate": float(success.mean()),  # random weights: not a planning result
        "all_nonfinite_steps": int(nonfinite.sum()),
    }


def _fmt(t: dict | None, key: str = "median_ms") -> str:
    return f"{t[key]:10.2f}" if t else f"{'-':>10s}"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="*", default=["small"], help="world-model presets")
    p.add_argument("--tokenizer-preset", default=None, help="default: the world model's")
    p.add_argument("--tokens", nargs="+", type=int, default=[8, 16, 64, 256])
    p.add_argument("--costs", nargs="+", choices=["latent", "pixel"], default=["latent", "pixel"])
    p.add_argument("--heads", nargs="+", choices=["full", "factorized"], default=["full"])
    p.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32")
    p.add_argument("--parametrization", default="straight_line")
    p.add_argument("--population", type=int, default=80)
    p.add_argument("--elites", type=int, default=5)
    p.add_argument("--iterations", type=int, default=1)
    p.add_argument("--rollouts", type=int, default=3)
    p.add_argument("--horizon", type=int, default=8)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--budget-s", type=float, default=120.0, help="per timing; 0: no limit")
    p.add_argument("--breakdown-max-s", type=float, default=5.0)
    p.add_argument("--closed-loop-episodes", type=int, default=1000, help="0 skips")
    p.add_argument("--closed-loop-steps", type=int, default=32)
    p.add_argument("--closed-loop-chunk", type=int, default=32, help="episodes per call")
    p.add_argument(
        "--closed-loop-max-s", type=float, default=300.0, help="stop after this; 0: no limit"
    )
    p.add_argument("--closed-loop-preset", default="small")
    p.add_argument("--closed-loop-tokens", type=int, default=8)
    p.add_argument("--closed-loop-head", choices=["full", "factorized"], default="full")
    p.add_argument("--closed-loop-cost", choices=["latent", "pixel"], default="latent")
    p.add_argument(
        "--xla-backend-opt-level",
        type=int,
        default=None,
        help="lower XLA's backend optimisation (CPU smoke tests; timings not representative)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    options = None
    if args.xla_backend_opt_level is not None:
        options = {"xla_backend_optimization_level": args.xla_backend_opt_level}

    report = {**report_header(), "args": vars(args), "results": [], "closed_loop": None}
    print(f"device: {report['device']}, jax {report['jax']}")
    print(f"{'preset':6s} {'tok':>4s} {'kind':7s} {'head':10s} {'cost':6s} {'act ms':>10s} "
          f"{'min':>10s} {'max':>10s} {'rollout':>10s} {'decode':>10s} {'rest':>10s} "
          f"{'compile s':>9s} {'WM params':>10s}")  # fmt: skip
    for preset in args.presets:
        for tokens in args.tokens:
            for head in args.heads:
                for r in bench_group(args, preset, tokens, head, options):
                    report["results"].append(r)
                    kind = str(r["tokenizer"])
                    lead = f"{preset:6s} {tokens:4d} {kind:7s} {head:10s} {r['cost']:6s}"
                    if r["error"]:
                        print(f"{lead} error: {r['error'][:200]}", flush=True)
                    else:
                        rest = f"{r['rest_ms']:10.2f}" if r["rest_ms"] is not None else "-"
                        print(
                            f"{lead} {_fmt(r['act'])} {_fmt(r['act'], 'min_ms')} "
                            f"{_fmt(r['act'], 'max_ms')} {_fmt(r['rollout'])} "
                            f"{_fmt(r['decode'])} {rest:>10s} {r['act']['compile_s']:9.1f} "
                            f"{r['wm_params'] / 1e6:9.1f}M",
                            flush=True,
                        )
                    write_report(report, args.out)  # partial results survive a timeout
            jax.clear_caches()  # drop this group's executables before the next one

    if args.closed_loop_episodes > 0:
        c = bench_closed_loop(args, options)
        report["closed_loop"] = c
        print(
            f"closed loop: {c['episodes_run']} episodes x {c['steps']} steps "
            f"({c['preset']}, {c['tokens']} tokens, {c['cost']}, chunk {c['chunk']}): "
            f"{c['wall_s']:.1f} s after compile ({c['compile_s']:.1f} s), "
            f"{c['episodes_per_s']:.1f} episodes/s, {c['acts_per_s']:.0f} acts/s, "
            f"goal (1000 in <= 120 s): {c['meets_goal']}",
            flush=True,
        )
        write_report(report, args.out)
    return report


if __name__ == "__main__":
    main()
