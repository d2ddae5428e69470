"""Sharded collection and closed-loop evaluation on 4 CPU devices equal the unsharded runs.

`_sharded_runs_worker.py` runs every check once per session (`once`) in a fresh interpreter with
4 host devices and threefry keys (see its docstring) and reports JSON; the tests here assert
on its report. Argument checks that need no devices run in-process.
"""

import json
import pathlib

import pytest

from tests.planning.test_agent import dot_agent
from tests.planning.test_mpc import DotEnv
from tests.train._once import once
from tests.train._workers import run_worker
from wmplan.data import collect as collect_lib
from wmplan.planning import AgentConfig, mpc
from wmplan.train import sharding as sh

_WORKER = pathlib.Path(__file__).with_name("_sharded_runs_worker.py")


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    def produce(folder):
        result = run_worker(_WORKER, 4, JAX_DEFAULT_PRNG_IMPL="threefry2x32")
        (folder / "report.json").write_text(json.dumps(result))

    return json.loads((once(tmp_path_factory, "sharded_runs", produce) / "report.json").read_text())


def _check(report, name):
    crashed = {k: v for k, v in report.items() if k.endswith("_crashed")}
    assert not crashed, crashed
    assert name in report, sorted(report)
    assert report[name]["ok"], report[name]
    return report[name]


def test_sharded_closed_loop_equals_unsharded(report):
    r = _check(report, "closed_loop")
    assert r["max_diff"] == 0.0 and r["success_rate"] == 1.0
    # gathered onto every device; the 3 recorded episodes come from devices 0 and 1
    assert r["devices"] == 4 and r["spec"] == "P()"
    assert r["images"] == [3, 5, 21, 21, 3] and "info" in r["keys"]


def test_closed_loop_episodes_must_divide_devices(report):
    _check(report, "closed_loop_indivisible")


def test_sharded_collection_equals_unsharded(report):
    r = _check(report, "collect")
    assert r["max_diff"] == 0.0 and r["episodes"] == 7 and r["shards"] == [0, 1, 2]
    assert r["rollout_devices"] == 4 and r["rollout_shard_shape"] == [1, 4, 3]  # [E/4, T+1, 3]


def test_worker_time(report):
    assert sum(report["_times"].values()) < 45, report["_times"]


# -- in-process, one device -------------------------------------------------------------------


def test_mesh_arguments_are_checked():
    agent = dot_agent(AgentConfig(horizon=2, population=8, elites=2))
    with pytest.raises(ValueError, match="mesh"):
        mpc.make_closed_loop(DotEnv(), agent, episodes=2, max_steps=2, mesh="all")
    with pytest.raises(ValueError, match="mesh"):
        collect_lib.collect("nav", episodes=1, steps=1, out="unused", mesh=object())
    # one device: any episode count divides
    mpc.make_closed_loop(DotEnv(), agent, episodes=3, max_steps=1, mesh=sh.make_mesh(1))
