"""Timing, memory and report helpers shared by the latency suite.

A program is compiled ahead of time (`compile_program`: lower and compile timed separately,
the compiled executable's `memory_analysis()` read), then timed (`time_compiled`): warm-up
calls first, then `repeats` calls each under `block_until_ready`; median, mean, spread
(standard deviation, 10th / 90th percentiles, min, max) in milliseconds. A budget caps the
repeats of slow programs (at least `MIN_REPEATS`), and every timing records how many it ran.
"""

from __future__ import annotations

import datetime
import json
import os
import pathlib
import platform
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

MIN_REPEATS = 3


def report_header() -> dict[str, Any]:
    """Date, device kind and count, platform, jax / jaxlib versions, XLA flags of this run."""
    dev = jax.devices()[0]
    try:
        import jaxlib

        jaxlib_version = jaxlib.__version__
    except (ImportError, AttributeError):
        jaxlib_version = None
    return {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "device": dev.device_kind,
        "platform": dev.platform,
        "device_count": jax.device_count(),
        "jax": jax.__version__,
        "jaxlib": jaxlib_version,
        "python": platform.python_version(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def write_json(report: dict, path: str | os.PathLike | None) -> None:
    """Writes `report` as JSON to `path` atomically (no-op for None)."""
    if not path:
        return
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(report, indent=1, default=_jsonable))
    os.replace(tmp, path)


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def memory(compiled: Any) -> dict[str, int | None]:
    """Bytes of a compiled executable from XLA's `memory_analysis()`: temp, argument, output,
    alias and `total` = temp + argument + output - alias (aliased outputs reuse argument
    buffers): the program's peak device memory as XLA plans it."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # not every backend / version has it
        m = None
    if m is None:
        return {"temp": None, "argument": None, "output": None, "alias": None, "total": None}
    out = {
        name: int(getattr(m, f"{name}_size_in_bytes", 0) or 0)
        for name in ("temp", "argument", "output", "alias")
    }
    out["total"] = out["temp"] + out["argument"] + out["output"] - out["alias"]
    return out


def device_peak_bytes() -> int | None:
    """`peak_bytes_in_use` of the first device (GPU allocators report it; CPU: None). It is a
    high-water mark since the process started: it cannot be reset between programs."""
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:
        return None
    return int(stats["peak_bytes_in_use"]) if stats and "peak_bytes_in_use" in stats else None


def compile_program(fn: Callable, *args, options: dict | None = None, **jit_kwargs):
    """`(compiled, info)`: `jax.jit(fn).lower(*args).compile()` with info {"lower_s",
    "compile_s", "memory"}; call `compiled(*args)` (static arguments left out)."""
    jitted = jax.jit(fn, compiler_options=options, **jit_kwargs)
    t0 = time.perf_counter()
    lowered = jitted.lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    return compiled, {"lower_s": t1 - t0, "compile_s": t2 - t1, "memory": memory(compiled)}


def summarize_ms(times_s: list[float]) -> dict[str, float | int]:
    """Median, mean, std, p10, p90, min, max in ms of per-call times in seconds."""
    ms = np.asarray(times_s, np.float64) * 1e3
    return {
        "median_ms": float(np.median(ms)),
        "mean_ms": float(ms.mean()),
        "std_ms": float(ms.std(ddof=1)) if len(ms) > 1 else 0.0,
        "p10_ms": float(np.percentile(ms, 10)),
        "p90_ms": float(np.percentile(ms, 90)),
        "min_ms": float(ms.min()),
        "max_ms": float(ms.max()),
        "repeats": len(ms),
    }


def time_calls(
    call: Callable[[], Any], *, repeats: int, warmup: int = 1, budget_s: float = 0.0
) -> dict[str, float | int]:
    """Times `call()` (already compiled): `warmup` untimed calls, then up to `repeats` timed
    ones, each under `block_until_ready`. With `budget_s` > 0, fewer repeats (at least
    `MIN_REPEATS`) when `repeats` calls would take longer (estimated from the warm-up)."""
    t0 = time.perf_counter()
    for _ in range(max(1, warmup)):
        jax.block_until_ready(call())
    first = (time.perf_counter() - t0) / max(1, warmup)
    n = repeats
    if budget_s > 0 and first * repeats > budget_s:
        n = min(repeats, max(MIN_REPEATS, int(budget_s / max(first, 1e-9))))
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        jax.block_until_ready(call())
        times.append(time.perf_counter() - t0)
    out = summarize_ms(times)
    out["warmup_ms"] = first * 1e3
    return out


def timed_program(
    fn: Callable, *args, repeats: int, budget_s: float = 0.0, options: dict | None = None
) -> dict[str, Any]:
    """Compile `fn` for `args` (timed, with memory), then time it: one dict of both."""
    compiled, info = compile_program(fn, *args, options=options)
    t = time_calls(lambda: compiled(*args), repeats=repeats, budget_s=budget_s)
    return {**t, **info}


def output_paths(out: str | os.PathLike | None, stem: str) -> tuple[pathlib.Path | None, str]:
    """(JSON path, picture path prefix) of `--out`: a folder gets `<stem>.json` and
    `<stem>_<name>.png`; a path ending in .json is the JSON, pictures beside it."""
    if not out:
        return None, ""
    out = pathlib.Path(out)
    if out.suffix == ".json":
        return out, str(out.with_suffix("")) + "_"
    return out / f"{stem}.json", str(out / stem) + "_"


def compiler_options(opt_level: int | None) -> dict | None:
    """XLA options of `--xla-backend-opt-level` (None: the defaults)."""
    return None if opt_level is None else {"xla_backend_optimization_level": opt_level}


def arguments(args: Any) -> dict[str, Any]:
    """The parsed command-line arguments of a run, for its JSON (callables left out)."""
    return {k: v for k, v in vars(args).items() if not callable(v)}
