"""The benchmark scripts' helpers, over `wmplan.bench.timing` (the latency suite's): timing
with compile excluded, the run header, atomic JSON reports."""

from __future__ import annotations

import time

import jax

from wmplan.bench import timing


def time_fn(fn, *args, repeats: int) -> dict:
    """The first call (compile + run) timed on its own, then `timing.time_calls` (one warm-up,
    `repeats` timed calls, each under `block_until_ready`).

    Returns:
      {"compile_s", "median_s", "min_s", "max_s"}.
    """
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    t = timing.time_calls(lambda: fn(*args), repeats=repeats)
    return {
        "compile_s": compile_s,
        "median_s": t["median_ms"] / 1e3,
        "min_s": t["min_ms"] / 1e3,
        "max_s": t["max_ms"] / 1e3,
    }


report_header = timing.report_header  # date, device, platform, versions, XLA flags


def write_report(report: dict, path: str | None) -> None:
    """Writes `report` as JSON to `path` atomically (no-op when `path` is None)."""
    if path:
        timing.write_json(report, path)
        print("wrote", path)
