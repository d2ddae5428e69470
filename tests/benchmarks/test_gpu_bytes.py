"""`benchmarks/gpu_bytes.py` (deviceless GPU compile): without the CUDA plugin it stops with
an error that says what to install; with it, it counts a tiny model's bytes."""

import importlib.util
import json
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _has_cuda_plugin() -> bool:
    try:
        return importlib.util.find_spec("jax_plugins.xla_cuda12") is not None
    except ModuleNotFoundError:  # no jax_plugins package at all
        return False


def test_gpu_bytes_runs_or_says_what_it_needs(tmp_path):
    out = tmp_path / "bytes.json"
    argv = [sys.executable, str(ROOT / "benchmarks" / "gpu_bytes.py"), "--presets", "tiny"]
    argv += ["--tokens", "8", "--rows", "4", "--dtype", "float32", "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), *sys.path])}
    done = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=600)
    if not _has_cuda_plugin():
        assert done.returncode == 2, done.stderr[-2000:]
        assert "jax-cuda12-plugin" in done.stderr and not out.exists()
        return
    assert done.returncode == 0, done.stderr[-2000:]
    (row,) = json.loads(out.read_text())["rows"]
    for piece in ("iteration", "history"):
        assert row[piece]["accessed"] > row[piece]["written"] > 0
    per_frame = row["steps"] * row["iteration"]["accessed"] + row["history"]["accessed"]
    assert row["plan_accessed"] == row["horizon"] * per_frame
    train = [*argv[:2], "--train", "target", "--presets", "tiny", "--batch-size", "2"]
    done = subprocess.run([*train, "--out", str(out)], capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    (row,) = json.loads(out.read_text())["rows"]
    assert row["train"] == "target" and row["accessed"] > row["written"] > 0
