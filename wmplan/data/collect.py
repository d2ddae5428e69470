"""Batched data collection: thousands of MJX environments in one jitted scan, written to disk.

Every episode is a pure function of `(seed, episode_id)`: its key is
`fold_in(key(seed), episode_id)`, from which the task draws its layout, start and goal and the
scripted exploration policy draws its behaviour. So the data does not depend on the batch
size or on how a run was interrupted, and a resumed collection skips the shards already on
disk and writes exactly the episodes an uninterrupted run would have written.

Shard `k` holds episodes `[k * E, (k + 1) * E)` with `E = episodes_per_shard`, which is also
the number of environments stepped in parallel; the last shard's batch is padded to `E` (the
padding episodes are dropped) so one compiled program serves every shard.

Sharded (`collect(..., mesh=)`): the episode keys of a shard are split over the mesh's
devices and every device runs the scan of its block of episodes (`sharding.map_batch`, no
communication); the batch is padded up to a multiple of the device count. Episodes are still
functions of `(seed, episode_id)`, so the data equals the one-device collection's. On several
processes (`jax.distributed`) each process collects the shards `k` with
`k % process_count == process_index` on its own devices (a `local_mesh()`), process 0 writes
the metadata first, and all return once every shard is on disk.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from wmplan.data import format as fmt
from wmplan.envs import registry
from wmplan.envs.base import MjxEnv, ScriptedPolicy
from wmplan.train import sharding


def episode_keys(seed: int, episode_ids: jax.Array) -> jax.Array:
    """Keys [E] of episodes `episode_ids` i32 [E] of a collection seeded by `seed`."""
    base = jax.random.key(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(episode_ids)


def make_rollout(
    env: MjxEnv, policy: ScriptedPolicy, steps: int, mesh: jax.sharding.Mesh | None = None
) -> Callable:
    """A jitted function running one batch of episodes.

    Args:
      env, policy: the task and its exploration policy (vmapped over episodes).
      steps: actions per episode.
      mesh: a 1-D mesh (`wmplan.train.sharding.make_mesh`) to split the episodes over its
        devices, each running the scan of its block; E must then be a multiple of its size.
        None: one device.

    Returns:
      `rollout(keys [E]) -> (obs {k: [E, steps + 1, ...]}, action f32 [E, steps, A],
      layout_id i32 [E], metrics {k: f32 [E, steps]})`; with a mesh the outputs are split
      over its devices along E (`jax.device_get` gathers them).
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")

    def episode(key):
        k_reset, k_policy, k_run = jax.random.split(key, 3)
        state = env.reset(k_reset)
        pstate = policy.init(k_policy, state)

        def body(carry, k):
            state, pstate = carry
            action, pstate = policy.act(k, state, pstate)
            state = env.step(state, action)
            return (state, pstate), (state.obs, action, state.metrics)

        _, (obs, action, metrics) = jax.lax.scan(
            body, (state, pstate), jax.random.split(k_run, steps)
        )
        obs = jax.tree.map(lambda first, rest: jnp.concatenate([first[None], rest]), state.obs, obs)
        layout = state.info.get("layout_id", jnp.int32(-1))
        return obs, action, layout, metrics

    if mesh is None:
        return jax.jit(jax.vmap(episode))
    split = sharding.batch_sharding(mesh)
    return jax.jit(
        sharding.map_batch(jax.vmap(episode), mesh), in_shardings=split, out_shardings=split
    )


@functools.lru_cache(maxsize=8)
def _cached_rollout(task: str, overrides: tuple, steps: int, mesh=None):
    """(env, jitted rollout) per task config (and mesh), so repeated collections compile once."""
    env = registry.make(task, **dict(overrides))
    return env, make_rollout(env, env.exploration_policy(), steps, mesh)


def _check_local_mesh(mesh: jax.sharding.Mesh) -> None:
    if not isinstance(mesh, jax.sharding.Mesh):
        raise ValueError(f"mesh: expected a jax.sharding.Mesh or None, got {type(mesh).__name__}")
    me = jax.process_index()
    if any(d.process_index != me for d in mesh.devices.flat):
        raise ValueError(
            "mesh: collection runs per process and needs a mesh of this process's devices "
            "(sharding.local_mesh()); each process collects its own shards"
        )


