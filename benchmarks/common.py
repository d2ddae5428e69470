"""Helpers shared by the benchmark scripts: timing with compile excluded, report I/O."""

from __future__ import annotations

import datetime
import json
import os
import statistics
import time

import jax


def time_fn(fn, *args, repeats: int) -> dict:
    """Compile + warm-up call, then `repeats` timed calls, each under `block_until_ready`.

    Returns:
      {"compile_s", "median_s", "min_s", "max_s"}.
    """
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return {
        "compile_s": compile_s,
        "median_s": statistics.median(times),
        "min_s": min(times),
        "max_s": max(times),
    }


def report_header() -> dict:
    """Date, device kind, platform and jax version of this run."""
    dev = jax.devices()[0]
    return {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "device": dev.device_kind,
        "platform": dev.platform,
        "jax": jax.__version__,
    }


def write_report(report: dict, path: str | None) -> None:
    """Writes `report` as JSON to `path` atomically (no-op when `path` is None)."""
    if not path:
        return
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(report, f, indent=1)
    os.replace(tmp, path)
    print("wrote", path)
