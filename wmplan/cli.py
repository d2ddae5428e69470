"""The `wmplan` command: collect, import, show, tasks, train, eval, quickstart.

Thin by design: it parses arguments and calls library functions.
"""

from __future__ import annotations

import argparse
import functools
import pathlib
import sys
from typing import Any

from wmplan.config import parse_key_values


def _setup_jax() -> None:
    from wmplan import runtime

    runtime.configure()


def _parse_overrides(items: list[str]) -> dict[str, Any]:
    try:
        return parse_key_values(items, "--set")
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None


def _cmd_tasks(args) -> int:
    from wmplan.envs import registry

    for name in registry.ALL_TASKS:
        env = registry.make(name)
        spec = {k: f"{v.dtype}{list(v.shape)}" for k, v in env.observation_spec().items()}
        print(f"{name:12s} action_size={env.action_size} dt={env.dt:.3f}s obs={spec}")
    return 0


def _add_token_training_flags(p: argparse.ArgumentParser, *, batch_size: int, example: str):
    """The flags of the trainers that run on a tokenizer's tokens (world model, IDM)."""
    p.add_argument("--tokenizer", required=True, help="run directory of a trained tokenizer")
    p.add_argument("--data", required=True, help="dataset directory (encoded to tokens once)")
    p.add_argument("--out", required=True, help="run directory (resumes if it exists)")
    p.add_argument("--preset", default="small", choices=["tiny", "small", "paper"])
    p.add_argument("--steps", type=int, default=10_000)
    p.add_argument("--batch-size", type=int, default=batch_size)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--frame-skip", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log-every", type=int, default=100)
    p.add_argument("--ckpt-every", type=int, default=1000)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=f"override {example}",
    )
    p.add_argument("--no-progress", action="store_true")
    _add_parallel_flags(p, training=True)


def _add_parallel_flags(parser: argparse.ArgumentParser, *, training: bool) -> None:
    """Flags for several devices and hosts (docs/scaling.md); without them nothing changes."""
    g = parser.add_argument_group("devices and hosts (docs/scaling.md)")
    scope = "every device of every host" if training else "this host's devices"
    g.add_argument(
        "--data-parallel",
        action="store_true",
        help=f"split each {'batch' if training else 'shard of episodes'} over {scope}",
    )
    g.add_argument(
        "--devices",
        type=int,
        default=None,
        metavar="N",
        help="data parallel over the first N devices only (implies --data-parallel)",
    )
    if training:
        g.add_argument(
            "--fsdp",
            action="store_true",
            help="also split large parameters and their optimizer state over the devices "
            "(implies --data-parallel)",
        )
    g.add_argument(
        "--distributed",
        action="store_true",
        help="join the JAX distributed runtime, letting JAX detect the cluster (SLURM, Open "
        "MPI) for whatever the three flags below and $JAX_* leave open",
    )
    g.add_argument(
        "--coordinator", metavar="HOST:PORT", help="process 0's address ($JAX_COORDINATOR_ADDRESS)"
    )
    g.add_argument("--num-processes", type=int, help="processes, one per host ($JAX_NUM_PROCESSES)")
    g.add_argument("--process-id", type=int, help="this process's index ($JAX_PROCESS_ID)")
    g.add_argument(
        "--local-device-ids",
        metavar="I,J,...",
        help="local devices this process uses (default all; under SLURM / Open MPI JAX "
        "gives each process one GPU unless this is set)",
    )


def _parallel_setup(args, *, local: bool):
    """Joins the distributed runtime (if asked or configured) and returns the mesh (or None).

    Training (`local=False`) on several processes is always data parallel over every
    process's devices; collection (`local=True`) uses this process's devices only.
    """
    from wmplan.train import sharding

    ids = None
    if args.local_device_ids:
        try:
            ids = [int(i) for i in args.local_device_ids.split(",")]
        except ValueError:
            raise ValueError(
                f"--local-device-ids: expected comma-separated ints, got {args.local_device_ids!r}"
            ) from None
    _, processes = sharding.initialize_distributed(
        args.coordinator,
        args.num_processes,
        args.process_id,
        local_device_ids=ids,
        auto_detect=args.distributed,
    )
    wanted = args.data_parallel or args.devices is not None or getattr(args, "fsdp", False)
    if not wanted and (local or processes == 1):
        return None
    if args.devices is not None and args.devices < 1:
        raise ValueError(f"--devices: expected an int >= 1, got {args.devices}")
    return (sharding.local_mesh if local else sharding.make_mesh)(args.devices)


