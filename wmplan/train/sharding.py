"""Data parallelism (optionally FSDP) over every device, on one host or several.

The one boundary module that places arrays on devices (STYLE: "the only place that jits and
shards is one boundary module"). `fit(..., mesh=make_mesh())` uses it; see docs/scaling.md.

* a 1-D `Mesh` with one axis (`"data"`) over the devices;
* batches are split along their leading axis over that axis (`batch_sharding`); on several
  hosts every process passes its own slice and `shard_batch` assembles the global array with
  `jax.make_array_from_process_local_data`;
* parameters are replicated (plain data parallelism: XLA all-reduces the gradients), or with
  `fsdp=True` every leaf of at least `min_size` elements is split along its largest axis that
  the device count divides (ZeRO-3 / FSDP, as big_vision's `fsdp` rule): XLA all-gathers it
  where it is used and reduce-scatters its gradient;
* the rule depends on a leaf's shape only, so the optimizer state (Adam's `mu`/`nu` and the
  EMA have the parameters' shapes) follows the parameters' shardings, and scalars (step,
  Adam's count) and PRNG keys are replicated.

Multi-host start: `initialize_distributed()` wraps `jax.distributed.initialize`, reading
`JAX_COORDINATOR_ADDRESS`, `JAX_NUM_PROCESSES` and `JAX_PROCESS_ID`; it does nothing for one
process. `data_shard()` gives the `WindowLoader(shard_index=, shard_count=)` of this process.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = [
    "batch_sharding",
    "data_shard",
    "initialize_distributed",
    "jit_sharded_step",
    "make_mesh",
    "param_sharding",
    "replicated",
    "shard_batch",
    "shard_state",
    "state_sharding",
]

# Leaves below this many elements stay replicated under FSDP: gathering a bias or a norm scale
# costs more latency than its memory is worth (big_vision uses 2**20 bytes; this is 64 KiB f32).
DEFAULT_MIN_SIZE = 2**14

_ENV_COORDINATOR = "JAX_COORDINATOR_ADDRESS"
_ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
_ENV_PROCESS_ID = "JAX_PROCESS_ID"


def make_mesh(
    num_devices: int | None = None,
    axis: str = "data",
    *,
    devices: Sequence[jax.Device] | None = None,
) -> Mesh:
    """A 1-D mesh over the first `num_devices` devices (all, across every host, by default).

    Args:
        num_devices: how many devices to use (default: all of `devices`).
        axis: the mesh axis name the batch is split over.
        devices: the devices to choose from (default `jax.devices()`, the global list).

    Returns:
        `Mesh(devices [num_devices], (axis,))`.

    Raises:
        ValueError: `num_devices` is not in `1..len(devices)`, or `axis` is not a str.
    """
    devs = list(jax.devices() if devices is None else devices)
    if num_devices is None:
        num_devices = len(devs)
    if (
        not isinstance(num_devices, int)
        or isinstance(num_devices, bool)
        or not 1 <= num_devices <= len(devs)
    ):
        raise ValueError(f"num_devices: expected an int in 1..{len(devs)}, got {num_devices!r}")
    if not isinstance(axis, str) or not axis:
        raise ValueError(f"axis: expected a non-empty str, got {axis!r}")
    return Mesh(np.asarray(devs[:num_devices]), (axis,))


def _axis(mesh: Mesh) -> str:
    if not isinstance(mesh, Mesh):
        raise ValueError(f"mesh: expected a jax.sharding.Mesh, got {type(mesh).__name__}")
    if len(mesh.axis_names) != 1:
        raise ValueError(f"mesh: expected a 1-D mesh (one data axis), got axes {mesh.axis_names}")
    return mesh.axis_names[0]


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Splits an array's leading (batch / episode) axis over the mesh's data axis."""
    return NamedSharding(mesh, PartitionSpec(_axis(mesh)))


def replicated(mesh: Mesh) -> NamedSharding:
    """A full copy of an array on every device of the mesh."""
    _axis(mesh)
    return NamedSharding(mesh, PartitionSpec())


