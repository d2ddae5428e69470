"""Sharded collection and closed-loop evaluation on 4 CPU devices, run by test_sharded_runs.py.

Like `_sharding_worker.py`, this runs in a fresh interpreter with
`--xla_force_host_platform_device_count=4` and prints one line `RESULT {check: {"ok": ...}}`.
It runs under threefry, the library's default PRNG: every draw of an episode is a function
of its own key there, so a device's block of episodes draws what the whole batch would
(the suite's rbg PRNG gives different bits when the batch is split).

Collection uses a pure-JAX stand-in task (`DotTask`: the dot world of
tests/planning/test_mpc.py with a random-walk exploration policy) in place of the registry,
so the real `collect` code path (padding, shards, files) runs in seconds instead of MJX's
half-minute compile.
"""

import dataclasses
import os
import sys
import tempfile

if "jax" in sys.modules:  # pragma: no cover - the device count must be set before import
    raise RuntimeError("_sharded_runs_worker must run in a fresh interpreter")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from tests.planning.test_agent import FAST, dot_agent  # noqa: E402
from tests.planning.test_mpc import DotEnv  # noqa: E402
from tests.train._workers import report_checks  # noqa: E402
from wmplan.data import collect as collect_lib  # noqa: E402
from wmplan.envs.base import ScriptedPolicy  # noqa: E402
from wmplan.planning import AgentConfig, mpc  # noqa: E402
from wmplan.train import sharding as sh  # noqa: E402

_E, _T = 8, 4  # closed-loop episodes (2 per device) and steps
_EPISODES, _STEPS, _PER_SHARD = 7, 3, 3  # collection: shards of 3, 3, 1; batches padded to 4


@dataclasses.dataclass(frozen=True)
class _DotConfig:
    image_size: int = 21


class _RandomWalk(ScriptedPolicy):
    def init(self, key, state):
        return jax.random.uniform(key, (3,), minval=-0.1, maxval=0.1)  # a per-episode drift

    def act(self, key, state, pstate):
        return pstate + jax.random.uniform(key, (3,), minval=-0.1, maxval=0.1), pstate


class DotTask(DotEnv):
    """DotEnv with what `collect` reads off a task (name, config, bounds, specs, policy)."""

    name = "dot"
    config = _DotConfig()
    dt = 0.25
    action_low, action_high = -np.asarray(DotEnv.high), np.asarray(DotEnv.high)

    def reset(self, key):
        state = super().reset(key)
        layout = jax.random.randint(jax.random.fold_in(key, 7), (), 0, 100)
        return state.replace(info={**state.info, "layout_id": layout})

    def observation_spec(self):
        return {
            "image": jax.ShapeDtypeStruct((21, 21, 3), jnp.uint8),
            "pose": jax.ShapeDtypeStruct((3,), jnp.float32),
        }

    def exploration_policy(self):
        return _RandomWalk()


def _key(seed):
    return jax.random.key(seed, impl="threefry2x32")


def _compare(a, b):
    """(all equal, max abs float difference) over two trees of arrays."""
    a, b = jax.device_get(a), jax.device_get(b)
    same = jax.tree.map(lambda x, y: bool(np.array_equal(np.asarray(x), np.asarray(y))), a, b)
    diff = jax.tree.map(
        lambda x, y: (
            float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
            if np.size(x)
            else 0.0
        ),
        a,
        b,
    )
    return all(jax.tree.leaves(same)), max(jax.tree.leaves(diff), default=0.0)


def check_closed_loop(results):
    agent = dot_agent(AgentConfig(horizon=2, population=16, elites=4, iterations=2, rollouts=1))
    kw = dict(
        episodes=_E,
        max_steps=_T,
        tolerance=0.15,
        compiler_options=FAST,
        record_images=3,
        record_info=("cost",),
    )
    key = _key(0)
    ref = mpc.make_closed_loop(DotEnv(), agent, **kw)(key)
    run = mpc.make_closed_loop(DotEnv(), agent, mesh=sh.make_mesh(4), **kw)
    out = run(key)
    same, diff = _compare(out, ref)
    new_params = jax.tree.map(lambda x: x * 1.0, agent.params)  # same shapes: no recompile
    again = run(key, new_params)
    same_again, _ = _compare(again, ref)
    results["closed_loop"] = {
        "ok": same and same_again and sorted(out) == sorted(ref),
        "max_diff": diff,
        "keys": sorted(out),
        "devices": len(out["poses"].sharding.device_set),
        "spec": str(out["poses"].sharding.spec),
        "success_rate": float(out["success_rate"]),
        "images": list(out["images"].shape),
    }
    try:
        mpc.make_closed_loop(DotEnv(), agent, episodes=6, max_steps=2, mesh=sh.make_mesh(4))
        results["closed_loop_indivisible"] = {"ok": False, "error": None}
    except ValueError as e:
        msg = str(e)
        ok = "episodes" in msg and "6" in msg and "4 devices" in msg
        results["closed_loop_indivisible"] = {"ok": ok, "error": msg}


def check_collect(results, tmp):
    collect_lib.registry.make = lambda task, **overrides: DotTask()  # the stand-in task
    collect_lib._cached_rollout.cache_clear()
    kw = dict(episodes=_EPISODES, steps=_STEPS, seed=5, episodes_per_shard=_PER_SHARD)
    ref = collect_lib.collect("dot", out=f"{tmp}/plain", progress=False, **kw)
    sharded = collect_lib.collect("dot", out=f"{tmp}/sharded", progress=False,
                                  mesh=sh.local_mesh(4), **kw)  # fmt: skip
    ok = ref.num_episodes == sharded.num_episodes == _EPISODES
    ok = ok and ref.shard_indices == sharded.shard_indices
    diffs = []
    for e in range(_EPISODES):
        a, b = ref.episode(e), sharded.episode(e)
        same, d = _compare(
            (a["obs"], a["action"], a["episode_id"], a["layout_id"]),
            (b["obs"], b["action"], b["episode_id"], b["layout_id"]),
        )
        ok = ok and same
        diffs.append(d)
    moved = float(np.abs(ref.episode(0)["action"]).sum())  # the policy really acted
    # The rollout itself: 4 episodes, one per device, gathered by device_get.
    task = DotTask()
    rollout = collect_lib.make_rollout(task, task.exploration_policy(), _STEPS, sh.make_mesh(4))
    keys = collect_lib.episode_keys(5, jnp.arange(4, dtype=jnp.int32))
    obs, _, _, _ = rollout(keys)
    results["collect"] = {
        "ok": ok and moved > 0,
        "max_diff": max(diffs),
        "episodes": sharded.num_episodes,
        "shards": sharded.shard_indices,
        "rollout_devices": len(obs["pose"].sharding.device_set),
        "rollout_shard_shape": list(obs["pose"].addressable_shards[0].data.shape),
    }


def main():
    assert jax.device_count() == 4, jax.devices()
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        checks = {
            "closed_loop": lambda: check_closed_loop(results),
            "collect": lambda: check_collect(results, tmp),
        }
        report_checks(checks, results)


if __name__ == "__main__":
    main()
