"""What the multi-device test workers share: starting one in a fresh interpreter with N host
devices (`run_worker`, for the tests) and running its checks into one `RESULT {...}` line
(`report_checks`, for the workers). Standard library only: a worker imports it before JAX."""

import json
import os
import pathlib
import subprocess
import sys
import time
from collections.abc import Callable

_ROOT = pathlib.Path(__file__).resolve().parents[2]


def run_worker(worker: pathlib.Path, devices: int, **env_overrides: str) -> dict:
    """Runs `worker` with `devices` host devices; its `RESULT {...}` line as a dict."""
    env = dict(os.environ)
    flags = [
        f
        for f in env.get("XLA_FLAGS", "").split()  # keep conftest's flags, set the device count
        if not f.startswith("--xla_force_host_platform_device_count")
    ]
    env.update(
        XLA_FLAGS=" ".join([*flags, f"--xla_force_host_platform_device_count={devices}"]),
        JAX_PLATFORMS="cpu",
        PYTHONPATH=os.pathsep.join(p for p in (str(_ROOT), env.get("PYTHONPATH")) if p),
        **env_overrides,
    )
    for name in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        env.pop(name, None)
    proc = subprocess.run(
        [sys.executable, str(worker)], env=env, capture_output=True, text=True, timeout=300
    )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, f"worker failed:\n{proc.stdout}\n{proc.stderr[-4000:]}"
    return json.loads(lines[-1][len("RESULT ") :])


def report_checks(checks: dict[str, Callable[[], None]], results: dict) -> None:
    """Runs each check (it fills `results`); a crash is reported as `<name>_crashed` for the
    test to fail on; prints `RESULT {...}` with the per-check times under `_times`."""
    times = {}
    for name, fn in checks.items():
        t = time.perf_counter()
        try:
            fn()
        except Exception as e:  # noqa: BLE001 - reported to the test, which fails on it
            results[f"{name}_crashed"] = {"ok": False, "error": f"{type(e).__name__}: {e}"}
        times[name] = round(time.perf_counter() - t, 2)
    results["_times"] = times
    print("RESULT " + json.dumps(results, default=str), flush=True)
