"""wmplan.train.sharding and fit(mesh=...) on 4 CPU devices, checked in one subprocess.

The host device count is fixed when JAX starts and this process has started it, so
`_sharding_worker.py` runs every multi-device check once (module fixture) in a fresh
interpreter with `--xla_force_host_platform_device_count=4` and reports JSON; the tests here
assert on its report. Single-process helpers are tested in-process.
"""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.train._workers import run_worker
from wmplan.train import sharding as sh

_WORKER = pathlib.Path(__file__).with_name("_sharding_worker.py")


@pytest.fixture(scope="module")
def report():
    return run_worker(_WORKER, 4, JAX_DEFAULT_PRNG_IMPL="rbg")


def _check(report, name):
    crashed = {k: v for k, v in report.items() if k.endswith("_crashed")}
    assert not crashed, crashed
    assert name in report, sorted(report)
    assert report[name]["ok"], report[name]
    return report[name]


@pytest.mark.parametrize("mode", ["dp", "fsdp"])
def test_sharded_step_matches_single_device(report, mode):
    r = _check(report, f"step_{mode}")
    assert r["devices"] == 4
    # Dense_0/kernel is [16, 1024] = 2**14 elements: split over its 1024 axis only under FSDP,
    # and Adam's mu follows it; the [1024, 1] head is below the threshold and replicated.
    if mode == "fsdp":
        assert r["kernel_spec"] == r["mu_spec"] == "P(None, 'data')"
        assert r["kernel_shard_shape"] == [16, 256]
    else:
        assert r["kernel_spec"] == r["mu_spec"] == "P()"
    assert r["head_spec"] == "P()"


@pytest.mark.parametrize("mode", ["dp", "fsdp"])
def test_fit_with_mesh_matches_fit_without(report, mode):
    r = _check(report, f"fit_{mode}")
    assert r["step"] == 3 and r["devices"] == 4
    assert r["kernel_spec"] == ("P(None, 'data')" if mode == "fsdp" else "P()")


@pytest.mark.parametrize("devices", [1, 2])
def test_checkpoint_from_4_devices_restores_on_fewer(report, devices):
    r = _check(report, f"restore_{devices}")
    assert r["devices"] == devices and r["diff"] == 0.0


def test_fit_resumes_on_another_device_count(report):
    r = _check(report, "resume_2")
    assert r["step"] == 4 and r["devices"] == 2


def test_fit_rejects_batch_not_divisible_by_devices(report):
    _check(report, "bad_batch")


def test_sharded_vmapped_eval_matches_unsharded(report):
    r = _check(report, "vmap_eval")
    assert r["devices"] == 4 and r["shard_shape"] == [2]  # 8 episodes over 4 devices


def test_worker_helpers_and_time(report):
    _check(report, "helpers")
    assert sum(report["_times"].values()) < 60, report["_times"]


# -- in-process, one device -------------------------------------------------------------------


def test_param_sharding_rule():
    mesh = sh.make_mesh(1)
    params = {
        "big": jax.ShapeDtypeStruct((8, 4096), np.float32),
        "small": jax.ShapeDtypeStruct((8,), np.float32),
    }
    dp = sh.param_sharding(params, mesh)
    assert all(s.spec == jax.sharding.PartitionSpec() for s in jax.tree.leaves(dp))
    fsdp = sh.param_sharding(params, mesh, fsdp=True)
    assert fsdp["big"].spec == jax.sharding.PartitionSpec(None, "data")
    assert fsdp["small"].spec == jax.sharding.PartitionSpec()


def test_initialize_distributed_validates(monkeypatch):
    for name in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        monkeypatch.delenv(name, raising=False)
    assert sh.initialize_distributed() == (0, 1)
    monkeypatch.setenv("JAX_NUM_PROCESSES", "2")
    with pytest.raises(ValueError, match="coordinator"):
        sh.initialize_distributed(process_id=0)
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "localhost:1234")
    with pytest.raises(ValueError, match="process_id"):
        sh.initialize_distributed()
    with pytest.raises(ValueError, match="process_id"):
        sh.initialize_distributed(process_id=2)
    with pytest.raises(ValueError, match="num_devices"):
        sh.make_mesh(jax.device_count() + 1)


def test_batch_shardings_and_a_host_batch_into_the_sharded_step():
    mesh = sh.make_mesh(1)
    batch = {"x": np.arange(6, dtype=np.float32).reshape(3, 2), "t": np.float32(2.0)}
    shardings = sh.batch_shardings(batch, mesh)
    assert shardings == {"x": sh.batch_sharding(mesh), "t": sh.replicated(mesh)}
    fn = lambda s, b: (s + 1, {"m": jnp.sum(b["x"]) * b["t"]})  # noqa: E731
    state0 = jax.device_put(jnp.zeros(()), sh.replicated(mesh))
    # explicit in_shardings (what fit does on one process): the numpy batch goes in as it is
    step = sh.jit_sharded_step(fn, mesh, sh.replicated(mesh), shardings)
    state, metrics = step(state0, batch)
    assert float(state) == 1.0 and float(metrics["m"]) == 30.0
    # no in_shardings: the shardings of the placed state and of a shard_batch batch
    step = sh.jit_sharded_step(fn, mesh, sh.replicated(mesh))
    state, metrics = step(state, sh.shard_batch(batch, mesh))
    assert float(state) == 2.0 and float(metrics["m"]) == 30.0
    assert state.sharding == sh.replicated(mesh)


def test_shard_batch_single_device():
    mesh = sh.make_mesh(1)
    batch = {"x": np.ones((3, 2), np.float32), "t": np.float32(1.0)}
    out = sh.shard_batch(batch, mesh)
    assert out["x"].shape == (3, 2) and out["x"].sharding == sh.batch_sharding(mesh)
    assert out["t"].sharding == sh.replicated(mesh)
