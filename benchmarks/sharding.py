"""What the sharded training code path costs on one device (docs/scaling.md).

`fit(mesh=None)` and `fit(mesh=make_mesh(1))` compile the same update, but through different
code: a `SingleDeviceSharding` jit that takes the host batch as it is, against
`NamedSharding` `in_shardings` on a mesh (the call places the host batch by them) and
(FSDP) the sharding rule applied to every leaf. This times exactly the program `fit` runs
(`loop._compile_step`: the AOT-compiled `train_step` with the train state donated, plus the
batch put) for each variant:

* `unsharded`: `mesh=None`;
* `dp`: a 1-device mesh, parameters replicated;
* `fsdp`: a 1-device mesh, `fsdp=True` (on one device every split is trivial).

Each repeat is one update under `block_until_ready`, the variants interleaved so that clock
and thermal drift hit them alike; medians (and spread) over `--repeats` after a compile and
`--warmup` updates, compile time reported separately. The overhead is
`100 * (median_variant / median_unsharded - 1)`; the issue's goal is <= 5 %. Then (`--stream
N`) each variant runs N updates back to back with one wait at the end, as `fit` does (host
work for the next update overlaps the device's current one): `stream_ms` an update and
`stream_overhead_pct`.

To tell where an overhead comes from, each variant also records (`diagnosis`):

* `dispatch_ms`: the median host time until the call returns (the update is then queued on
  an accelerator; on a CPU part of it may already have run);
* `device_batch_ms`: the median update with the batch already on the device in the
  variant's input shardings (no host batch transfer inside the call);
* `hlo`: instruction counts by opcode of the compiled (optimised) program and its
  `memory_analysis()`; `hlo_diff_vs_unsharded` lists the opcodes whose counts differ, so one
  run says whether the GPU compiled a different program for the mesh;
* variant `dp_arg_shardings`: the DP program jitted without `in_shardings` (taken from the
  placed state and a `shard_batch` batch), the other way to write the sharded step.

`--hlo-dir DIR` also writes each variant's optimised HLO text (gzip) there. Models: the nav
world model at `--preset` with 16 compact tokens (vocabulary 64,000) on token batches, and
(with `--models wm tok`) the target tokenizer at `--preset` on u8 images, both at the
trainers' default batch of 64 and their AdamW + schedule; random data.

    python -m benchmarks.sharding --preset small --out benchmarks/results/sharding_h100.json
"""

from __future__ import annotations

import argparse
import ast
import collections
import functools
import gzip
import os
import re
import statistics
import time

from wmplan import runtime

runtime.configure()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import report_header, write_report  # noqa: E402
from wmplan.tokenizers import registry as tok_registry  # noqa: E402
from wmplan.train import loop  # noqa: E402
from wmplan.train.optim import make_optimizer  # noqa: E402
from wmplan.train.runs import optim_config  # noqa: E402
from wmplan.train.sharding import batch_shardings, jit_sharded_step, make_mesh, shard_batch  # noqa: E402
from wmplan.train.state import TrainState  # noqa: E402
from wmplan.train.tokenizer import TokenizerRun  # noqa: E402
from wmplan.train.world_model import WorldModelRun  # noqa: E402
from wmplan.world_models import registry as wm_registry  # noqa: E402

VARIANTS = {"unsharded": (False, False), "dp": (True, False), "fsdp": (True, True)}
DIAGNOSTIC = ("dp_arg_shardings",)  # timed and reported, but not part of the goal
_OPCODE = re.compile(r"^\s*(?:ROOT\s+)?%?\S+\s*=\s*.*?\s([a-z][\w-]*)\(", re.M)
COMPACT = {"num_tokens": 16, "vocab_size": 64000, "levels": (8, 8, 8, 5, 5, 5)}


