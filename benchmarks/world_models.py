"""World-model speed: one unmasking step and a full H-step rollout (CompACT Sec. G sizes).

For the nav (CDiT) and manip (block-causal) models at each preset, tokens per frame and
batch, it times (compile excluded and reported separately; medians over `--repeats`):

* `step1`: one world-model step with a single unmasking iteration (`step(..., steps=1)`):
  one forward pass over the frame's tokens plus the history encoding and sampling;
* `rollout`: predicting `--horizon` frames with the model's default unmasking steps.

Token counts 8/16 use the compact vocabulary (FSQ 8,8,8,5,5,5 = 64,000 ids); 64/256 the
target tokenizer's (8,5,5,5 = 1,000 ids), as in the papers' comparison. Each entry also
records the call's FLOP count from XLA's cost analysis of the unoptimised program (the same
on every device; the GPU-compiled program's own count leaves out cuBLAS calls), so the
achieved FLOP/s can be set against the device's peak. XLA counts a loop body once, whatever
its trip count, so the rollout's count is assembled from loop-free pieces (see
`_rollout_flops`). Weights are random (speed does not depend on them).

    python -m benchmarks.world_models --presets small paper --out benchmarks/results/wm.json
    python -m benchmarks.world_models --kinds manip --heads full factorized --tokens 16 64
"""

from __future__ import annotations

import argparse
import itertools

from wmplan import runtime

runtime.configure()

import jax  # noqa: E402

from benchmarks.common import report_header, time_fn, write_report  # noqa: E402
from wmplan.bench import xla  # noqa: E402
from wmplan.world_models import registry  # noqa: E402
from wmplan.world_models.fsq_head import HEADS  # noqa: E402

COMPACT = {"vocab_size": 64000, "levels": (8, 8, 8, 5, 5, 5)}
TARGET = {"vocab_size": 1000, "levels": (8, 5, 5, 5)}


def _flops(fn, *args) -> float | None:
    """XLA's count of the unoptimised program (`xla.xla_flops(...)["lowered"]`).

    Not the compiled program's: on a GPU that misses the matrix products that became cuBLAS
    calls (at batch 240 it reported 2.5-2.9 TFLOP for manip rollouts of 30-78 TFLOP).
    """
    return xla.xla_flops(fn, *args)["lowered"]


def _rollout_flops(
    wm, params, history, actions, key, steps: int, step1: float | None
) -> float | None:
    """FLOPs of `rollout(params, history, actions, key)` with `steps` unmasking steps.

    XLA's cost analysis counts a `scan`/`fori_loop` body once, so the compiled rollout's own
    count misses its H frames (nav) or windows (manip) times `steps` iterations. It is summed
    here from calls with one unmasking step and no loop of more than one trip:
      nav: H * (hist + steps * (step1 - hist)), step1 = `step(steps=1)` (its count, given),
        hist = the history K/V encoding (`history_cache`), done once per frame;
      manip: K * window(w) + window(R) for H = K w + R, window(h) = ctx + steps *
        (window1(h) - ctx), window1(h) = `rollout` of h <= w frames with one step, ctx = the
        context's keys and values (`context_kv`), computed once a window.
    """
    horizon = actions.shape[1]
    if hasattr(wm, "history_cache"):
        hist = _flops(jax.jit(wm.history_cache), params, history)
        if hist is None or step1 is None:
            return None
        return horizon * (hist + steps * (step1 - hist))

    window1 = jax.jit(lambda p, c, u, k: wm.rollout(p, c, u, k, steps=1))
    ctx = _flops(jax.jit(wm.context_kv), params, history)
    full, rest = divmod(horizon, wm.horizon)
    total = 0.0
    for count, h in ((full, wm.horizon), (int(rest > 0), rest)):
        if count:
            f = _flops(window1, params, history, actions[:, :h], key)
            if f is None or ctx is None:
                return None
            total += count * (ctx + steps * (f - ctx))
    return total


def bench(
    kind: str, preset: str, tokens: int, batch: int, horizon: int, repeats: int, head: str = "full"
) -> dict:
    vocab = dict(COMPACT if tokens <= 16 else TARGET)
    wm = registry.make_world_model(kind, preset, num_tokens=tokens, head=head, **vocab)
    key = jax.random.key(0)
    params = jax.jit(wm.init)(key)
    tau, a = wm.context, wm.action_dim
    history = jax.random.randint(key, (batch, tau, tokens), 0, wm.vocab_size)
    actions = jax.random.uniform(key, (batch, horizon, a), minval=-0.3, maxval=0.3)
    step1 = jax.jit(lambda p, h, u, k: wm.step(p, h, u, k, steps=1))
    rollout = jax.jit(wm.rollout)
    out = {
        "kind": kind,
        "preset": preset,
        "num_tokens": tokens,
        "vocab_size": wm.vocab_size,
        "batch": batch,
        "head": head,
        "horizon": horizon,
        # nav: None means N // 2 (num_decode_steps); manip: always an int
        "decode_steps": int(getattr(wm.config, "num_decode_steps", wm.config.decode_steps)),
        "params": int(sum(x.size for x in jax.tree.leaves(params))),
    }
    out["step1"] = time_fn(step1, params, history, actions[:, 0], key, repeats=repeats)
    out["step1"]["flops"] = _flops(step1, params, history, actions[:, 0], key)
    out["rollout"] = time_fn(rollout, params, history, actions, key, repeats=repeats)
    out["rollout"]["flops"] = _rollout_flops(
        wm, params, history, actions, key, out["decode_steps"], out["step1"]["flops"]
    )
    for name in ("step1", "rollout"):
        f = out[name]["flops"]
        out[name]["tflops_per_s"] = f / out[name]["median_s"] / 1e12 if f else None
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kinds", nargs="+", default=["nav", "manip"])
    p.add_argument("--presets", nargs="+", default=["small"])
    p.add_argument("--tokens", nargs="+", type=int, default=[8, 16, 64, 256])
    p.add_argument("--batches", nargs="+", type=int, default=[1, 240])
    p.add_argument("--heads", nargs="+", default=["full"], choices=HEADS)
    p.add_argument("--horizon", type=int, default=8)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    report = {**report_header(), "results": []}
    print(f"device: {report['device']}, jax {report['jax']}")
    print(f"{'kind':5s} {'preset':6s} {'head':10s} {'tok':>4s} {'batch':>5s} {'step1 ms':>9s} "
          f"{'rollout ms':>10s} {'TFLOP/s':>8s} {'compile s':>9s}")  # fmt: skip
    for kind in args.kinds:
        for preset in args.presets:
            for head, tokens, batch in itertools.product(args.heads, args.tokens, args.batches):
                r = bench(kind, preset, tokens, batch, args.horizon, args.repeats, head)
                report["results"].append(r)
                tf = r["rollout"]["tflops_per_s"]
                print(
                    f"{kind:5s} {preset:6s} {head:10s} {tokens:4d} {batch:5d} "
                    f"{r['step1']['median_s'] * 1e3:9.2f} "
                    f"{r['rollout']['median_s'] * 1e3:10.2f} "
                    f"{tf if tf is not None else float('nan'):8.1f} "
                    f"{r['rollout']['compile_s']:9.1f}",
                    flush=True,
                )
                write_report(report, args.out)  # partial results survive a timeout
    return report


if __name__ == "__main__":
    main()