def _primary() -> bool:
    import jax

    return jax.process_index() == 0


def _cmd_collect(args) -> int:
    mesh = _parallel_setup(args, local=True)
    from wmplan.data.collect import collect

    ds = collect(
        args.task,
        episodes=args.episodes,
        steps=args.steps,
        out=args.out,
        seed=args.seed,
        episodes_per_shard=args.episodes_per_shard,
        env_overrides=_parse_overrides(args.set),
        progress=not args.no_progress,
        mesh=mesh,
    )
    if not _primary():
        return 0
    print(f"wrote {ds.num_episodes} episodes ({ds.num_frames} frames) to {args.out}")
    if args.preview:
        from wmplan.data.preview import save_dataset_preview

        print("preview:", save_dataset_preview(ds, args.preview))
    return 0


def _cmd_import(args) -> int:
    from wmplan.data.importers.nwm import import_nwm

    ds = import_nwm(
        args.src,
        args.out,
        dataset=args.dataset,
        image_size=(args.image_size, args.image_size),
        waypoint_spacing=args.waypoint_spacing,
        episodes_per_shard=args.episodes_per_shard,
        progress=not args.no_progress,
    )
    print(f"imported {ds.num_episodes} trajectories ({ds.num_frames} frames) to {args.out}")
    return 0


def _cmd_show(args) -> int:
    from wmplan.data.format import Dataset
    from wmplan.data.preview import save_dataset_preview

    ds = Dataset(args.dataset)
    print(ds)
    path = save_dataset_preview(ds, args.out, num_episodes=args.episodes, num_frames=args.frames)
    print("wrote", path)
    return 0


def _cmd_train_tokenizer(args) -> int:
    mesh = _parallel_setup(args, local=False)
    from wmplan.train.tokenizer import TokenizerRun, train_tokenizer

    overrides = _parse_overrides(args.set)
    if args.kind == "compact":
        overrides.setdefault("num_tokens", args.tokens)
    run = TokenizerRun(
        kind=args.kind,
        preset=args.preset,
        overrides=tuple(sorted(overrides.items())),
        target_run=args.target,
        batch_size=args.batch_size,
        steps=args.steps,
        lr=args.lr,
        seed=args.seed,
        log_every=args.log_every,
        ckpt_every=args.ckpt_every,
    )
    _, _, history = train_tokenizer(
        args.data,
        args.out,
        run,
        progress=not args.no_progress,
        mesh=mesh,
        fsdp=args.fsdp,
    )
    _print_trained(f"{args.kind} tokenizer", history)
    return 0


def _print_trained(what: str, history: list) -> None:
    if not _primary():
        return
    last = history[-1] if history else {}
    shown = {k: round(v, 4) for k, v in last.items() if isinstance(v, float)}
    print(f"trained {what} to step {last.get('step')}: {shown}")


def _cmd_eval_tokenizer(args) -> int:
    from wmplan.eval.tokenizer import evaluate_tokenizers

    report = evaluate_tokenizers(
        args.runs, args.data, args.out, num_frames=args.frames, steps=args.steps
    )
    print(
        f"{'kind':8s} {'tokens':>6s} {'bits':>6s} {'PSNR':>6s} {'SSIM':>6s} {'tgt acc':>7s} "
        f"{'stable':>6s}"
    )
    for m in report["results"]:
        acc = m.get("target_token_accuracy", float("nan"))
        stable = m.get("consecutive_token_agreement", float("nan"))
        print(
            f"{m['kind']:8s} {m['num_tokens']:6d} {m['bits_per_frame']:6.0f} "
            f"{m['psnr']:6.2f} {m['ssim']:6.3f} {acc:7.3f} {stable:6.3f}"
        )
    print("stable: tokens unchanged between consecutive frames of an episode")
    print("wrote", pathlib.Path(args.out) / "tokenizer_eval.json")
    return 0