def _model(name: str, preset: str, batch: int, rng: np.random.Generator, overrides: dict):
    """(init_fn, loss_fn, optim, host batch of numpy arrays) as the trainers build them."""
    if name == "wm":
        wm = wm_registry.make_world_model("nav", preset, **{**COMPACT, **overrides})
        cfg = wm.config
        data = {
            "history": rng.integers(0, wm.vocab_size, (batch, cfg.context, cfg.num_tokens)),
            "action": rng.uniform(-0.3, 0.3, (batch, cfg.action_dim)).astype(np.float32),
            "next": rng.integers(0, wm.vocab_size, (batch, cfg.num_tokens)),
        }
        data = {k: v.astype(np.int32) if v.dtype == np.int64 else v for k, v in data.items()}
        run = WorldModelRun(kind="nav", preset=preset, batch_size=batch)
        return wm.init, wm.loss, optim_config(run), data
    tok = tok_registry.make_tokenizer("target", preset)
    size = tok.image_size
    data = {"image": rng.integers(0, 256, (batch, size, size, 3), dtype=np.uint8)}
    sample = np.zeros((1, size, size, 3), np.uint8)
    run = TokenizerRun(kind="target", preset=preset, batch_size=batch)
    return (lambda k: tok.init(k, sample)), tok.loss, optim_config(run), data


def fit_step_fn(optim, loss_fn, fsdp: bool):
    """`(tx, step_fn)` as `fit` builds them: AdamW, and the gradient norm fused unless the
    parameters are split over devices (`fsdp`); `step_fn(state, batch)` is unjitted."""
    tx = make_optimizer(optim, fused_norm=not fsdp)
    decay = optim.ema_decay if optim.ema_decay is not None else 0.0
    step_fn = functools.partial(
        loop.train_step, tx=tx, loss_fn=loss_fn, ema_decay=decay, fused_norm=not fsdp
    )
    return tx, step_fn


def _programs(init_fn, loss_fn, optim, data) -> dict:
    """fit's own state construction and compiled update for every variant.

    The state is initialised once (`jit(init)`, as `fit` does without a mesh) and copied
    into each variant's shardings (a copy program compiles in a fraction of the init's time).
    """
    tx = make_optimizer(optim)  # the state is the same with either norm (fit: FSDP unfused)
    keys = jax.random.split(jax.random.key(0))

    def init_state(k_init, k_state):
        return TrainState.create(init_fn(k_init), tx, k_state, ema=optim.ema_decay is not None)

    def step_fn_for(fsdp: bool):
        return fit_step_fn(optim, loss_fn, fsdp)[1]

    def copy(state, shardings):  # fresh buffers: each variant donates its own
        return jax.jit(lambda s: jax.tree.map(jnp.copy, s), out_shardings=shardings)(state)

    state0, out = None, {}
    for variant, (sharded, fsdp) in VARIANTS.items():
        mesh = make_mesh(1) if sharded else None
        abstract, shardings = loop._abstract_state(init_state, keys, mesh, fsdp)
        if state0 is None:
            state0 = state = jax.jit(init_state, out_shardings=shardings)(*keys)
        else:
            state = copy(state0, shardings)
        t0 = time.perf_counter()
        compiled, put, _ = loop._compile_step(step_fn_for(fsdp), abstract, shardings, data, mesh)
        out[variant] = {"state": state, "compiled": compiled, "put": put, "times": []}
        out[variant]["abstract"] = abstract
        out[variant]["compile_s"] = time.perf_counter() - t0
        print(f"  compiled {variant} in {out[variant]['compile_s']:.1f} s", flush=True)
        out[variant]["in_batch"] = batch_shardings(data, mesh) if sharded else None

    # DP without in_shardings (taken from the placed state and a `shard_batch` batch).
    mesh = make_mesh(1)
    _, shardings = loop._abstract_state(init_state, keys, mesh, False)
    jitted = jit_sharded_step(step_fn_for(False), mesh, shardings)
    put = functools.partial(shard_batch, mesh=mesh)
    t0 = time.perf_counter()
    compiled = jitted.lower(out["dp"]["abstract"], put(data)).compile()
    out["dp_arg_shardings"] = {
        "state": copy(state0, shardings),
        "compiled": compiled,
        "put": put,
        "times": [],
        "compile_s": time.perf_counter() - t0,
        "in_batch": out["dp"]["in_batch"],
    }
    arg_form = out["dp_arg_shardings"]
    print(f"  compiled dp_arg_shardings in {arg_form['compile_s']:.1f} s", flush=True)
    return out


