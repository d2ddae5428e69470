"""Closed-loop planning throughput: E held-out nav episodes x T steps of MPC in MJX.

`mpc.make_closed_loop` with the `--closed-loop-*` agent, vmapped over a chunk of episodes per
jitted call (the chunk is halved on an out-of-memory error). The first chunk compiles (its
time, which includes one chunk's run, is `compile_s`); then all E episodes run as
ceil(E / chunk) calls, timed together: wall time, episodes/s and acts/s. No further chunk
starts after `--closed-loop-max-s` (then `stopped_early`, and the rate is over the chunks
that ran). `--closed-loop-devices k` splits every chunk over a k-device mesh
(`make_closed_loop(mesh=)`: each device runs chunk / k episodes, the same keys and metrics as
on one device), for the rate on several GPUs of one host. `progress(summary)`, if given, is
called after the compile and after every chunk with the summary so far (`planning.run`
prints it and rewrites the JSON, so a run killed mid-way keeps its per-chunk rate).
Memory grows linearly with the chunk: XLA's CPU memory
analysis of the `small` 8-token, T = 32 program puts its temporaries at ~1 GB an episode
with the full head ([240, 8, 64,000] f32 logits per unmasking iteration) and ~0.4 GB with
the factorised one, so the default chunk of 32 fits an 80 GB card with either.

Per chunk the record also holds the FLOPs of its T batched acts (`wmplan.bench.flops.plan`
with `agents` = the chunk) and, unless `--no-xla-compiled`, the bytes their rollouts move
(`planning.rollout_bytes` at chunk x N x M rows), each against the ceiling measured in the
same run (`floor`, `memory_floor`; environment steps and rendering are in neither count).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import jax
import numpy as np

from wmplan.bench import ceiling as ceiling_lib
from wmplan.bench import flops as flops_lib
from wmplan.bench.models import ModelSpec, build
from wmplan.bench.planning import PlanSpec, rollout_bytes
from wmplan.envs import registry as env_registry
from wmplan.planning import mpc
from wmplan.planning.agent import Agent
from wmplan.train.sharding import make_mesh

GOAL_EPISODES, GOAL_WALL_S = 1000, 120.0  # issue 5's "1,000 episodes in <= 2 minutes"


def is_oom(e: Exception) -> bool:
    text = str(e)
    return "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower()


def first_chunk(args) -> int:
    """The chunk the closed loop starts with; raises ValueError naming the flag unless
    `--closed-loop-devices` is a device count of this host that divides it."""
    chunk = max(1, min(args.closed_loop_chunk, args.closed_loop_episodes))
    devices = args.closed_loop_devices
    if not 1 <= devices <= jax.device_count() or chunk % devices:
        raise ValueError(
            f"--closed-loop-devices: expected 1..{jax.device_count()} (the devices here) that "
            f"divides the chunk of {chunk} episodes, got {devices}"
        )
    return chunk


def bench_closed_loop(
    spec: ModelSpec,
    args,
    agent_config,
    options,
    progress: Callable[[dict], None] | None = None,
    ceiling: dict | None = None,
) -> dict:
    """E episodes x T steps of closed-loop MPC on held-out nav layouts (module docstring)
    with the models of `spec` (`planning.model_spec` of the `--closed-loop-*` flags);
    `ceiling` (`wmplan.bench.ceiling.ceilings`) gives the floors."""
    m = build(spec, args.seed)
    agent = Agent(m.tok, m.tok_params, m.wm, m.wm_params, agent_config, compiler_options=options)
    env = env_registry.make("nav", image_size=agent.image_size, layout_split="heldout")
    episodes, steps = args.closed_loop_episodes, args.closed_loop_steps
    chunk, halved = first_chunk(args), []
    devices = args.closed_loop_devices
    mesh = make_mesh(devices) if devices > 1 else None
    k_compile, key = jax.random.split(jax.random.key(args.seed + 1))
    while True:
        run = mpc.make_closed_loop(
            env, agent, episodes=chunk, max_steps=steps, compiler_options=options, mesh=mesh
        )
        try:
            t0 = time.perf_counter()
            jax.block_until_ready(run(k_compile))
            compile_s = time.perf_counter() - t0
            break
        except Exception as e:
            if not is_oom(e) or chunk // 2 < devices or (chunk // 2) % devices:
                raise
            halved.append(chunk)
            chunk //= 2
    planned = -(-episodes // chunk)
    cfg = agent_config
    moved = None
    if not args.no_xla_compiled:
        sizes = ("population", "elites", "iterations", "rollouts", "horizon")
        plan = PlanSpec(spec, agents=chunk, **{k: getattr(cfg, k) for k in sizes})
        moved = rollout_bytes(m, plan)["rollout"]
    head = {
        "preset": spec.size,
        "tokenizer": m.kind,
        "tokens": spec.tokens,
        "head": spec.head,
        "dtype": spec.dtype,
        "cost": agent_config.cost,
        "population": agent_config.population,
        "rollouts": agent_config.rollouts,
        "horizon": agent_config.horizon,
        "episodes": episodes,
        "steps": steps,
        "chunk": chunk,
        "devices": devices,  # the chunk's episodes split over this many
        "planned_chunks": planned,
        "chunk_halved_from": halved,  # chunk sizes that ran out of memory
        "compile_s": compile_s,  # first chunk: compile + one chunk's run
        "flops_per_chunk": steps * flops_lib.plan(m.tok, m.wm, cfg, agents=chunk).total,
        "rollout_bytes_per_chunk": steps * moved if moved is not None else None,
        "ceiling_tflops": ceiling_lib.ceiling_tflops(ceiling, spec.dtype),  # None: unmeasured
        "ceiling_gbps": ceiling_lib.ceiling_gbps(ceiling),
    }
    if progress is not None:
        progress({**head, "chunks": 0})
    outs, t0 = [], time.perf_counter()
    for i in range(planned):
        outs.append(jax.block_until_ready(run(jax.random.fold_in(key, i))))
        wall = time.perf_counter() - t0
        if progress is not None and len(outs) < planned:
            progress(_summary(head, outs, wall, planned))
        if 0 < args.closed_loop_max_s < wall:
            break  # out of time: the rate so far is still a measurement
    return _summary(head, outs, time.perf_counter() - t0, planned)


def _summary(head: dict, outs: list, wall: float, planned: int) -> dict:
    """The closed-loop record after `len(outs)` chunks in `wall` seconds."""
    chunk, steps = head["chunk"], head["steps"]
    success = np.concatenate([np.asarray(o["success"]) for o in outs])
    nonfinite = np.concatenate([np.asarray(o["all_nonfinite"]) for o in outs])
    chunks = len(outs)
    run_episodes = chunks * chunk
    ms = wall / chunks * 1e3
    if run_episodes >= GOAL_EPISODES:
        meets_goal = wall <= GOAL_WALL_S
    else:  # stopped early after the goal's time: not met; too few episodes asked: unknown
        meets_goal = False if chunks < planned and wall > GOAL_WALL_S else None
    return {
        **head,
        "episodes_run": run_episodes,  # whole chunks: >= episodes unless stopped early
        "chunks": chunks,
        "stopped_early": chunks < planned,  # --closed-loop-max-s reached (or still running)
        "wall_s": wall,
        "wall_s_per_chunk": wall / chunks,
        "episodes_per_s": run_episodes / wall,
        "acts_per_s": run_episodes * steps / wall,
        "wall_s_per_1000_episodes": wall * GOAL_EPISODES / run_episodes,
        "meets_goal": meets_goal,  # the goal; None: fewer than 1,000 episodes asked
        "floor": ceiling_lib.against_floor(head["flops_per_chunk"], ms, head["ceiling_tflops"]),
        "memory_floor": ceiling_lib.against_bandwidth(
            head["rollout_bytes_per_chunk"], ms, head["ceiling_gbps"]
        ),
        "success_rate": float(success.mean()),  # random weights: not a planning result
        "all_nonfinite_steps": int(nonfinite.sum()),
    }
