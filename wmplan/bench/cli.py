"""Arguments of `wmplan bench planning | sweep | train | ceiling | report` (argparse only:
no JAX import here, so the `wmplan` parser is built before `runtime.configure()` sets XLA
flags).

Every subcommand takes `--out DIR` (JSON and PNGs are written there; a path ending in .json
names the JSON itself, the pictures go beside it) and `--repeats`; `run(args)` dispatches.
"""

from __future__ import annotations

import argparse

SWEEP_DEFAULTS: dict[str, list] = {
    "population": [20, 40, 80, 160, 320, 640],
    "rollouts": [1, 2, 3, 5, 8],
    "horizon": [2, 4, 8, 16],
    "wm_steps": [1, 2, 4, 8, 16],
    "size": ["small", "paper", "scaled"],
    "agents": [1, 4, 16, 64],
    "precision": ["float32", "bfloat16"],
}


def _common(p: argparse.ArgumentParser, *, out_default: str) -> None:
    p.add_argument("--out", default=out_default, help="folder for JSON + PNGs (or FILE.json)")
    p.add_argument("--repeats", type=int, default=20, help="timed calls (after a warm-up)")
    p.add_argument(
        "--budget-s",
        type=float,
        default=120.0,
        help="per timing: fewer repeats (>= 3) past this; 0: no limit",
    )
    p.add_argument(
        "--ceiling-size",
        type=int,
        default=None,
        help="matmul ceiling side (default 8192 on GPU, 1024 on CPU); 0 skips it",
    )
    p.add_argument(
        "--xla-backend-opt-level",
        type=int,
        default=None,
        help="lower XLA's backend optimisation (CPU smoke tests; not for timings)",
    )
    p.add_argument("--seed", type=int, default=0)


def _plan(p: argparse.ArgumentParser, *, sizes_nargs: str) -> None:
    """The plan being timed: models and planner (CompACT Sec. H / NWM defaults)."""
    p.add_argument(
        "--preset",
        "--presets",
        dest="presets",
        nargs=sizes_nargs,
        default=["small"],
        help="world-model sizes: tiny small paper scaled",
    )
    p.add_argument("--tokenizer-preset", default=None, help="default: the size's")
    p.add_argument("--tokens", nargs="+", type=int, default=[8, 16, 64, 256])
    p.add_argument("--heads", nargs="+", choices=["full", "factorized"], default=["full"])
    p.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32")
    p.add_argument(
        "--attention",
        choices=["xla", "cudnn"],
        default="xla",
        help="the world model's attention kernels (cudnn: NVIDIA GPUs, needs --dtype bfloat16)",
    )
    p.add_argument("--costs", nargs="+", choices=["latent", "pixel"], default=["latent", "pixel"])
    p.add_argument("--parametrization", default="straight_line")
    p.add_argument("--population", type=int, default=80)
    p.add_argument("--elites", type=int, default=5)
    p.add_argument("--iterations", type=int, default=1)
    p.add_argument("--rollouts", type=int, default=3)
    p.add_argument("--horizon", type=int, default=8)
    p.add_argument("--agents", type=int, default=1, help="agents planning at once (vmap)")
    p.add_argument(
        "--wm-steps",
        type=int,
        default=None,
        help="world-model unmasking steps a frame (default N // 2, capped)",
    )
    p.add_argument(
        "--wm-steps-cap",
        type=int,
        default=16,
        help="cap on the default steps, as compact_nav's max_wm_decode_steps; 0: none",
    )
    p.add_argument(
        "--tok-steps",
        type=int,
        default=None,
        help="CompACT decoding steps for the pixel cost (default: the tokenizer's)",
    )
    p.add_argument(
        "--no-xla-compiled",
        action="store_true",
        help="skip compiling the batch-1 pieces for XLA's compiled FLOP count",
    )


def add_planning(p: argparse.ArgumentParser) -> None:
    _plan(p, sizes_nargs="*")
    _common(p, out_default="runs/bench/planning")
    p.add_argument(
        "--breakdown-max-s",
        type=float,
        default=30.0,
        help="time the rollout / decode / cost parts only when one act is faster",
    )
    p.add_argument(
        "--ate-json",
        default=None,
        help="planning quality for the Fig. 8 bubble plot: a planning_summary.json "
        "(rows with tokenizer, num_tokens, ate) or a list of such rows",
    )
    p.add_argument("--closed-loop-episodes", type=int, default=0, help="0 skips the closed loop")
    p.add_argument("--closed-loop-steps", type=int, default=32)
    p.add_argument("--closed-loop-chunk", type=int, default=32, help="episodes per call")
    p.add_argument(
        "--closed-loop-devices",
        type=int,
        default=1,
        help="split each chunk's episodes over this many devices (a mesh; the chunk must be "
        "a multiple of it)",
    )
    p.add_argument(
        "--closed-loop-max-s",
        type=float,
        default=300.0,
        help="start no chunk after this; 0: no limit",
    )
    p.add_argument("--closed-loop-preset", default="small")
    p.add_argument("--closed-loop-tokens", type=int, default=8)
    p.add_argument("--closed-loop-head", choices=["full", "factorized"], default="full")
    p.add_argument("--closed-loop-cost", choices=["latent", "pixel"], default="latent")


