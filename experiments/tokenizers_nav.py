"""CompACT tokenizers on nav: target tokenizer, then CompACT at 16 and 8 tokens, then eval.

Collects nav frames in MJX (train layouts; a held-out-layout set for evaluation), trains the
target tokenizer, trains the compact tokenizer toward its tokens for each token count, and
evaluates all of them on held-out layouts (PSNR, SSIM, target-token accuracy, codebook use,
encode/decode time) with a reconstruction grid. CompACT Sec. E, at a scale one GPU trains in
minutes (`small`) or a CPU in seconds (`tiny`).

    # one GPU, a few minutes:
    python experiments/tokenizers_nav.py --preset small --out runs/tok_nav
    # CPU smoke run:
    python experiments/tokenizers_nav.py --preset tiny --episodes 16 --target-steps 50 \
        --compact-steps 50 --out runs/tok_nav_tiny

Every stage resumes: rerunning the command skips finished collection shards and continues
training from the latest checkpoints.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from wmplan import runtime  # noqa: E402

runtime.configure()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="runs/tok_nav")
    p.add_argument("--preset", default="small", choices=["tiny", "small", "paper"])
    p.add_argument("--episodes", type=int, default=2048)
    p.add_argument("--steps-per-episode", type=int, default=32)
    p.add_argument("--target-steps", type=int, default=3000)
    p.add_argument("--compact-steps", type=int, default=2000)
    p.add_argument("--tokens", type=int, nargs="+", default=[16, 8])
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    from wmplan.data.collect import collect
    from wmplan.eval.tokenizer import evaluate_tokenizers
    from wmplan.tokenizers import registry
    from wmplan.train.tokenizer import TokenizerRun, train_tokenizer

    out = pathlib.Path(args.out)
    size = registry.make_tokenizer("target", args.preset).image_size
    env = {"image_size": size}
    train_data = out / "data" / "nav_train"
    eval_data = out / "data" / "nav_heldout"
    print(f"== collecting nav frames at {size}x{size}", flush=True)
    collect(
        "nav",
        episodes=args.episodes,
        steps=args.steps_per_episode,
        out=str(train_data),
        seed=args.seed,
        episodes_per_shard=min(512, args.episodes),
        env_overrides=env,
    )
    collect(
        "nav",
        episodes=64,
        steps=16,
        out=str(eval_data),
        seed=args.seed + 1,
        episodes_per_shard=64,
        env_overrides={**env, "layout_split": "heldout"},
    )

    common = dict(
        preset=args.preset,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        log_every=100,
        ckpt_every=500,
    )
    print("== training the target tokenizer", flush=True)
    target_dir = out / "target"
    train_tokenizer(
        str(train_data),
        str(target_dir),
        TokenizerRun(kind="target", steps=args.target_steps, **common),
    )
    runs = [str(target_dir)]
    for n in args.tokens:
        print(f"== training CompACT with {n} tokens", flush=True)
        run_dir = out / f"compact{n}"
        train_tokenizer(
            str(train_data),
            str(run_dir),
            TokenizerRun(
                kind="compact",
                steps=args.compact_steps,
                overrides=(("num_tokens", n),),
                target_run=str(target_dir),
                **common,
            ),
        )
        runs.append(str(run_dir))
    print("== evaluating on held-out layouts", flush=True)
    report = evaluate_tokenizers(runs, str(eval_data), str(out / "eval"), num_frames=256)
    for m in report["results"]:
        print({k: v for k, v in m.items() if not isinstance(v, list)}, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
