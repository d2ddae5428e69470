"""The CompACT navigation pipeline on the MJX nav task, from an empty folder.

Stages (each resumes: finished collection shards are kept, training continues from the
latest checkpoint, finished evaluations are not redone):

  1. collect nav episodes on training layouts, and held-out-layout episodes for evaluation;
  2. train the target tokenizer, then CompACT tokenizers at each `--tokens` count;
  3. evaluate the tokenizers on held-out layouts (PSNR, SSIM, token accuracy, a grid);
  4. train a nav world model (CDiT) on the tokens of each tokenizer;
  5. evaluate the world models on held-out layouts (token accuracy, rollout PSNR, strips);
  6. plan with each world model (CEM, NWM protocol: start and goal frames H = 8 steps apart
     on held-out trajectories; ATE / RPE of the planned trajectory, plan latency) and run
     closed-loop goal reaching in MJX on held-out layouts (success rate).

    # one GPU:
    python experiments/compact_nav.py --preset small --out runs/compact_nav
    # CPU smoke run:
    python experiments/compact_nav.py --preset tiny --episodes 16 --tok-steps 50 \\
        --wm-steps 50 --out runs/compact_nav_tiny

`--deadline S` stops before a stage that would start after S seconds of wall time (what is
done stays on disk and a rerun continues), so a run fits a fixed time slot. Results land in
`<out>/eval/` (tokenizer_eval.json, reconstructions.png), `<out>/wm_eval/`
(world_model_eval.json, rollouts.png) and `<out>/plan_<tokenizer>/` (planning.json,
trajectories.png, candidates.png), with the summary table in `<out>/table.md`.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from wmplan import runtime  # noqa: E402

runtime.configure()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="runs/compact_nav")
    p.add_argument("--preset", default="small", choices=["tiny", "small", "paper"])
    p.add_argument("--wm-preset", default=None, help="world-model preset (default: --preset)")
    p.add_argument("--episodes", type=int, default=1024)
    p.add_argument("--steps-per-episode", type=int, default=32)
    p.add_argument("--heldout-episodes", type=int, default=64)
    p.add_argument("--target-steps", type=int, default=2000)
    p.add_argument("--tok-steps", type=int, default=2000, help="CompACT tokenizer steps")
    p.add_argument("--wm-steps", type=int, default=2000)
    p.add_argument("--tokens", type=int, nargs="+", default=[16, 8])
    p.add_argument("--wm-on", nargs="+", default=None, help="tokenizers to train WMs on")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--pairs", type=int, default=64, help="start/goal pairs for planning")
    p.add_argument("--population", type=int, default=80, help="CEM candidates (paper: 80)")
    p.add_argument("--rollouts", type=int, default=3, help="rollouts per candidate (paper: 3)")
    p.add_argument("--closed-loop-episodes", type=int, default=64)
    p.add_argument("--closed-loop-steps", type=int, default=32)
    p.add_argument("--deadline", type=float, default=None, help="seconds; skip later stages")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    from wmplan.data.collect import collect
    from wmplan.eval.planning import evaluate_planning
    from wmplan.eval.tokenizer import evaluate_tokenizers
    from wmplan.eval.world_model import evaluate_world_models
    from wmplan.planning.agent import AgentConfig
    from wmplan.tokenizers import registry
    from wmplan.train.tokenizer import TokenizerRun, train_tokenizer
    from wmplan.train.world_model import WorldModelRun, train_world_model

    t0 = time.monotonic()
    progress = not args.no_progress
    out = pathlib.Path(args.out)

    def time_left(stage: str) -> bool:
        if args.deadline is None or time.monotonic() - t0 < args.deadline:
            print(f"== [{time.monotonic() - t0:6.0f} s] {stage}", flush=True)
            return True
        print(f"== deadline reached; skipping: {stage}", flush=True)
        return False

    size = registry.make_tokenizer("target", args.preset).image_size
    env = {"image_size": size}
    train_data, eval_data = out / "data" / "nav_train", out / "data" / "nav_heldout"
    time_left(f"collecting nav at {size}x{size}")
    collect(
        "nav", episodes=args.episodes, steps=args.steps_per_episode, out=str(train_data),
        seed=args.seed, episodes_per_shard=min(512, args.episodes), env_overrides=env,
        progress=progress,
    )  # fmt: skip
    collect(
        "nav", episodes=args.heldout_episodes, steps=args.steps_per_episode, out=str(eval_data),
        seed=args.seed + 1, episodes_per_shard=args.heldout_episodes,
        env_overrides={**env, "layout_split": "heldout"}, progress=progress,
    )  # fmt: skip

    common = dict(
        preset=args.preset, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
        log_every=100, ckpt_every=500,
    )  # fmt: skip
    target_dir = out / "target"
    tokenizers = {}
    if time_left("training the target tokenizer"):
        run = TokenizerRun(kind="target", steps=args.target_steps, **common)
        train_tokenizer(str(train_data), str(target_dir), run, progress=progress)
        tokenizers["target"] = target_dir
    for n in args.tokens:
        if "target" in tokenizers and time_left(f"training CompACT with {n} tokens"):
            run_dir = out / f"compact{n}"
            run = TokenizerRun(
                kind="compact", steps=args.tok_steps, overrides=(("num_tokens", n),),
                target_run=str(target_dir), **common,
            )  # fmt: skip
            train_tokenizer(str(train_data), str(run_dir), run, progress=progress)
            tokenizers[f"compact{n}"] = run_dir
    if tokenizers and time_left("evaluating tokenizers on held-out layouts"):
        report = evaluate_tokenizers(
            [str(d) for d in tokenizers.values()], str(eval_data), str(out / "eval"),
            num_frames=256,
        )  # fmt: skip
        for m in report["results"]:
            print({k: v for k, v in m.items() if not isinstance(v, list)}, flush=True)

    wm_runs = []
    for name in args.wm_on or list(tokenizers):
        if name not in tokenizers:
            continue
        if time_left(f"training the nav world model on {name} tokens"):
            run = WorldModelRun(
                kind="nav", preset=args.wm_preset or args.preset, steps=args.wm_steps,
                batch_size=args.batch_size, lr=args.lr, seed=args.seed, log_every=100,
                ckpt_every=500,
            )  # fmt: skip
            run_dir = out / f"wm_{name}"
            train_world_model(str(tokenizers[name]), str(train_data), str(run_dir), run,
                              progress=progress)  # fmt: skip
            wm_runs.append((name, str(run_dir)))
    if wm_runs and time_left("evaluating world models on held-out layouts"):
        runs = [d for _, d in wm_runs]
        report = evaluate_world_models(runs, str(eval_data), str(out / "wm_eval"))
        for m in report["results"]:
            print(json.dumps({k: v for k, v in m.items() if k != "run"}), flush=True)

    agent_config = AgentConfig(
        population=args.population, elites=min(5, args.population), rollouts=args.rollouts
    )
    rows = []
    for name, run_dir in wm_runs:
        if not time_left(f"planning with the {name} world model"):
            break
        r = evaluate_planning(
            run_dir, str(eval_data), str(out / f"plan_{name}"), config=agent_config,
            pairs=args.pairs, closed_loop_episodes=args.closed_loop_episodes,
            closed_loop_steps=args.closed_loop_steps, seed=args.seed,
        )  # fmt: skip
        rows.append((name, r))
    if rows:
        table = [
            "| tokenizer | tokens/frame | ATE (m) | RPE (m) | closed-loop success | "
            "plan latency (ms) |",
            "|---|---:|---:|---:|---:|---:|",
        ]
        for name, r in rows:
            cl = r["closed_loop"]
            success = f"{cl['success_rate']:.2f}" if cl else "—"
            table.append(
                f"| {name} | {r['num_tokens']} | {r['ate']:.3f} | {r['rpe']:.3f} | {success} | "
                f"{r['plan_latency']['median_s'] * 1e3:.1f} |"
            )
        text = "\n".join(table) + f"\n\ndevice: {rows[0][1]['device']}\n"
        (out / "table.md").write_text(text)
        print(text, flush=True)
    print(f"== done in {time.monotonic() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