def _train_on_tokens(args, mesh, what: str, make_run, train) -> int:
    """`train world-model` / `train idm`: the run from the shared flags (`make_run(**fields)`),
    trained with `train(tokenizer, data, out, run, ...)` on `mesh`."""
    run = make_run(
        preset=args.preset,
        overrides=tuple(sorted(_parse_overrides(args.set).items())),
        batch_size=args.batch_size,
        steps=args.steps,
        lr=args.lr,
        frame_skip=args.frame_skip,
        seed=args.seed,
        log_every=args.log_every,
        ckpt_every=args.ckpt_every,
    )
    _, _, history = train(
        args.tokenizer,
        args.data,
        args.out,
        run,
        progress=not args.no_progress,
        mesh=mesh,
        fsdp=args.fsdp,
    )
    _print_trained(what, history)
    return 0


def _cmd_train_world_model(args) -> int:
    mesh = _parallel_setup(args, local=False)  # before the trainers import anything
    from wmplan.train.world_model import WorldModelRun, train_world_model

    make_run = functools.partial(WorldModelRun, kind=args.kind)
    return _train_on_tokens(args, mesh, f"{args.kind} world model", make_run, train_world_model)


def _cmd_train_idm(args) -> int:
    mesh = _parallel_setup(args, local=False)
    from wmplan.train.idm import IDMRun, train_idm

    return _train_on_tokens(args, mesh, "IDM", IDMRun, train_idm)


def _cmd_eval_world_model(args) -> int:
    from wmplan.eval.world_model import evaluate_world_models

    report = evaluate_world_models(
        args.runs,
        args.data,
        args.out,
        horizon=args.horizon,
        num_windows=args.windows,
        decode_steps=args.steps,
    )
    print(f"{'kind':6s} {'tokens':>6s} {'1-step acc':>10s} {'1-step dist':>11s}  rollout PSNR/step")
    for m in report["results"]:
        curve = " ".join(f"{x:5.1f}" for x in m["rollout_psnr"])
        print(
            f"{m['kind']:6s} {m['num_tokens']:6d} {m['one_step_token_accuracy']:10.3f} "
            f"{m['one_step_code_distance']:11.3f}  {curve}"
        )
    print("wrote", pathlib.Path(args.out) / "world_model_eval.json")
    return 0


def _cmd_eval_idm(args) -> int:
    import json

    from wmplan.bench import timing
    from wmplan.train.idm import evaluate_idm

    rows = []
    print(f"{'run':40s} {'tokens':>6s} {'pairs':>6s} {'L1':>8s} {'R2':>7s}")
    for run in args.runs:
        metrics = evaluate_idm(  # checks the run first: "run_dir: no config.json in ..."
            run, args.data, steps=args.steps, batch_size=args.batch_size, seed=args.seed
        )
        config = json.loads((pathlib.Path(run) / "config.json").read_text())
        row = {
            "run": str(run),
            "tokenizer_run": config["tokenizer_run"],
            "num_tokens": config["idm"]["num_tokens"],
            **metrics,
        }
        rows.append(row)
        print(
            f"{str(run)[-40:]:40s} {row['num_tokens']:6d} {row['pairs']:6d} "
            f"{row['l1']:8.4f} {row['r2']:7.3f}"
        )
    path = pathlib.Path(args.out) / "idm_eval.json"
    report = {"data": str(args.data), "steps": args.steps, "seed": args.seed, "results": rows}
    timing.write_json(report, path)  # atomic: never a half-written file
    print("wrote", path)
    return 0


