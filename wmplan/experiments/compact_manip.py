"""The CompACT manipulation pipeline on the MJX `push` (or `manipulator`) task, from an empty
folder: CompACT Tab. 3 (IDM), Tab. 2 (hierarchical closed loop) and Fig. 10 (video prediction).

Stages (each resumes: finished collection shards are kept, training continues from the
latest checkpoint, an evaluation whose settings did not change is not redone):

  1. collect episodes with the task's exploration policy, and held-out episodes (another seed);
  2. train the target tokenizer, then CompACT tokenizers at each `--tokens` count;
  3. train a manip (block-causal) world model on the tokens of each tokenizer;
  4. evaluate the world models on held-out windows (token accuracy, rollout PSNR, strips);
  5. train an IDM on each tokenizer's frame pairs; L1 / R^2 on held-out pairs (Tab. 3), and
     on push the same scores of the pusher's displacement located in each tokenizer's
     reconstructions, no learning (`wmplan.eval.action_readout`: what the tokens show);
  6. closed loop on held-out goals: world model + CEM plans toward the goal image, the IDM
     executes the first planned transition (hierarchical, Tab. 2), and the direct-CEM baseline
     executes the planner's own first action;
  7. open-loop video prediction from true contexts with true actions, target vs compact
     tokens, with the pusher position error measured from pixels (Fig. 10; push only).

    # one GPU (defaults; docs/manipulation.md has a cut-down command for ~8 H100 minutes):
    python experiments/compact_manip.py --task push --preset small --out runs/compact_manip
    # CPU smoke run (~4.5 minutes on 2 busy cores):
    python experiments/compact_manip.py --task push --preset tiny --image-size 16 \\
        --episodes 6 --heldout-episodes 3 --steps-per-episode 8 --target-steps 4 \\
        --tok-steps 4 --wm-steps 4 --idm-steps 4 --tokens 8 --closed-loop-episodes 2 \\
        --closed-loop-steps 2 --population 8 --elites 2 --iterations 1 --idm-sample-steps 4 \\
        --video-windows 4 --batch-size 4 --fast-compile --out runs/manip_tiny

`--deadline S` skips any stage that would start after S seconds of wall time (what is done
stays on disk and a rerun continues). `--wm-head factorized` trains the world models with one
softmax per FSQ channel instead of the V-way head (as the nav quickstart does; much cheaper on
a CPU at V = 64,000). Results: `<out>/wm_eval/`, `<out>/manip_<tokenizer>/`
(manipulation.json, closed_loop.png), `<out>/video/` (video_prediction.json / .png), and the
tables in `<out>/table.md`.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time
from typing import Any

from wmplan.config import parse_key_values
from wmplan.experiments.stages import cached

TASKS = ("push", "manipulator")
_FAST = {"xla_backend_optimization_level": 0}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="push", choices=TASKS)
    p.add_argument("--out", default=None, help="default runs/compact_manip_<task>")
    p.add_argument("--preset", default="small", choices=["tiny", "small", "paper"])
    p.add_argument("--wm-preset", default=None, help="world-model preset (default: --preset)")
    p.add_argument("--idm-preset", default=None, help="IDM preset (default: --preset)")
    p.add_argument("--wm-horizon", type=int, default=None, help="trained WM horizon H")
    p.add_argument("--wm-decode-steps", type=int, default=None,
                   help="MaskGIT steps of a WM rollout (planning cost scales with it)")  # fmt: skip
    p.add_argument("--wm-head", default=None, choices=["full", "factorized"],
                   help="WM output head (default: full, the V-way softmax); factorized: one "
                        "softmax per FSQ channel, far cheaper on a CPU")  # fmt: skip
    p.add_argument("--wm-set", nargs="+", default=[], metavar="KEY=VALUE",
                   help="world-model config overrides, e.g. token_embed=digits")  # fmt: skip
    p.add_argument("--idm-set", nargs="+", default=[], metavar="KEY=VALUE",
                   help="IDM config overrides, e.g. token_embed=digits")  # fmt: skip
    p.add_argument("--image-size", type=int, default=None, help="default: the preset's")
    p.add_argument("--episodes", type=int, default=512)
    p.add_argument("--steps-per-episode", type=int, default=48)
    p.add_argument("--heldout-episodes", type=int, default=64)
    p.add_argument("--target-steps", type=int, default=2000)
    p.add_argument("--tok-steps", type=int, default=2000, help="CompACT tokenizer steps")
    p.add_argument("--wm-steps", type=int, default=2000)
    p.add_argument(
        "--target-wm-steps",
        type=int,
        default=None,
        help="steps of the world model on target tokens (default: --wm-steps;"
        " at 256 tokens it trains ~10x slower than on 16)",
    )
    p.add_argument("--idm-steps", type=int, default=2000)
    p.add_argument("--tokens", type=int, nargs="*", default=[16, 8])
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--idm-lr", type=float, default=3e-4, help="paper: 1e-4 over 100K steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--horizon", type=int, default=None, help="planning horizon (<= WM's)")
    p.add_argument("--population", type=int, default=64)
    p.add_argument("--elites", type=int, default=6)
    p.add_argument("--iterations", type=int, default=2)
    p.add_argument("--rollouts", type=int, default=1)
    p.add_argument("--idm-sample-steps", type=int, default=50, help="DDPM steps when acting")
    p.add_argument("--modes", nargs="+", default=["idm", "cem"], choices=["idm", "cem"],
                   help="closed-loop executors: IDM (hierarchical) and/or direct CEM")  # fmt: skip
    p.add_argument("--closed-loop-episodes", type=int, default=32)
    p.add_argument("--closed-loop-steps", type=int, default=40)
    p.add_argument("--video-windows", type=int, default=32)
    p.add_argument("--deadline", type=float, default=None, help="seconds; skip later stages")
    p.add_argument(
        "--fast-compile",
        action="store_true",
        help="XLA backend optimisation level 0 for the closed loops (CPU smoke runs)",
    )
    p.add_argument("--no-progress", action="store_true")
    return p


def _world_model(run_dir: str) -> Any:
    """The world-model object of a trained run, without restoring any weights."""
    from wmplan.train import tokenizer as tok_train
    from wmplan.train import world_model as wm_train

    config = json.loads((pathlib.Path(run_dir) / "config.json").read_text())
    tok_config = json.loads((pathlib.Path(config["tokenizer_run"]) / "config.json").read_text())
    tok = tok_train.make_from_config(tok_config)
    return wm_train.make_from_config(config, tok, config["data"]["action_dim"])


def _fmt(x: Any, spec: str = ".3f") -> str:
    return "—" if x is None else format(x, spec)


def _table(args, tokens: dict[str, int], idm: dict, closed: dict, video: dict | None,
           wm_eval: dict | None, device: str, readout: dict | None = None) -> str:  # fmt: skip
    lines = [f"# CompACT manipulation on `{args.task}` (preset {args.preset})", ""]
    if idm:
        read = (readout or {}).get("results", {})
        lines += [
            "## Inverse dynamics on held-out frame pairs (CompACT Tab. 3)", "",
            "| tokenizer | tokens/frame | L1 | R² | pairs | R² on training pairs | R² read off "
            "reconstructions (found) |", "|---|---:|---:|---:|---:|---:|---:|",
        ]  # fmt: skip
        for name, m in idm.items():
            r = read.get(name)
            ref = "—" if r is None else f"{_fmt(r['r2'])} ({r['found']:.0%})"
            fit = "—" if "train_r2" not in m else _fmt(m["train_r2"])
            lines.append(f"| {name} | {tokens[name]} | {m['l1']:.4f} | {_fmt(m['r2'])} | "
                         f"{m['pairs']} | {fit} | {ref} |")  # fmt: skip
        if readout is not None:
            t = readout["true_frames"]
            lines += [
                f"| true frames (locator floor) | — | {t['l1']:.4f} | {_fmt(t['r2'])} | "
                f"{readout['pairs']} | — | {t['found']:.0%} found |", "",
                "R² read off reconstructions: the pusher located in the tokenizer's "
                "reconstructions of both frames, its displacement scored as the action, no "
                "learning (`wmplan.eval.action_readout`); 0 where it is not found.",
            ]  # fmt: skip
        lines.append("")
    if closed:
        any_report = next(iter(closed.values()))
        lines += [
            "## Closed loop on held-out goals (CompACT Tab. 2)", "",
            f"{any_report['episodes']} episodes x {any_report['max_steps']} steps; measured: "
            f"{any_report['measured']}; success: within {any_report['tolerance']} m"
            + (f" and {any_report['yaw_tolerance']} rad" if any_report["yaw_tolerance"] else "")
            + "; held-out: " + any_report["heldout"] + ".", "",
            "| tokenizer | tokens/frame | executor | SR | steps to success | final dist (m) | "
            "start dist (m) | improved | IDM-planner L1 |",
            "|---|---:|---|---:|---:|---:|---:|---:|---:|",
        ]  # fmt: skip
        for name, report in closed.items():
            for mode, m in report["modes"].items():
                label = "IDM (hierarchical)" if mode == "idm" else "direct CEM"
                lines.append(
                    f"| {name} | {tokens[name]} | {label} | {m['success_rate']:.2f} | "
                    f"{_fmt(m['mean_steps_to_success'], '.1f')} | {m['final_dist']:.3f} | "
                    f"{m['start_dist']:.3f} | {m['improved']:.2f} | "
                    f"{_fmt(m.get('idm_vs_planner_l1'), '.4f')} |"
                )
        lines.append("")
    if video:
        lines += [
            f"## Action-conditioned video prediction, {video['horizon']} steps open loop "
            f"(CompACT Fig. 10)", "",
            f"{video['windows']} held-out windows; PSNR and end-effector (pusher) error are "
            f"means over the horizon; correct = pusher found within "
            f"{video['correct_within']} m.", "",
            "| tokenizer | tokens/frame | PSNR (dB) | tokenizer PSNR | EE error (m) | "
            "EE error (px) | correct | found |", "|---|---:|---:|---:|---:|---:|---:|---:|",
        ]  # fmt: skip
        for r in video["results"]:
            ee = r.get("ee") or {}
            lines.append(
                f"| {r['name']} | {r['num_tokens']} | {sum(r['psnr']) / len(r['psnr']):.2f} | "
                f"{sum(r['tokenizer_psnr']) / len(r['tokenizer_psnr']):.2f} | "
                f"{_fmt(ee.get('mean_ee_error_m'), '.4f')} | "
                f"{_fmt(ee.get('mean_ee_pixel_error'), '.2f')} | "
                f"{_fmt(ee.get('mean_correct'), '.2f')} | {_fmt(ee.get('mean_found'), '.2f')} |"
            )
        if video.get("truth"):
            t = video["truth"]
            lines.append(f"| true frames (estimator floor) | — | — | — | "
                         f"{_fmt(t['mean_ee_error_m'], '.4f')} | 0 | "
                         f"{t['mean_correct']:.2f} | {t['mean_found']:.2f} |")  # fmt: skip
        lines.append("")
    if wm_eval:
        lines += [
            "## World models on held-out windows", "",
            "| tokenizer | tokens/frame | 1-step token acc. | rollout PSNR (first / last) | "
            "tokenizer PSNR |", "|---|---:|---:|---:|---:|",
        ]  # fmt: skip
        for name, m in wm_eval.items():
            lines.append(
                f"| {name} | {m['num_tokens']} | {m['one_step_token_accuracy']:.3f} | "
                f"{m['rollout_psnr'][0]:.2f} / {m['rollout_psnr'][-1]:.2f} | "
                f"{sum(m['tokenizer_psnr']) / len(m['tokenizer_psnr']):.2f} |"
            )
        lines.append("")
    lines.append(f"device: {device}")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Runs the pipeline (module docstring); returns the exit status."""
    from wmplan import runtime

    runtime.configure()
    args = _parser().parse_args(argv)

    import jax

    from wmplan.data.collect import collect
    from wmplan.envs import registry as env_registry
    from wmplan.eval.action_readout import located_actions
    from wmplan.eval.manipulation import default_config, evaluate_manipulation
    from wmplan.eval.video_prediction import compare_video_prediction
    from wmplan.eval.world_model import evaluate_world_models
    from wmplan.tokenizers import registry as tok_registry
    from wmplan.train.idm import IDMRun, evaluate_idm, train_idm
    from wmplan.train.tokenizer import TokenizerRun, train_tokenizer
    from wmplan.train.world_model import WorldModelRun, train_world_model

    t0 = time.monotonic()
    progress = not args.no_progress
    # What the trained runs depend on, part of every cached evaluation's settings.
    trained = {
        k: getattr(args, k)
        for k in ("target_steps", "tok_steps", "wm_steps", "target_wm_steps", "idm_steps")
    }
    out = pathlib.Path(args.out or f"runs/compact_manip_{args.task}")
    stages = out / "stages"

    def time_left(stage: str) -> bool:
        if args.deadline is None or time.monotonic() - t0 < args.deadline:
            print(f"== [{time.monotonic() - t0:6.0f} s] {stage}", flush=True)
            return True
        print(f"== deadline reached; skipping: {stage}", flush=True)
        return False

    size = args.image_size or tok_registry.make_tokenizer("target", args.preset).image_size
    env_overrides = {"image_size": size}
    tok_overrides = () if args.image_size is None else (("image_size", size),)
    train_data = out / "data" / f"{args.task}_train"
    eval_data = out / "data" / f"{args.task}_heldout"
    time_left(f"collecting {args.task} at {size}x{size}")
    for path, episodes, seed in (
        (train_data, args.episodes, args.seed),
        (eval_data, args.heldout_episodes, args.seed + 1),
    ):
        collect(
            args.task, episodes=episodes, steps=args.steps_per_episode, out=str(path), seed=seed,
            episodes_per_shard=min(256, episodes), env_overrides=env_overrides, progress=progress,
        )  # fmt: skip

    common = dict(preset=args.preset, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                  log_every=100, ckpt_every=500)  # fmt: skip
    target_dir = out / "target"
    tokenizers: dict[str, pathlib.Path] = {}
    if time_left("training the target tokenizer"):
        run = TokenizerRun(
            kind="target", steps=args.target_steps, overrides=tok_overrides, **common
        )
        train_tokenizer(str(train_data), str(target_dir), run, progress=progress)
        tokenizers["target"] = target_dir
    for n in args.tokens:
        if "target" in tokenizers and time_left(f"training CompACT with {n} tokens"):
            run_dir = out / f"compact{n}"
            run = TokenizerRun(
                kind="compact", steps=args.tok_steps,
                overrides=(("num_tokens", n), *tok_overrides),
                target_run=str(target_dir), **common,
            )  # fmt: skip
            train_tokenizer(str(train_data), str(run_dir), run, progress=progress)
            tokenizers[f"compact{n}"] = run_dir

    wm_overrides = tuple(
        (field, value)
        for field, value in (
            ("horizon", args.wm_horizon),
            ("decode_steps", args.wm_decode_steps),
            ("head", args.wm_head),
        )
        if value is not None
    ) + tuple(parse_key_values(args.wm_set, "--wm-set").items())
    idm_overrides = tuple(parse_key_values(args.idm_set, "--idm-set").items())

    def wm_steps(name: str) -> int:
        if name == "target" and args.target_wm_steps is not None:
            return args.target_wm_steps
        return args.wm_steps

    wm_runs: dict[str, str] = {}
    for name, tok_dir in tokenizers.items():
        if time_left(f"training the manip world model on {name} tokens"):
            run = WorldModelRun(
                kind="manip", preset=args.wm_preset or args.preset, overrides=wm_overrides,
                steps=wm_steps(name), batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                log_every=100, ckpt_every=500,
            )  # fmt: skip
            run_dir = out / f"wm_{name}"
            train_world_model(str(tok_dir), str(train_data), str(run_dir), run,
                              progress=progress)  # fmt: skip
            wm_runs[name] = str(run_dir)
    models = {name: _world_model(d) for name, d in wm_runs.items()}
    tokens = {name: int(wm.num_tokens) for name, wm in models.items()}

    def eval_world_models() -> dict[str, Any]:
        runs = list(wm_runs.values())
        report = evaluate_world_models(runs, str(eval_data), str(out / "wm_eval"))
        return dict(zip(wm_runs, report["results"], strict=True))

    wm_eval = None
    if wm_runs and time_left("evaluating world models on held-out windows"):
        settings = {"runs": wm_runs, "data": str(eval_data), **trained}
        wm_eval = cached(stages / "wm_eval.json", settings, eval_world_models)

    idm_runs: dict[str, str] = {}
    idm_table: dict[str, Any] = {}
    for name, tok_dir in tokenizers.items():
        if name in wm_runs and time_left(f"training the IDM on {name} tokens"):
            run = IDMRun(
                preset=args.idm_preset or args.preset, overrides=idm_overrides,
                batch_size=args.batch_size * 2,
                steps=args.idm_steps, lr=args.idm_lr, seed=args.seed, log_every=100,
                ckpt_every=500,
            )  # fmt: skip
            run_dir = out / f"idm_{name}"
            train_idm(str(tok_dir), str(train_data), str(run_dir), run, progress=progress)
            idm_runs[name] = str(run_dir)
            settings = {"run": str(run_dir), "data": str(eval_data),
                        "sample_steps": args.idm_sample_steps, **trained}  # fmt: skip

            def eval_idm(d=run_dir):
                # held-out pairs for the table; the training pairs tell an IDM that learned
                # and does not carry over from one that did not learn
                held, fit = (
                    evaluate_idm(d, str(data), steps=args.idm_sample_steps, seed=args.seed)
                    for data in (eval_data, train_data)
                )
                return {**held, **{f"train_{k}": v for k, v in fit.items()}}

            idm_table[name] = cached(stages / f"idm_{name}.json", settings, eval_idm)
            print(name, json.dumps(idm_table[name]), flush=True)

    readout = None
    if args.task == "push" and idm_table and time_left("the action read off reconstructions"):
        read_runs = {name: str(tokenizers[name]) for name in idm_table}
        settings = {"runs": read_runs, "data": str(eval_data), **trained}
        readout = cached(
            stages / "action_readout.json",
            settings,
            lambda: located_actions(read_runs, str(eval_data), seed=args.seed),
        )

    env = env_registry.make(args.task, **env_overrides)
    closed: dict[str, Any] = {}
    for name, wm_dir in wm_runs.items():
        if not time_left(f"closed loop with the {name} world model (IDM and direct CEM)"):
            break
        overrides = dict(population=args.population, elites=min(args.elites, args.population),
                         iterations=args.iterations, rollouts=args.rollouts)  # fmt: skip
        if args.horizon is not None:
            overrides["horizon"] = args.horizon
        config = default_config(env, models[name], **overrides)
        settings = {"wm": wm_dir, "idm": idm_runs.get(name), "config": repr(config),
                    "episodes": args.closed_loop_episodes, "steps": args.closed_loop_steps,
                    "idm_steps": args.idm_sample_steps, "seed": args.seed,
                    "modes": args.modes, **trained}  # fmt: skip

        def closed_loop(n=name, d=wm_dir, c=config):
            return evaluate_manipulation(
                d, idm_runs.get(n), args.task, str(out / f"manip_{n}"),
                episodes=args.closed_loop_episodes, max_steps=args.closed_loop_steps, config=c,
                idm_steps=args.idm_sample_steps, modes=tuple(args.modes),
                env_overrides=env_overrides, seed=args.seed,
                compiler_options=_FAST if args.fast_compile else None,
            )  # fmt: skip

        closed[name] = cached(stages / f"manip_{name}.json", settings, closed_loop)
        for mode, m in closed[name]["modes"].items():
            keep = ("success_rate", "mean_steps_to_success", "final_dist", "start_dist")
            print(name, mode, json.dumps({k: m[k] for k in keep}), flush=True)

    video = None
    if len(wm_runs) and time_left("video prediction, target vs compact (Fig. 10)"):
        settings = {"runs": wm_runs, "data": str(eval_data), "windows": args.video_windows,
                    "seed": args.seed, **trained}  # fmt: skip

        def video_prediction():
            return compare_video_prediction(
                wm_runs, str(eval_data), str(out / "video"), windows=args.video_windows,
                seed=args.seed,
            )  # fmt: skip

        video = cached(stages / "video.json", settings, video_prediction)

    device = jax.devices()[0].device_kind
    text = _table(args, tokens, idm_table, closed, video, wm_eval, device, readout)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(text)
    print(text, flush=True)
    print(f"== done in {time.monotonic() - t0:.0f} s", flush=True)
    return 0
