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
`JAX_COORDINATOR_ADDRESS`, `JAX_NUM_PROCESSES` and `JAX_PROCESS_ID` (or, with
`auto_detect=True`, letting JAX detect SLURM / Open MPI / TPU pods); it does nothing for one
process. Every process then feeds its own rows of each global batch: `process_slice` (a
contiguous block per process, which `shard_batch` reassembles with
`jax.make_array_from_process_local_data`), or `data_shard()` for a `WindowLoader` that reads
only this host's files. `is_primary()` marks the process that logs (metrics, bars, prints).

Batched rollouts (collection, closed-loop evaluation) shard with `map_batch`: a `shard_map`
over the data axis in which every device runs its share of the episodes, with no
communication until the results are gathered.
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
    "barrier",
    "batch_sharding",
    "batch_shardings",
    "check_batch_divisible",
    "data_shard",
    "initialize_distributed",
    "is_primary",
    "jit_sharded_step",
    "local_mesh",
    "make_mesh",
    "map_batch",
    "param_sharding",
    "process_rows",
    "process_slice",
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


def local_mesh(num_devices: int | None = None, axis: str = "data") -> Mesh:
    """`make_mesh` over this process's devices only (`jax.local_devices()`).

    For work that every process does on its own (data collection on several hosts: each
    process writes its own dataset shards), where `make_mesh()` would span every host.
    """
    return make_mesh(num_devices, axis, devices=jax.local_devices())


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


def batch_shardings(batch: Any, mesh: Mesh) -> Any:
    """The sharding of every leaf of a host-local batch: split along the leading axis over the
    data axis (`batch_sharding`), 0-d leaves replicated.

    Args:
        batch: a pytree of numpy/jax arrays with a common leading dimension `B_local` that the
            number of this process's mesh devices divides.
        mesh: a 1-D mesh.

    Raises:
        ValueError: a leading dimension the local device count does not divide (naming the
            leaf, the batch size and the device count).
    """
    sharding = batch_sharding(mesh)
    rep = replicated(mesh)
    local = _local_devices(mesh)

    def leaf(path, x):
        if np.ndim(x) == 0:
            return rep
        b = np.shape(x)[0]
        if b % local:
            name = jax.tree_util.keystr(path, simple=True, separator=".") or "<root>"
            raise ValueError(
                f"batch: batch size {b} (leading dimension of leaf {name!r}) is not divisible "
                f"by the {local} devices of the mesh's {_axis(mesh)!r} axis"
                + (" on this process" if jax.process_count() > 1 else "")
            )
        return sharding

    return jax.tree_util.tree_map_with_path(leaf, batch)