def _cmd_quickstart(args) -> int:
    import dataclasses

    import jax

    from wmplan.data.format import Dataset
    from wmplan.data.preview import save_dataset_preview
    from wmplan.experiments import compact_nav

    preset = args.preset
    if preset == "auto":
        preset = "quickstart" if jax.default_backend() == "cpu" else "small"
    cfg = compact_nav.PRESETS[preset]
    if args.seed is not None:
        cfg = dataclasses.replace(cfg, seed=args.seed)
    print(f"wmplan quickstart: the CompACT navigation experiment, preset {preset!r} on "
          f"{jax.devices()[0].device_kind} -> {args.out}")  # fmt: skip
    result = compact_nav.run(cfg, args.out, progress=not args.no_progress)
    out = pathlib.Path(args.out)
    preview = save_dataset_preview(
        Dataset(str(out / "data" / "nav_heldout")), out / "nav_heldout.png", num_episodes=4,
        num_frames=8,
    )  # fmt: skip
    print()
    print(result["table"])
    print()
    print("pictures:")
    pictures = [*sorted(out.glob("eval/*.png")), *sorted(out.glob("wm_eval/*.png")),
                *sorted(out.glob("plan_*/*.png")), *out.glob("ate_latency.png")]  # fmt: skip
    for path in [preview, *pictures]:
        print(f"  {path}")
    print(f"table: {out / 'table.md'}")
    return 0