def hlo_summary(compiled) -> dict:
    """Instruction counts by opcode of a compiled program and its memory analysis (bytes)."""
    text = compiled.as_text() or ""
    ops = collections.Counter(_OPCODE.findall(text))
    summary = {"instructions": int(sum(ops.values())), "ops": dict(sorted(ops.items()))}
    try:
        m = compiled.memory_analysis()
        summary["memory"] = {
            k: int(getattr(m, f"{k}_size_in_bytes"))
            for k in ("argument", "output", "alias", "temp", "generated_code")
        }
    except Exception as e:  # not every backend implements it
        summary["memory"] = {"error": f"{type(e).__name__}: {e}"}
    return summary


def hlo_diff(a: dict, b: dict) -> dict:
    """`{opcode: [count in a, count in b]}` for every opcode whose counts differ."""
    keys = sorted(set(a["ops"]) | set(b["ops"]))
    return {k: [a["ops"].get(k, 0), b["ops"].get(k, 0)] for k in keys
            if a["ops"].get(k, 0) != b["ops"].get(k, 0)}  # fmt: skip


def bench(
    name: str,
    preset: str,
    batch: int,
    repeats: int,
    warmup: int,
    overrides: dict | None = None,
    hlo_dir: str | None = None,
    stream: int = 0,
) -> dict:
    rng = np.random.default_rng(0)
    init_fn, loss_fn, optim, data = _model(name, preset, batch, rng, overrides or {})
    runs = _programs(init_fn, loss_fn, optim, data)
    for r in runs.values():
        r["dispatch"], r["device_times"] = [], []
        place = r["in_batch"] or jax.local_devices()[0]
        r["device_batch"] = jax.block_until_ready(jax.device_put(data, place))

    def update(r, batch=None):
        t0 = time.perf_counter()
        r["state"], metrics = r["compiled"](r["state"], r["put"](data) if batch is None else batch)
        t1 = time.perf_counter()
        jax.block_until_ready((r["state"], metrics))
        return t1 - t0, time.perf_counter() - t0

    t_start = time.perf_counter()
    print(f"  timing: {warmup} warm-up and {repeats} timed updates of each variant", flush=True)
    for _ in range(warmup):
        for r in runs.values():
            update(r)
            update(r, r["device_batch"])
    for _ in range(repeats):
        for r in runs.values():  # interleaved: drift hits every variant alike
            dispatch, total = update(r)
            r["times"].append(total)
            r["dispatch"].append(dispatch)
            r["device_times"].append(update(r, r["device_batch"])[1])

    def streamed_ms(r):  # as fit runs: back to back, one wait at the end
        t0 = time.perf_counter()
        for _ in range(stream):
            r["state"], metrics = r["compiled"](r["state"], r["put"](data))
        jax.block_until_ready((r["state"], metrics))
        return (time.perf_counter() - t0) / stream * 1e3

    if stream:
        print(f"  streaming {stream} updates of each variant ({time.perf_counter() - t_start:.1f} "
              "s of timing so far)", flush=True)  # fmt: skip
    for r in runs.values():
        r["stream_ms"] = streamed_ms(r) if stream else None
    out = {
        "model": "nav world model" if name == "wm" else "target tokenizer",
        "preset": preset,
        "batch": batch,
        "params": int(sum(x.size for x in jax.tree.leaves(runs["unsharded"]["state"].params))),
    }
    hlo = {}
    for variant, r in runs.items():
        t = r["times"]
        out[variant] = {
            "median_ms": statistics.median(t) * 1e3,
            "min_ms": min(t) * 1e3,
            "max_ms": max(t) * 1e3,
            "compile_s": r["compile_s"],
            "stream_ms": r["stream_ms"],
        }
        hlo[variant] = hlo_summary(r["compiled"])
        if hlo_dir:
            os.makedirs(hlo_dir, exist_ok=True)
            path = os.path.join(hlo_dir, f"{name}_{preset}_{variant}.hlo.txt.gz")
            with gzip.open(path, "wt") as f:
                f.write(r["compiled"].as_text() or "")
    base = out["unsharded"]["median_ms"]
    out["overhead_pct"] = {v: 100 * (out[v]["median_ms"] / base - 1) for v in ("dp", "fsdp")}
    out["diagnosis"] = {
        v: {
            "dispatch_ms": statistics.median(r["dispatch"]) * 1e3,
            "device_batch_ms": statistics.median(r["device_times"]) * 1e3,
            "hlo": hlo[v],
            "hlo_diff_vs_unsharded": hlo_diff(hlo["unsharded"], hlo[v]),
        }
        for v, r in runs.items()
    }
    out["diagnosis"]["dp_arg_shardings_overhead_pct"] = 100 * (
        out["dp_arg_shardings"]["median_ms"] / base - 1
    )
    if stream:
        out["stream_overhead_pct"] = {
            v: 100 * (out[v]["stream_ms"] / out["unsharded"]["stream_ms"] - 1)
            for v in ("dp", "fsdp", *DIAGNOSTIC)
        }
    out["within_5pct"] = all(p <= 5.0 for p in out["overhead_pct"].values())
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", nargs="+", default=["wm", "tok"], choices=["wm", "tok"])
    p.add_argument("--preset", default="small", choices=["tiny", "small", "paper"])
    p.add_argument("--batch", type=int, default=64, help="the trainers' default batch")
    p.add_argument("--repeats", type=int, default=30, help="timed updates per variant")
    p.add_argument("--warmup", type=int, default=3, help="untimed updates after compile")
    p.add_argument(
        "--stream",
        type=int,
        default=50,
        help="then this many updates back to back per variant, one wait at the end (as fit)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a world-model config field, e.g. --set depth=1",
    )
    p.add_argument("--hlo-dir", default=None, help="write each variant's optimised HLO (gzip)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    overrides = {}
    for item in args.set:
        key, _, value = item.partition("=")
        overrides[key.strip()] = ast.literal_eval(value)
    report = {**report_header(), "args": vars(args), "results": []}
    print(f"device: {report['device']}, jax {report['jax']}")
    print(f"{'model':18s} {'preset':6s} {'unsharded ms':>12s} {'dp ms':>8s} {'fsdp ms':>8s} "
          f"{'dp %':>6s} {'fsdp %':>6s}")  # fmt: skip
    for name in args.models:
        r = bench(
            name, args.preset, args.batch, args.repeats, args.warmup, overrides, args.hlo_dir,
            args.stream,
        )  # fmt: skip
        report["results"].append(r)
        o = r["overhead_pct"]
        print(
            f"{r['model']:18s} {args.preset:6s} {r['unsharded']['median_ms']:12.3f} "
            f"{r['dp']['median_ms']:8.3f} {r['fsdp']['median_ms']:8.3f} "
            f"{o['dp']:+6.1f} {o['fsdp']:+6.1f}",
            flush=True,
        )
        for v, d in r["diagnosis"].items():
            if isinstance(d, dict):
                print(
                    f"  {v:10s} dispatch {d['dispatch_ms']:7.3f} ms, device batch "
                    f"{d['device_batch_ms']:8.3f} ms, {d['hlo']['instructions']} HLO "
                    f"instructions, differs from unsharded in {d['hlo_diff_vs_unsharded']}",
                    flush=True,
                )
        print(
            f"  dp without in_shardings: {r['diagnosis']['dp_arg_shardings_overhead_pct']:+.1f} %"
        )
        if args.stream:
            streamed = ", ".join(f"{v} {p:+.1f} %" for v, p in r["stream_overhead_pct"].items())
            print(f"  {args.stream} updates back to back: {streamed}", flush=True)
        write_report(report, args.out)  # partial results survive a timeout
    report["within_5pct"] = all(r["within_5pct"] for r in report["results"])
    write_report(report, args.out)
    return report


if __name__ == "__main__":
    main()
