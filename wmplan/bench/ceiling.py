"""The device's measured matmul ceiling: the compute floor a plan is compared with.

One square matrix product of side `size` (default 8192 on an accelerator, 1024 on CPU) per
precision, jitted, timed like every other program of the suite (compile excluded, median of
`repeats`), 2 size^3 FLOPs a call:

* "bfloat16": bf16 inputs and output (the accumulation is XLA's: f32 on GPU);
* "float32": f32 at JAX's default precision, what an f32 model's matmuls run at (on
  Ampere / Hopper GPUs XLA uses TF32 tensor cores for it);
* "float32_highest": f32 at `Precision.HIGHEST` (full FP32 arithmetic), for reference.

`against_floor(flops, ms, tflops)` sets a measured time against the time a program of that
many matmul FLOPs would take at the ceiling of its compute dtype.

The memory ceiling (`bandwidth_ceiling`, in `ceilings(...)["memory"]`): `passes` (8)
elementwise passes `x * a + b` over an f32 array of `bandwidth_bytes` (default 1 GiB on an
accelerator, 64 MiB on CPU) in one `fori_loop`, each reading the array and writing it back
in place: 2 x passes x the array's bytes a call (the loop keeps one call's output allocation,
which on CPU costs page faults, from being the thing timed).
`against_bandwidth(bytes, ms, gbps)` is the memory counterpart of `against_floor`, for
programs whose bytes moved (XLA's "bytes accessed") rather than their FLOPs bound them.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from wmplan.bench import timing

PRECISIONS = ("bfloat16", "float32", "float32_highest")


def default_size() -> int:
    return 1024 if jax.default_backend() == "cpu" else 8192


def default_bandwidth_bytes() -> int:
    return (64 if jax.default_backend() == "cpu" else 1024) * 2**20


def matmul_ceiling(
    size: int | None = None, *, repeats: int = 20, precisions=PRECISIONS
) -> dict[str, Any]:
    """{"size", "<precision>": {"tflops", "median_ms", ...}} for each of `precisions`."""
    size = default_size() if size is None else size
    out: dict[str, Any] = {"size": size, "flops_per_call": 2.0 * size**3}
    for name in precisions:
        dtype = jnp.bfloat16 if name == "bfloat16" else jnp.float32
        precision = jax.lax.Precision.HIGHEST if name == "float32_highest" else None
        ka, kb = jax.random.split(jax.random.key(0))
        a = jax.random.normal(ka, (size, size), jnp.float32).astype(dtype)
        b = jax.random.normal(kb, (size, size), jnp.float32).astype(dtype)
        t = timing.timed_program(
            lambda x, y, p=precision: jnp.dot(x, y, precision=p), a, b, repeats=repeats
        )
        t.pop("memory")
        out[name] = {**t, "tflops": out["flops_per_call"] / (t["median_ms"] * 1e-3) / 1e12}
        del a, b
    return out


def bandwidth_ceiling(
    array_bytes: int | None = None, *, repeats: int = 20, passes: int = 8
) -> dict[str, Any]:
    """{"array_bytes", "passes", "bytes_per_call", "median_ms", ..., "gbps"}: the device's
    measured memory bandwidth, from `passes` elementwise passes over `array_bytes`."""
    array_bytes = default_bandwidth_bytes() if array_bytes is None else array_bytes
    if array_bytes < 4:
        raise ValueError(f"array_bytes must be >= 4 (one f32), got {array_bytes}")
    if passes < 1:
        raise ValueError(f"passes must be >= 1, got {passes}")
    x = jnp.ones((array_bytes // 4,), jnp.float32)  # f32 [n]

    def sweep(v):  # f32 [n] -> f32 [n], `passes` reads and writes of v
        return jax.lax.fori_loop(0, passes, lambda _, u: u * 1.5 + 0.25, v)

    t = timing.timed_program(sweep, x, repeats=repeats)
    t.pop("memory")
    moved = 2 * passes * x.size * 4  # a read and a write a pass
    del x
    return {
        "array_bytes": array_bytes,
        "passes": passes,
        "bytes_per_call": moved,
        **t,
        "gbps": moved / (t["median_ms"] * 1e-3) / 1e9,
    }


def ceilings(
    size: int | None = None, *, repeats: int = 20, bandwidth_bytes: int | None = None
) -> dict[str, Any]:
    """The matmul ceilings (`matmul_ceiling`) with the memory bandwidth under "memory"."""
    out = matmul_ceiling(size, repeats=repeats)
    out["memory"] = bandwidth_ceiling(bandwidth_bytes, repeats=repeats)
    return out


def ceiling_gbps(ceiling: dict[str, Any] | None) -> float | None:
    """The measured memory bandwidth in GB/s, or None (no ceiling, or one without it)."""
    if not ceiling or "memory" not in ceiling:
        return None
    return ceiling["memory"]["gbps"]


def against_bandwidth(num_bytes: float | None, measured_ms: float | None, gbps: float | None):
    """{"floor_ms", "over_floor", "achieved_gbps", "fraction"} of a program that moves
    `num_bytes` measured at `measured_ms`, against a `gbps` bandwidth (None where unknown)."""
    out: dict[str, float | None] = {
        "floor_ms": None,
        "over_floor": None,
        "achieved_gbps": None,
        "fraction": None,
    }
    if not num_bytes:
        return out
    if measured_ms:
        out["achieved_gbps"] = num_bytes / (measured_ms * 1e-3) / 1e9
    if gbps:
        out["floor_ms"] = num_bytes / (gbps * 1e9) * 1e3
        if measured_ms:
            out["over_floor"] = measured_ms / out["floor_ms"]
            out["fraction"] = out["achieved_gbps"] / gbps
    return out


def ceiling_tflops(ceiling: dict[str, Any] | None, dtype: str) -> float | None:
    """The measured TFLOP/s of a compute dtype ("float32" | "bfloat16"), or None."""
    if not ceiling or dtype not in ceiling:
        return None
    return ceiling[dtype]["tflops"]


def against_floor(flops: float, measured_ms: float | None, tflops: float | None) -> dict:
    """{"floor_ms", "over_floor" (measured / floor), "achieved_tflops", "fraction"} of a
    program of `flops` matmul FLOPs measured at `measured_ms`, against a `tflops` ceiling."""
    out: dict[str, float | None] = {
        "floor_ms": None,
        "over_floor": None,
        "achieved_tflops": None,
        "fraction": None,
    }
    if measured_ms:
        out["achieved_tflops"] = flops / (measured_ms * 1e-3) / 1e12
    if tflops:
        out["floor_ms"] = flops / (tflops * 1e12) * 1e3
        if measured_ms and flops > 0:
            out["over_floor"] = measured_ms / out["floor_ms"]
            out["fraction"] = out["achieved_tflops"] / tflops
    return out


def run(args) -> dict:
    """`wmplan bench ceiling`: the three matmul ceilings and the memory bandwidth, printed and
    written to `ceiling.json`."""
    json_path, _ = timing.output_paths(args.out, "ceiling")
    report = {**timing.report_header(), "args": timing.arguments(args)}
    report["ceiling"] = c = ceilings(args.ceiling_size or None, repeats=args.repeats)
    print(f"device: {report['device']} ({report['platform']}), jax {report['jax']}")
    for name in PRECISIONS:
        t = c[name]
        print(
            f"{name:16s} {c['size']}^3: {t['median_ms']:9.3f} ms (p10 {t['p10_ms']:.3f}, "
            f"p90 {t['p90_ms']:.3f}) = {t['tflops']:8.2f} TFLOP/s"
        )
    m = c["memory"]
    print(
        f"{'memory':16s} {m['array_bytes'] / 2**20:.0f} MiB in+out: {m['median_ms']:9.3f} ms "
        f"= {m['gbps']:8.1f} GB/s"
    )
    timing.write_json(report, json_path)
    if json_path:
        print("wrote", json_path)
    return report
