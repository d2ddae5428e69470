"""A real two-process run of `fit` (2 processes x 2 CPU devices, JAX's distributed runtime
over localhost), checked against a one-process run: the same losses and parameters, one
writer of the logs, a checkpoint that restores on one device, and the per-process slices of
the batch. The run (`_multiprocess_worker.py`, both processes) and the one-process reference
are made once per session (`once`).
"""

import json
import os
import pathlib
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

from tests.train import _multiprocess_worker as worker
from tests.train._once import once
from wmplan.train import CheckpointManager, fit, read_metrics
from wmplan.train import sharding as sh
from wmplan.train.runs import restore_params

_ROOT = pathlib.Path(__file__).resolve().parents[2]
_WORKER = pathlib.Path(worker.__file__)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _two_processes(root: pathlib.Path) -> None:
    flags = [
        f
        for f in os.environ.get("XLA_FLAGS", "").split()
        if not f.startswith("--xla_force_host_platform_device_count")
    ]
    base = dict(os.environ)
    base.update(
        XLA_FLAGS=" ".join([*flags, "--xla_force_host_platform_device_count=2"]),
        JAX_PLATFORMS="cpu",
        JAX_COORDINATOR_ADDRESS=f"localhost:{_free_port()}",
        JAX_NUM_PROCESSES="2",
        PYTHONPATH=os.pathsep.join(p for p in (str(_ROOT), base.get("PYTHONPATH")) if p),
    )
    procs = [
        subprocess.Popen(
            [sys.executable, str(_WORKER), str(root)],
            env={**base, "JAX_PROCESS_ID": str(pid)},
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for pid in (0, 1)
    ]
    logs = []
    for p in procs:
        try:
            logs.append(p.communicate(timeout=240)[0])
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            pytest.fail("the two-process run timed out")
    assert all(p.returncode == 0 for p in procs), "\n\n".join(log[-3000:] for log in logs)
    # The same run in this process: one device, the global batches.
    state, history = fit(**worker.fit_args(str(root / "one_process")))
    flat = {jax.tree_util.keystr(k): np.asarray(v) for k, v in _leaves(state.params)}
    np.savez(root / "reference.npz", **flat)
    (root / "reference.json").write_text(json.dumps([r["loss"] for r in history]))


def _leaves(tree):
    return jax.tree_util.tree_flatten_with_path(tree)[0]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """(root, [result of process 0, of process 1], reference losses, reference params)."""
    root = once(tmp_path_factory, "multiprocess", _two_processes)
    results = [json.loads((root / f"result-{pid}.json").read_text()) for pid in (0, 1)]
    losses = json.loads((root / "reference.json").read_text())
    return root, results, losses, dict(np.load(root / "reference.npz"))


def test_two_processes_joined(run):
    results = run[1]
    for pid, r in enumerate(results):
        assert (r["pid"], r["count"], r["devices"], r["local"]) == (pid, 2, 4, 2)
        assert r["primary"] == (pid == 0)
        assert "mesh: required with 2 processes" in r["no_mesh_error"]


@pytest.mark.parametrize("mode", ["dp", "fsdp"])
def test_two_processes_match_one(run, mode):
    root, results, ref_losses, ref_params = run
    for r in results:  # both processes return the whole history
        np.testing.assert_allclose(r[mode]["losses"], ref_losses, rtol=1e-5, atol=1e-6)
        assert r[mode]["throughput_examples"] == pytest.approx(8)  # the global batch
    saved = np.load(root / "params.npz")
    for path, leaf in ref_params.items():
        np.testing.assert_allclose(saved[f"{mode}/{path}"], leaf, rtol=1e-4, atol=1e-5)
    kernel = results[1][mode]
    if mode == "fsdp":  # 1024 columns over 4 devices, 2 of them on each process
        assert kernel["kernel_spec"] == "P(None, 'data')"
        assert kernel["kernel_local_shards"] == [[16, 256], [16, 256]]
    else:
        assert kernel["kernel_spec"] == "P()"


def test_only_process_0_writes_logs(run):
    root = run[0]
    records = read_metrics(root / "dp" / "metrics.jsonl")
    assert [r["step"] for r in records] == [1, 2, 3]  # once each: one writer
    assert json.loads((root / "dp" / "config.json").read_text())["model"] == "mlp"
    events = list((root / "dp" / "tb").glob("*tfevents*")) if (root / "dp" / "tb").exists() else []
    assert len(events) <= 1, events  # (none when tensorboardX is not installed)
    assert not list((root / "dp").glob(".*.tmp-*"))


def test_two_process_checkpoint_restores_on_one_device(run):
    root, results, _, ref_params = run
    assert all(r["restored_diff"] < 1e-5 for r in results)  # restored on every process
    with CheckpointManager(root / "fsdp" / "checkpoints", create=False) as ckpt:
        assert ckpt.all_steps() == [worker.STEPS]
    params = restore_params(root / "fsdp", worker.init)  # saved on 4 devices, loaded on 1
    for path, leaf in _leaves(params):
        assert leaf.sharding.device_set == {jax.local_devices()[0]}
        key = jax.tree_util.keystr(path)
        np.testing.assert_allclose(np.asarray(leaf), ref_params[key], rtol=1e-4, atol=1e-5)


def test_process_slices_are_disjoint_and_cover_the_batch():
    batch = worker.global_batch(0)
    for count in (1, 2, 4):
        parts = [sh.process_slice(batch, p, count) for p in range(count)]
        rows = [sh.process_rows(8, p, count) for p in range(count)]
        covered = np.concatenate([np.arange(8)[r] for r in rows])
        np.testing.assert_array_equal(covered, np.arange(8))  # each row once, in order
        for key in batch:
            np.testing.assert_array_equal(np.concatenate([q[key] for q in parts]), batch[key])
    assert sh.process_slice(batch) is batch  # one process: untouched
    with pytest.raises(ValueError, match="not divisible by the 3 processes"):
        sh.process_rows(8, 0, 3)
    with pytest.raises(ValueError, match="process_index"):
        sh.process_rows(8, 2, 2)
    with pytest.raises(ValueError, match="leading dimensions"):
        sh.process_slice({"a": np.zeros(4), "b": np.zeros(2)}, 0, 2)