def shard_batch(batch: Any, mesh: Mesh) -> Any:
    """Host-local batch -> global arrays split along the leading axis over the data axis.

    Each process passes its own slice (e.g. a `WindowLoader` with `**data_shard()`); the global
    batch is the concatenation over processes in process order. One process: one batched
    `device_put`. (A jitted step with these input shardings also takes the host batch as it
    is, and on one process that is cheaper: `fit` does so.)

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
    shardings = batch_shardings(batch, mesh)
    if jax.process_count() == 1:
        return jax.device_put(batch, shardings)

    def put(x, s):
        if np.ndim(x) == 0:
            return jax.device_put(x, s)
        return jax.make_array_from_process_local_data(s, np.asarray(x))

    return jax.tree.map(put, batch, shardings)


def jit_sharded_step(
    step_fn: Callable[[Any, Any], tuple[Any, Any]],
    mesh: Mesh,
    state_shardings: Any,
    batch_shardings: Any = None,
) -> Any:
    """`jax.jit` of `step_fn(state, batch) -> (state, metrics)` on the mesh, state donated.

    Args:
        step_fn: e.g. `functools.partial(train_step, tx=tx, loss_fn=loss_fn)`.
        mesh: the mesh the shardings live on (metrics come back replicated on it).
        state_shardings: `state_sharding(abstract_state, mesh, ...)`: the output state's
            shardings (the input state must come in with the same ones: `shard_state`, or
            the previous step's output).
        batch_shardings: `None` (default): no `in_shardings` at all; the call takes the
            shardings of its arguments (a batch from `shard_batch`, a state already placed).
            A sharding (or tree of them, e.g. `batch_shardings(batch, mesh)`): explicit
            `in_shardings` for state and batch, and the call also takes a host (numpy)
            batch as it is; this is what `fit` uses on one process. Both compile the same
            program; which one costs less host time differed between two H100 machines
            (`benchmarks/sharding.py`, variant `dp_arg_shardings`; benchmarks/RESULTS.md).

    Returns:
        The jitted function (lower/compile it with the abstract state and the batch).
    """
    out_shardings = (state_shardings, replicated(mesh))
    if batch_shardings is None:
        return jax.jit(step_fn, out_shardings=out_shardings, donate_argnums=0)
    return jax.jit(
        step_fn,
        in_shardings=(state_shardings, batch_shardings),
        out_shardings=out_shardings,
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
    *,
    local_device_ids: Sequence[int] | None = None,
    auto_detect: bool = False,
) -> tuple[int, int]:
    """Joins the JAX distributed runtime when there is more than one process; else a no-op.

    Call it at the start of every process, before anything touches the devices. Arguments
    left `None` come from `$JAX_COORDINATOR_ADDRESS` (`host:port` of process 0),
    `$JAX_NUM_PROCESSES` and `$JAX_PROCESS_ID`. With more than one process all three are
    needed, unless `auto_detect`: then `jax.distributed.initialize` fills in what is missing
    from the cluster environment (SLURM, Open MPI, TPU pods). Without either (one process, or
    nothing set and no `auto_detect`) nothing is initialised. If the runtime is already up
    (initialised by the caller), this returns its process id and count.

    Args:
        coordinator: the coordinator's `host:port`.
        num_processes: the number of processes (one per host, normally).
        process_id: this process's index in `0..num_processes-1`.
        local_device_ids: the local devices this process uses (default: JAX's choice, i.e.
            `$JAX_LOCAL_DEVICE_IDS`, else all of them; under SLURM / Open MPI on GPUs JAX
            gives each process one GPU, its local rank's, unless this is set).
        auto_detect: let JAX detect the cluster when the explicit values are incomplete.

    Returns:
        `(process_id, num_processes)` of this process; `(0, 1)` without initialisation.

    Raises:
        ValueError: more than one process without a coordinator or process id (and no
            `auto_detect`), a process id out of range, or a cluster JAX cannot detect.
    """
    if jax.distributed.is_initialized():
        return jax.process_index(), jax.process_count()
    num = _env_int("num_processes", num_processes, _ENV_NUM_PROCESSES)
    pid = _env_int("process_id", process_id, _ENV_PROCESS_ID)
    coord = coordinator if coordinator is not None else os.environ.get(_ENV_COORDINATOR) or None
    ids = None if local_device_ids is None else [int(i) for i in local_device_ids]
    if num is not None and num < 1:
        raise ValueError(f"num_processes: expected an int >= 1, got {num}")
    if num == 1 or (num is None and not auto_detect):
        if pid not in (None, 0):
            raise ValueError(f"process_id: {pid} with a single process (expected 0)")
        return 0, 1
    if pid is not None and num is not None and not 0 <= pid < num:
        raise ValueError(f"process_id: expected 0..{num - 1}, got {pid}")
    if not auto_detect:
        if coord is None:
            raise ValueError(
                f"coordinator: required for {num} processes (or set ${_ENV_COORDINATOR}, or "
                "auto-detect a SLURM / Open MPI cluster)"
            )
        if pid is None:
            raise ValueError(
                f"process_id: required for {num} processes (or set ${_ENV_PROCESS_ID})"
            )
    try:
        jax.distributed.initialize(
            coordinator_address=coord,
            num_processes=num,
            process_id=pid,
            local_device_ids=ids,
        )
    except ValueError as e:
        raise ValueError(
            f"distributed: JAX could not start the distributed runtime ({e}); pass the "
            "coordinator, process count and id explicitly"
        ) from e
    return jax.process_index(), jax.process_count()


def is_primary() -> bool:
    """Whether this is process 0, the one that writes logs, configs and progress bars."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Waits until every process gets here (no-op with one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def process_rows(
    batch_size: int, process_index: int | None = None, process_count: int | None = None
) -> slice:
    """The rows of a global batch that one process feeds: the contiguous block
    `[p * b, (p + 1) * b)` with `b = batch_size // process_count`.

    Contiguous blocks in process order are what `shard_batch` (through
    `jax.make_array_from_process_local_data`) reassembles into the global batch on a mesh
    whose devices are ordered by process (`make_mesh`'s default, `jax.devices()`), so the
    global batch equals the one a single process would have built.

    Args:
        batch_size: rows of the global batch.
        process_index, process_count: default this process's (`jax.process_index()`,
            `jax.process_count()`); pass them to simulate other processes.

    Raises:
        ValueError: `batch_size` not divisible by `process_count`, or a bad index.
    """
    p = jax.process_index() if process_index is None else process_index
    n = jax.process_count() if process_count is None else process_count
    for name, value, lo in (("batch_size", batch_size, 1), ("process_count", n, 1)):
        if not isinstance(value, int | np.integer) or isinstance(value, bool) or value < lo:
            raise ValueError(f"{name}: expected an int >= {lo}, got {value!r}")
    if not isinstance(p, int | np.integer) or isinstance(p, bool) or not 0 <= p < n:
        raise ValueError(f"process_index: expected an int in 0..{n - 1}, got {p!r}")
    if batch_size % n:
        raise ValueError(
            f"batch_size: the global batch of {batch_size} is not divisible by the {n} processes"
        )
    b = batch_size // n
    return slice(int(p) * b, (int(p) + 1) * b)


def process_slice(
    batch: Any, process_index: int | None = None, process_count: int | None = None
) -> Any:
    """This process's rows (`process_rows`) of every leaf of a global host batch.

    Args:
        batch: a pytree of arrays with a common leading dimension (the global batch).
        process_index, process_count: as in `process_rows`.

    Returns:
        The same pytree, each leaf cut to this process's rows; with one process, `batch`.
    """
    n = jax.process_count() if process_count is None else process_count
    leaves = jax.tree.leaves(batch)
    if n == 1 or not leaves:
        return batch
    sizes = {int(np.shape(x)[0]) for x in leaves}
    if len(sizes) != 1:
        raise ValueError(f"batch: leaves have different leading dimensions {sorted(sizes)}")
    rows = process_rows(sizes.pop(), process_index, n)
    return jax.tree.map(lambda x: x[rows], batch)


def check_batch_divisible(name: str, size: int, mesh: Mesh) -> None:
    """ValueError naming `name` when `size` (episodes, batch) does not split over the mesh."""
    n = mesh.size
    if size % n:
        raise ValueError(
            f"{name}: {size} is not divisible by the {n} devices of the mesh's {_axis(mesh)!r} axis"
        )


def map_batch(fn: Callable, mesh: Mesh, in_specs: Any = None, out_specs: Any = None) -> Callable:
    """`fn` run by every device on its block of the batch axis (`jax.shard_map`).

    Every device sees the leading axis of its inputs cut to its `1 / mesh.size` share and
    returns its share of the outputs; nothing is communicated (e.g. a vmapped rollout over
    episodes: each device runs its episodes' scan). Call it under `jax.jit`. Inside `fn`,
    `jax.lax.axis_index(axis)` is this device's block index.

    Args:
        fn: the function of per-device blocks.
        mesh: a 1-D mesh.
        in_specs, out_specs: `PartitionSpec` trees, prefixes of the tuple of arguments / of
            the outputs (one `PartitionSpec` applies to all); default every argument / output
            split along its leading axis.

    Returns:
        The mapped function (global arrays in and out).
    """
    axis = _axis(mesh)
    split = PartitionSpec(axis)
    in_specs = split if in_specs is None else in_specs
    out_specs = split if out_specs is None else out_specs
    # check_vma off: MJX and the planners use primitives the replication checker does not know
    # about, and fn is per-device by construction.
    return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)


def data_shard() -> dict[str, int]:
    """`{"shard_index": process index, "shard_count": process count}` for `WindowLoader`."""
    return {"shard_index": jax.process_index(), "shard_count": jax.process_count()}