def dataset_metadata(env: MjxEnv, *, seed: int, episodes: int, steps: int, per_shard: int):
    """The metadata.json content of a collection (see docs/data_format.md)."""
    spec = env.observation_spec()
    return {
        "task": env.name,
        "source": "collect",
        "config": dataclasses.asdict(env.config),
        "dt": env.dt,
        "action_low": env.action_low.tolist(),
        "action_high": env.action_high.tolist(),
        "action_names": list(
            getattr(env, "action_names", [f"a{i}" for i in range(env.action_size)])
        ),
        "obs": {k: {"shape": list(v.shape), "dtype": str(v.dtype)} for k, v in spec.items()},
        "seed": int(seed),
        "episodes_per_shard": int(per_shard),
        "num_episodes": int(episodes),
        "extra": {"steps": int(steps), "policy": "exploration"},
    }


def collect(
    task: str,
    *,
    episodes: int,
    steps: int,
    out: str,
    seed: int = 0,
    episodes_per_shard: int = 256,
    env_overrides: dict[str, Any] | None = None,
    progress: bool = True,
    mesh: jax.sharding.Mesh | None = None,
) -> fmt.Dataset:
    """Collects `episodes` episodes of `steps` steps of `task` into the dataset at `out`.

    Resumes: shards already complete on disk are kept, the rest are (re)written; a dataset
    at `out` made with different settings raises `ValueError` naming the differing field.

    Args:
      task: a registered task name.
      episodes, steps: how many episodes, of how many actions each.
      out: the dataset directory.
      seed: the collection seed (episode `i` is a function of `(seed, i)`).
      episodes_per_shard: episodes per shard, also the environments stepped at once.
      env_overrides: task config fields to override.
      progress: show a tqdm bar (process 0 only).
      mesh: a 1-D mesh of this process's devices (`sharding.local_mesh()`) to split each
        shard's episodes over; the batch is padded to a multiple of its size (the padding
        episodes are dropped). The data does not depend on it. None: one device.

    Returns:
      The dataset, opened for reading.
    """
    for name, value, lo in (
        ("episodes", episodes, 1),
        ("steps", steps, 1),
        ("episodes_per_shard", episodes_per_shard, 1),
    ):
        if not isinstance(value, int) or isinstance(value, bool) or value < lo:
            raise ValueError(f"{name} must be an int >= {lo}, got {value!r}")
    frozen = tuple(
        sorted(
            (k, tuple(v) if isinstance(v, list) else v) for k, v in (env_overrides or {}).items()
        )
    )
    if mesh is not None:
        _check_local_mesh(mesh)
    env, rollout = _cached_rollout(task, frozen, steps, mesh)
    per_shard = min(episodes_per_shard, episodes)
    # Environments stepped at once: the shard, padded to a multiple of the device count.
    devices = 1 if mesh is None else mesh.size
    batch = -(-per_shard // devices) * devices
    meta = dataset_metadata(env, seed=seed, episodes=episodes, steps=steps, per_shard=per_shard)
    primary, procs = sharding.is_primary(), jax.process_count()
    if primary:  # on several hosts: one writer of the metadata, the others then check it
        fmt.create_dataset(out, meta)
    sharding.barrier("wmplan.collect.metadata")
    if not primary:
        fmt.create_dataset(out, meta)
    num_shards = -(-episodes // per_shard)
    mine = [s for s in range(num_shards) if s % procs == jax.process_index()]
    todo = sorted(set(mine) - set(fmt.complete_shards(out)))
    if todo:
        bar = tqdm(
            total=len(todo) * per_shard,
            unit="ep",
            desc=f"collect {task}",
            disable=not (progress and primary),
        )
        t0 = time.perf_counter()
        for shard in todo:
            ids = np.arange(shard * per_shard, shard * per_shard + batch)
            obs, action, layout, _ = jax.device_get(
                rollout(episode_keys(seed, jnp.asarray(ids, jnp.int32)))
            )
            # Padding episodes (past the shard or past the last episode) are dropped.
            keep = ids < min((shard + 1) * per_shard, episodes)
            eps = fmt.episodes_from_batch(
                {k: v[keep] for k, v in obs.items()},
                action[keep],
                ids[keep].astype(np.int64),
                np.asarray(layout)[keep].astype(np.int64),
            )
            fmt.write_shard(out, shard, fmt.pack_episodes(eps))
            bar.update(per_shard)
            rate = bar.n * steps / max(time.perf_counter() - t0, 1e-9)
            bar.set_postfix(env_steps_per_s=f"{rate:,.0f}")
        bar.close()
    sharding.barrier("wmplan.collect.done")  # every process's shards are on disk
    return fmt.Dataset(out)