def _cmd_bench(args) -> int:
    from wmplan.bench import cli as bench_cli

    return bench_cli.run(args)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="wmplan", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("tasks", help="list the registered MJX tasks")
    s.set_defaults(fn=_cmd_tasks)

    s = sub.add_parser("collect", help="collect a dataset with scripted exploration in MJX")
    s.add_argument("--task", required=True, help="task name (see `wmplan tasks`)")
    s.add_argument("--episodes", type=int, required=True)
    s.add_argument("--steps", type=int, required=True, help="actions per episode")
    s.add_argument("--out", required=True, help="dataset directory (resumes if it exists)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument(
        "--episodes-per-shard",
        type=int,
        default=256,
        help="episodes per shard = environments stepped in parallel",
    )
    s.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a task config field, e.g. --set image_size=96",
    )
    s.add_argument("--preview", help="also write a PNG of a few episodes here")
    s.add_argument("--no-progress", action="store_true")
    _add_parallel_flags(s, training=False)
    s.set_defaults(fn=_cmd_collect)

    s = sub.add_parser("import", help="import an external dataset")
    isub = s.add_subparsers(dest="format", required=True)
    n = isub.add_parser("nwm", help="NWM-format navigation data (RECON, SCAND, HuRoN, ...)")
    n.add_argument("--src", required=True, help="folder of trajectory folders")
    n.add_argument("--out", required=True)
    n.add_argument("--dataset", required=True, help="e.g. recon, scand, sacson, tartan_drive")
    n.add_argument("--image-size", type=int, default=64)
    n.add_argument(
        "--waypoint-spacing",
        type=float,
        default=None,
        help="metres per step (default: NWM's value for --dataset)",
    )
    n.add_argument("--episodes-per-shard", type=int, default=64)
    n.add_argument("--no-progress", action="store_true")
    n.set_defaults(fn=_cmd_import)

    s = sub.add_parser("show", help="write a picture of a dataset's episodes")
    s.add_argument("dataset")
    s.add_argument("--out", required=True, help="PNG path")
    s.add_argument("--episodes", type=int, default=4)
    s.add_argument("--frames", type=int, default=8)
    s.set_defaults(fn=_cmd_show)

    s = sub.add_parser("train", help="train a model")
    tsub = s.add_subparsers(dest="what", required=True)
    t = tsub.add_parser("tokenizer", help="train the target or the CompACT tokenizer")
    t.add_argument("--kind", required=True, choices=["target", "compact"])
    t.add_argument("--data", required=True, help="dataset directory (frames to train on)")
    t.add_argument("--out", required=True, help="run directory (resumes if it exists)")
    t.add_argument("--preset", default="small", choices=["tiny", "small", "paper"])
    t.add_argument("--tokens", type=int, default=16, help="compact tokens per frame (8 or 16)")
    t.add_argument("--target", help="compact: run directory of the trained target tokenizer")
    t.add_argument("--steps", type=int, default=10_000)
    t.add_argument("--batch-size", type=int, default=64)
    t.add_argument("--lr", type=float, default=1e-4)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--log-every", type=int, default=100)
    t.add_argument("--ckpt-every", type=int, default=1000)
    t.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a tokenizer config field, e.g. --set image_size=64",
    )
    t.add_argument("--no-progress", action="store_true")
    _add_parallel_flags(t, training=True)
    t.set_defaults(fn=_cmd_train_tokenizer)

    w = tsub.add_parser("world-model", help="train a nav (CDiT) or manip (block-causal) model")
    w.add_argument("--kind", required=True, choices=["nav", "manip"])
    _add_token_training_flags(
        w, batch_size=64, example="a world-model config field, e.g. --set depth=4"
    )
    w.set_defaults(fn=_cmd_train_world_model)

    d = tsub.add_parser("idm", help="train the inverse dynamics model on token pairs")
    _add_token_training_flags(d, batch_size=128, example="an IDM config field, e.g. --set depth=2")
    d.set_defaults(fn=_cmd_train_idm)

    s = sub.add_parser("eval", help="evaluate trained models")
    esub = s.add_subparsers(dest="what", required=True)
    e = esub.add_parser("tokenizer", help="PSNR/SSIM, token accuracy, codebook use, speed")
    e.add_argument("runs", nargs="+", help="tokenizer run directories")
    e.add_argument("--data", required=True, help="held-out dataset directory")
    e.add_argument("--out", required=True, help="folder for the JSON and the picture")
    e.add_argument("--frames", type=int, default=256)
    e.add_argument("--steps", type=int, default=None, help="compact decoding steps")
    e.set_defaults(fn=_cmd_eval_tokenizer)
    e = esub.add_parser("world-model", help="token accuracy, code distance, rollout PSNR")
    e.add_argument("runs", nargs="+", help="world-model run directories")
    e.add_argument("--data", required=True, help="held-out dataset directory")
    e.add_argument("--out", required=True, help="folder for the JSON and the rollout strip")
    e.add_argument("--horizon", type=int, default=8, help="rollout steps")
    e.add_argument("--windows", type=int, default=64, help="held-out windows")
    e.add_argument("--steps", type=int, default=None, help="compact decoding steps")
    e.set_defaults(fn=_cmd_eval_world_model)
    e = esub.add_parser("idm", help="L1 and R^2 of the IDM's predicted actions (CompACT Tab. 3)")
    e.add_argument("runs", nargs="+", help="IDM run directories (`train idm --out`)")
    e.add_argument("--data", required=True, help="held-out dataset directory")
    e.add_argument("--out", required=True, help="folder for idm_eval.json")
    e.add_argument("--steps", type=int, default=None, help="DDPM sampling steps")
    e.add_argument("--batch-size", type=int, default=256, help="frame pairs per call")
    e.add_argument("--seed", type=int, default=0, help="seeds the sampler")
    e.set_defaults(fn=_cmd_eval_idm)

    s = sub.add_parser(
        "quickstart",
        help="the embedded default: the CompACT nav experiment end to end, small sizes",
        description="Collect nav data in MJX, train the target and CompACT tokenizers and a "
        "world model on each, plan with CEM on held-out layouts and print the table "
        "(CompACT Tab. 4). Preset 'auto': 'quickstart' (tiny models, CPU minutes) without a "
        "GPU, 'small' with one. Interrupted runs resume from what is on disk.",
    )
    s.add_argument("--out", default="runs/quickstart")
    s.add_argument("--preset", default="auto", choices=["auto", "quickstart", "small", "paper"])
    s.add_argument("--seed", type=int, default=None)
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(fn=_cmd_quickstart)

    from wmplan.bench import cli as bench_cli  # argparse only: imports no JAX

    s = sub.add_parser(
        "bench",
        help="latency suite: plan breakdown, sweeps, training throughput, matmul ceiling",
        description="Planning cost against the compute floor (JSON + PNGs in --out); "
        "see wmplan/bench/ and benchmarks/RESULTS.md.",
    )
    bench_cli.add_parsers(s)
    s.set_defaults(fn=_cmd_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _setup_jax()
    try:
        return args.fn(args)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
