"""Data-parallel scaling of the nav world model's training step over the devices of one host.

For each device count k (`--devices`, default 1, 2, 4, ... up to all), the update `fit` runs
(`loop._compile_step` on `make_mesh(k)`, AdamW, state donated; `--fsdp` splits parameters
too) at the same per-device batch (`--per-device-batch`, global batch k x that), timed as
`fit` runs it: `--updates` updates back to back, one wait at the end, after a compile and
`--warmup` updates. Throughput is examples/s; scaling efficiency
`throughput(k) / (k * throughput(1))` (issue 9's goal: >= 90 % at the `paper` preset).

With `--check` (default) each k > 1 also runs one update on the global batch of k devices
on a single device and compares it with the k-device update from the same state: loss,
gradient norm and the largest parameter difference (data parallelism sums the same
gradients in another order, so they agree to float rounding, not bit for bit).

    python -m benchmarks.scaling --preset paper --per-device-batch 32 --out scaling.json

On a CPU, emulated devices share the same cores, so only the check means anything there:
    XLA_FLAGS=--xla_force_host_platform_device_count=2 python -m benchmarks.scaling \\
        --preset tiny --per-device-batch 4 --updates 2
"""

from __future__ import annotations

import argparse
import ast
import time

from wmplan import runtime

runtime.configure()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import report_header, write_report  # noqa: E402
from benchmarks.sharding import _model, fit_step_fn  # noqa: E402
from wmplan.train import loop  # noqa: E402
from wmplan.train.sharding import make_mesh  # noqa: E402
from wmplan.train.state import TrainState  # noqa: E402


def _device_counts(requested: list[int] | None) -> list[int]:
    available = jax.device_count()
    if requested is None:
        counts, k = [], 1
        while k <= available:
            counts.append(k)
            k *= 2
        return counts
    bad = [k for k in requested if not 1 <= k <= available]
    if bad:
        raise ValueError(f"--devices: expected counts in 1..{available} (devices here), got {bad}")
    return sorted(set(requested))


def _program(init_fn, loss_fn, optim, data, k: int, fsdp: bool):
    """`(state, compiled, put)`: fit's state and update on a k-device mesh (k = 1: no mesh)."""
    tx, step_fn = fit_step_fn(optim, loss_fn, fsdp)
    keys = jax.random.split(jax.random.key(0))

    def init_state(k_init, k_state):
        return TrainState.create(init_fn(k_init), tx, k_state, ema=optim.ema_decay is not None)

    mesh = make_mesh(k) if k > 1 else None
    abstract, shardings = loop._abstract_state(init_state, keys, mesh, fsdp and k > 1)
    state = jax.jit(init_state, out_shardings=shardings)(*keys)
    compiled, put, _ = loop._compile_step(step_fn, abstract, shardings, data, mesh)
    return state, compiled, put


def _copy(state):  # fresh buffers: an update donates its state
    return jax.tree.map(jnp.copy, state)


def bench(preset: str, k: int, per_device: int, updates: int, warmup: int, fsdp: bool,
          check: bool, overrides: dict) -> dict:  # fmt: skip
    rng = np.random.default_rng(0)
    init_fn, loss_fn, optim, data = _model("wm", preset, per_device * k, rng, overrides)
    t0 = time.perf_counter()
    state, compiled, put = _program(init_fn, loss_fn, optim, data, k, fsdp)
    compile_s = time.perf_counter() - t0
    row = {"devices": k, "global_batch": per_device * k, "compile_s": compile_s}  # + init
    if check and k > 1:  # the same update on one device, from the same state
        _, one_compiled, one_put = _program(init_fn, loss_fn, optim, data, 1, fsdp)
        ref_state, ref_metrics = one_compiled(
            jax.device_put(_copy(state), jax.devices()[0]), one_put(data)
        )
        new_state, metrics = compiled(_copy(state), put(data))
        diff = jax.tree.map(
            lambda a, b: float(jnp.max(jnp.abs(jnp.asarray(a) - jax.device_put(b, a.sharding)))),
            new_state.params, ref_state.params,
        )  # fmt: skip
        row["check"] = {
            "loss": [float(metrics["loss"]), float(ref_metrics["loss"])],
            "grad_norm": [float(metrics["grad_norm"]), float(ref_metrics["grad_norm"])],
            "max_param_diff": max(jax.tree.leaves(diff)),
        }
    for _ in range(warmup):
        state, _ = compiled(state, put(data))
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    for _ in range(updates):  # as fit: back to back, one wait at the end
        state, metrics = compiled(state, put(data))
    jax.block_until_ready((state, metrics))
    row["update_ms"] = (time.perf_counter() - t0) / updates * 1e3
    row["examples_per_s"] = row["global_batch"] / row["update_ms"] * 1e3
    return row


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="small", choices=["tiny", "small", "paper"])
    p.add_argument("--devices", type=int, nargs="+", default=None, help="device counts k")
    p.add_argument("--per-device-batch", type=int, default=32)
    p.add_argument("--updates", type=int, default=50, help="timed updates back to back")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--fsdp", action="store_true", help="also split parameters over devices")
    p.add_argument("--no-check", dest="check", action="store_false")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a world-model config field, e.g. --set depth=1")  # fmt: skip
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    if args.per_device_batch < 1 or args.updates < 1 or args.warmup < 0:
        raise ValueError("--per-device-batch and --updates: expected >= 1, --warmup >= 0")
    overrides = {}
    for item in args.set:
        key, _, value = item.partition("=")
        overrides[key.strip()] = ast.literal_eval(value)
    counts = _device_counts(args.devices)
    report = {**report_header(), "args": vars(args), "results": []}
    print(f"device: {report['device']} x {jax.device_count()}, jax {report['jax']}")
    print(f"{'devices':>7s} {'batch':>6s} {'update ms':>10s} {'examples/s':>11s} "
          f"{'efficiency':>10s} {'compile s':>9s}  check (loss k / 1, max param diff)")  # fmt: skip
    base = None
    for k in counts:
        r = bench(args.preset, k, args.per_device_batch, args.updates, args.warmup, args.fsdp,
                  args.check, overrides)  # fmt: skip
        if k == 1:
            base = r["examples_per_s"]
        r["efficiency"] = r["examples_per_s"] / (k * base) if base else None
        report["results"].append(r)
        eff = f"{r['efficiency'] * 100:9.1f}%" if r["efficiency"] else f"{'-':>10s}"
        c = r.get("check")
        chk = f"{c['loss'][0]:.6f} / {c['loss'][1]:.6f}, {c['max_param_diff']:.2e}" if c else "-"
        print(f"{k:7d} {r['global_batch']:6d} {r['update_ms']:10.3f} {r['examples_per_s']:11.1f} "
              f"{eff} {r['compile_s']:9.1f}  {chk}", flush=True)  # fmt: skip
        write_report(report, args.out)  # partial results survive a timeout
    return report


if __name__ == "__main__":
    main()