def _is_key(x: Any) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _leaf_sharding(x: Any, mesh: Mesh, fsdp: bool, min_size: int) -> NamedSharding:
    shape = tuple(np.shape(x))
    if not fsdp or _is_key(x) or math.prod(shape) < min_size:
        return replicated(mesh)
    n = mesh.size
    # The largest divisible axis; on ties the last one (the output features of a kernel).
    axes = [i for i, d in enumerate(shape) if d % n == 0]
    if not axes:
        return replicated(mesh)
    best = max(axes, key=lambda i: (shape[i], i))
    spec = [None] * len(shape)
    spec[best] = _axis(mesh)
    return NamedSharding(mesh, PartitionSpec(*spec))


def param_sharding(
    params: Any, mesh: Mesh, *, fsdp: bool = False, min_size: int = DEFAULT_MIN_SIZE
) -> Any:
    """The sharding of every parameter leaf: replicated, or FSDP-split.

    Args:
        params: a pytree of arrays or `jax.ShapeDtypeStruct`s.
        mesh: a 1-D mesh (`make_mesh`).
        fsdp: split each leaf of at least `min_size` elements along its largest axis that
            `mesh.size` divides (leaves with no such axis stay replicated).
        min_size: see `fsdp`.

    Returns:
        A pytree of `NamedSharding` with the structure of `params`.
    """
    _axis(mesh)
    if not isinstance(min_size, int) or min_size < 1:
        raise ValueError(f"min_size: expected an int >= 1, got {min_size!r}")
    return jax.tree.map(lambda x: _leaf_sharding(x, mesh, fsdp, min_size), params)


def state_sharding(
    state: Any, mesh: Mesh, *, fsdp: bool = False, min_size: int = DEFAULT_MIN_SIZE
) -> Any:
    """The sharding tree of a whole train state (arrays or `jax.eval_shape` leaves).

    The rule of `param_sharding` is applied leaf by leaf: it depends on the shape only, so
    optimizer moments and the EMA get the sharding of their parameter; the step, Adam's count
    and the PRNG key (scalars) are replicated.
    """
    return param_sharding(state, mesh, fsdp=fsdp, min_size=min_size)


def shard_state(
    state: Any, mesh: Mesh, fsdp: bool = False, *, min_size: int = DEFAULT_MIN_SIZE
) -> Any:
    """Places a (single-device or host) state on the mesh with `state_sharding`.

    The result may share device buffers with `state` (donating it deletes `state` as well).
    Single process only for host values; on several hosts build the state under
    `jax.jit(init, out_shardings=state_sharding(...))` (as `fit` does) or restore it.
    """
    return jax.device_put(state, state_sharding(state, mesh, fsdp=fsdp, min_size=min_size))


def _local_devices(mesh: Mesh) -> int:
    return sum(d.process_index == jax.process_index() for d in mesh.devices.flat)


def shard_batch(batch: Any, mesh: Mesh) -> Any:
    """Host-local batch -> global arrays split along the leading axis over the data axis.

    Each process passes its own slice (e.g. a `WindowLoader` with `**data_shard()`); the global
    batch is the concatenation over processes in process order. One process: `device_put`.

    Args:
        batch: a pytree of numpy/jax arrays with a common leading dimension `B_local` that the
            number of this process's mesh devices divides; 0-d leaves are replicated.
        mesh: a 1-D mesh.

    Returns:
        The pytree of global `jax.Array`s with leading dimension `B_local * process_count`.

    Raises:
        ValueError: a leading dimension the local device count does not divide (naming the
            leaf, the batch size and the device count).
    """
    sharding = batch_sharding(mesh)
    rep = replicated(mesh)
    local = _local_devices(mesh)
    multi = jax.process_count() > 1

    def put(path, x):
        if np.ndim(x) == 0:
            return jax.device_put(x, rep)
        b = np.shape(x)[0]
        if b % local:
            name = jax.tree_util.keystr(path, simple=True, separator=".") or "<root>"
            raise ValueError(
                f"batch: batch size {b} (leading dimension of leaf {name!r}) is not divisible "
                f"by the {local} devices of the mesh's {_axis(mesh)!r} axis"
                + (" on this process" if multi else "")
            )
        if not multi:
            return jax.device_put(x, sharding)
        return jax.make_array_from_process_local_data(sharding, np.asarray(x))

    return jax.tree_util.tree_map_with_path(put, batch)


