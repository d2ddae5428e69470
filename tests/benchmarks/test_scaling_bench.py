"""`benchmarks/scaling.py` and `wmplan bench planning --closed-loop-devices` on 2 emulated CPU
devices (in a fresh interpreter, as the device count is fixed at JAX's start), and the
scaling benchmark's argument check."""

import math
import pathlib

import pytest

from benchmarks import scaling
from tests.train._workers import run_worker


@pytest.fixture(scope="module")
def report():
    return run_worker(pathlib.Path(__file__).with_name("_scaling_worker.py"), 2)


def test_scaling_rows_on_two_devices(report):
    one, two = report["scaling"]
    assert (one["devices"], one["global_batch"]) == (1, 2)
    assert (two["devices"], two["global_batch"]) == (2, 4)  # the same per-device batch
    assert one["efficiency"] == 1.0 and "check" not in one
    for r in (one, two):
        assert r["update_ms"] > 0 and r["compile_s"] > 0
        assert math.isclose(r["examples_per_s"], r["global_batch"] / r["update_ms"] * 1e3)
    assert math.isclose(two["efficiency"], two["examples_per_s"] / (2 * one["examples_per_s"]))
    # the 2-device update equals the 1-device update of the same global batch and state
    (loss_k, loss_1), (norm_k, norm_1) = two["check"]["loss"], two["check"]["grad_norm"]
    assert math.isfinite(loss_k) and loss_k == pytest.approx(loss_1, rel=1e-5)
    assert norm_k > 0 and norm_k == pytest.approx(norm_1, rel=1e-4)
    assert 0 <= two["check"]["max_param_diff"] < 1e-5


def test_device_counts_beyond_the_host_are_refused():
    with pytest.raises(ValueError, match="--devices"):
        scaling.main(["--preset", "tiny", "--devices", "1", "64"])


def test_closed_loop_split_over_two_devices_matches_one(report):
    one, two = report["closed_loop"]["1"], report["closed_loop"]["2"]
    assert (one["devices"], two["devices"]) == (1, 2)
    assert one["episodes_run"] == two["episodes_run"] == 4
    # the same episode keys on one device and on two: the same outcomes
    assert two["success_rate"] == one["success_rate"]
    assert two["episodes_per_s"] > 0 and two["acts_per_s"] > 0
