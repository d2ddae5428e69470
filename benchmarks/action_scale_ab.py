"""Does a nav world model use its actions, against training length and action scaling?

Trains `tiny` nav world models (factorised head, batch 32, lr 1e-3) on the tokens of a
finished quickstart / `compact_nav` run's tokenizer, for each number of steps once on raw
actions (``action_scale=None``) and once scaled by the dataset's bounds (the default), then
runs `wmplan.eval.world_model.evaluate_run` on 64 training and 64 held-out windows: rollout
token accuracy with the true actions and with each window's actions taken from the next
window, and the fraction of predicted tokens the other actions leave unchanged.

    python -m benchmarks.action_scale_ab --run runs/quickstart --out runs/action_scale
    python -m benchmarks.action_scale_ab --run runs/quickstart --steps 300 --out /tmp/ab

The JSON (`<out>/action_scale_ab.json`, rewritten after each model) maps
``<tokenizer>_<steps>_<raw|scaled>`` to the training time and both splits' metrics; an
interrupted run resumes at the first model it has not evaluated. The sixteenth session's
numbers (2026-12-24, CPU) are in docs/world_models.md, "Longer training and action scaling".
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

from wmplan.bench.timing import write_json
from wmplan.data.format import Dataset
from wmplan.eval.world_model import evaluate_run
from wmplan.train.world_model import WorldModelRun, train_world_model

_SPLITS = ("nav_train", "nav_heldout")


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", required=True, help="a finished quickstart / compact_nav folder")
    p.add_argument("--tokenizer", default="compact8", help="its tokenizer run to train on")
    p.add_argument("--steps", type=int, nargs="+", default=[300, 3000, 10000])
    p.add_argument("--windows", type=int, default=64)
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    run = pathlib.Path(args.run)
    for need in (run / args.tokenizer / "config.json", *(run / "data" / s for s in _SPLITS)):
        if not need.exists():
            raise SystemExit(f"error: --run {run}: no {need} (not a finished nav experiment)")
    if any(s < 1 for s in args.steps):
        raise SystemExit(f"error: --steps must be >= 1; got {args.steps}")
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "action_scale_ab.json"
    results = json.loads(path.read_text()) if path.exists() else {}
    for steps in args.steps:
        for scaled in (False, True):
            name = f"{args.tokenizer}_{steps}_{'scaled' if scaled else 'raw'}"
            if name in results:
                continue
            overrides = (("head", "factorized"),) + (() if scaled else (("action_scale", None),))
            cfg = WorldModelRun(
                kind="nav", preset="tiny", overrides=overrides, steps=steps, batch_size=32,
                lr=1e-3, seed=0, log_every=100, ckpt_every=max(steps, 500),
            )  # fmt: skip
            t0 = time.time()
            train_world_model(
                str(run / args.tokenizer), str(run / "data" / "nav_train"), str(out / name), cfg,
                progress=True,
            )  # fmt: skip
            row: dict = {"train_s": time.time() - t0}
            for split in _SPLITS:
                metrics, _ = evaluate_run(
                    str(out / name), Dataset(str(run / "data" / split)), num_windows=args.windows
                )
                row[split] = {k: v for k, v in metrics.items() if isinstance(v, int | float | list)}
            results[name] = row
            write_json(results, str(path))  # atomically
            m = row["nav_train"]
            print(
                f"{name}: {row['train_s']:.0f} s; training windows, token accuracy step 1 / 8: "
                f"{m['rollout_token_accuracy'][0]:.3f} / {m['rollout_token_accuracy'][-1]:.3f} "
                f"(other actions {m['shuffled_action_token_accuracy'][0]:.3f} / "
                f"{m['shuffled_action_token_accuracy'][-1]:.3f}), step-1 tokens unchanged "
                f"{m['shuffled_action_same_tokens'][0]:.3f}",
                flush=True,
            )
    print(f"wrote {path}")
    return results


if __name__ == "__main__":
    main()