def jit_sharded_step(
    step_fn: Callable[[Any, Any], tuple[Any, Any]],
    mesh: Mesh,
    state_shardings: Any,
    batch_shardings: Any,
) -> Any:
    """`jax.jit` of `step_fn(state, batch) -> (state, metrics)` on the mesh, state donated.

    Args:
        step_fn: e.g. `functools.partial(train_step, tx=tx, loss_fn=loss_fn)`.
        mesh: the mesh the shardings live on (metrics come back replicated on it).
        state_shardings: `state_sharding(abstract_state, mesh, ...)`.
        batch_shardings: a sharding (or tree of them) for the batch, e.g. `batch_sharding(mesh)`.

    Returns:
        The jitted function (lower/compile it with the abstract state and the batch).
    """
    return jax.jit(
        step_fn,
        in_shardings=(state_shardings, batch_shardings),
        out_shardings=(state_shardings, replicated(mesh)),
        donate_argnums=0,
    )


def _env_int(name: str, value: int | None, env: str) -> int | None:
    if value is None:
        raw = os.environ.get(env)
        if raw is None or raw == "":
            return None
        try:
            return int(raw)
        except ValueError:
            raise ValueError(f"{name}: ${env} must be an int, got {raw!r}") from None
    if not isinstance(value, int) or isinstance(value, bool):
        raise ValueError(f"{name}: expected an int, got {value!r}")
    return value


def initialize_distributed(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
) -> tuple[int, int]:
    """Joins the JAX distributed runtime when there is more than one process; else a no-op.

    Call it at the start of every process, before anything touches the devices. Arguments
    left `None` come from `$JAX_COORDINATOR_ADDRESS` (`host:port` of process 0),
    `$JAX_NUM_PROCESSES` and `$JAX_PROCESS_ID`. With one process (or none of them set) nothing
    is initialised; call `jax.distributed.initialize()` yourself to use JAX's own cluster
    auto-detection (SLURM, Open MPI, TPU pods).

    Args:
        coordinator: the coordinator's `host:port`.
        num_processes: the number of processes (one per host, normally).
        process_id: this process's index in `0..num_processes-1`.

    Returns:
        `(process_id, num_processes)` of this process, e.g. for
        `WindowLoader(shard_index=..., shard_count=...)`; `(0, 1)` without initialisation.

    Raises:
        ValueError: more than one process without a coordinator or process id, or a process
            id out of range.
    """
    num = _env_int("num_processes", num_processes, _ENV_NUM_PROCESSES)
    pid = _env_int("process_id", process_id, _ENV_PROCESS_ID)
    coord = coordinator if coordinator is not None else os.environ.get(_ENV_COORDINATOR) or None
    if num is None or num == 1:
        if pid not in (None, 0):
            raise ValueError(f"process_id: {pid} with a single process (expected 0)")
        return 0, 1
    if num < 1:
        raise ValueError(f"num_processes: expected an int >= 1, got {num}")
    if coord is None:
        raise ValueError(f"coordinator: required for {num} processes (or set ${_ENV_COORDINATOR})")
    if pid is None:
        raise ValueError(f"process_id: required for {num} processes (or set ${_ENV_PROCESS_ID})")
    if not 0 <= pid < num:
        raise ValueError(f"process_id: expected 0..{num - 1}, got {pid}")
    if not jax.distributed.is_initialized():
        jax.distributed.initialize(coordinator_address=coord, num_processes=num, process_id=pid)
    return jax.process_index(), jax.process_count()


def data_shard() -> dict[str, int]:
    """`{"shard_index": process index, "shard_count": process count}` for `WindowLoader`."""
    return {"shard_index": jax.process_index(), "shard_count": jax.process_count()}