def add_sweep(p: argparse.ArgumentParser) -> None:
    _plan(p, sizes_nargs="+")
    _common(p, out_default="runs/bench/sweeps")
    p.set_defaults(tokens=[16], costs=["latent"])
    p.add_argument(
        "--sweeps",
        nargs="+",
        choices=sorted(SWEEP_DEFAULTS),
        default=["population"],
        help="what to sweep (one plot each)",
    )
    p.add_argument(
        "--values",
        nargs="+",
        default=None,
        help="values of a single sweep (default: its list in wmplan.bench.cli)",
    )
    p.add_argument(
        "--agreement-keys",
        type=int,
        default=8,
        help="precision sweep: keys over which bf16 plans are compared with f32",
    )
    p.add_argument(
        "--wm-run",
        default=None,
        help="precision sweep: a trained world-model run (else random weights)",
    )


def add_train(p: argparse.ArgumentParser) -> None:
    _common(p, out_default="runs/bench/train")
    p.add_argument(
        "--what",
        nargs="+",
        default=["target", "compact", "world-model"],
        choices=["target", "compact", "world-model"],
    )
    p.add_argument(
        "--preset",
        "--presets",
        dest="presets",
        nargs="+",
        default=["small"],
        help="sizes (world model: tiny small paper scaled; tokenizers: the preset)",
    )
    p.add_argument("--tokens", nargs="+", type=int, default=[16])
    p.add_argument("--heads", nargs="+", choices=["full", "factorized"], default=["full"])
    p.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32")
    p.add_argument(
        "--attention",
        choices=["xla", "cudnn"],
        default="xla",
        help="attention kernels of the compact tokenizer and the world model (cudnn: NVIDIA "
        "GPUs, needs --dtype bfloat16)",
    )
    p.add_argument("--batch-size", type=int, default=64)


def add_ceiling(p: argparse.ArgumentParser) -> None:
    _common(p, out_default="runs/bench/ceiling")


def add_report(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="+", help="planning JSON files of `bench planning` runs")
    p.add_argument("--out", default="runs/bench/report", help="folder (or FILE.json)")
    p.add_argument("--ate-json", default=None, help="as for `bench planning`")
    p.add_argument("--allow-mixed", action="store_true", help="merge runs of other devices")


def add_parsers(bench: argparse.ArgumentParser) -> None:
    """Adds the bench subcommands to the `wmplan bench` parser."""
    sub = bench.add_subparsers(dest="bench", required=True)
    for name, add, text in (
        ("planning", add_planning, "plan latency breakdown (CompACT Fig. 1), FLOPs, floor, memory"),
        (
            "sweep",
            add_sweep,
            "latency vs population, rollouts, horizon, steps, size, agents, dtype",
        ),
        ("train", add_train, "training throughput of the tokenizers and world models"),
        ("ceiling", add_ceiling, "the measured bf16 / f32 matmul ceiling, memory bandwidth"),
        ("report", add_report, "merge planning JSONs of several runs: one table, JSON, plots"),
    ):
        add(sub.add_parser(name, help=text, description=text))


def run(args: argparse.Namespace) -> int:
    """Runs the parsed `wmplan bench` subcommand."""
    if args.bench == "planning":
        from wmplan.bench import planning

        planning.run(args)
    elif args.bench == "sweep":
        from wmplan.bench import sweeps

        sweeps.run(args)
    elif args.bench == "train":
        from wmplan.bench import training

        training.run(args)
    elif args.bench == "report":
        from wmplan.bench import report

        report.run(args)
    else:
        from wmplan.bench import ceiling

        ceiling.run(args)
    return 0


def parser(name: str) -> argparse.ArgumentParser:
    """A stand-alone parser of one subcommand (for `python -m benchmarks.planning`)."""
    p = argparse.ArgumentParser(prog=f"wmplan bench {name}")
    adders = {"planning": add_planning, "sweep": add_sweep, "train": add_train,
              "ceiling": add_ceiling, "report": add_report}  # fmt: skip
    adders[name](p)
    p.set_defaults(bench=name)
    return p
