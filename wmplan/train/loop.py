"""The generic training loop shared by the tokenizer, world-model and IDM trainers.

`train_step` is a pure function `(state, batch) -> (state, metrics)` once `tx` and `loss_fn`
are bound; `fit` is the one place that jits it (AOT-compiled once, train state donated),
restores the latest checkpoint of the run directory, logs and checkpoints.

Exact resume. A run interrupted after its checkpoint at step k and restarted with the same
arguments produces bit-identical parameters to an uninterrupted run (on the same device and
JAX build), because everything an update depends on is a function of the step:

* the key of update `s` is `fold_in(state.rng, s)` (`state.rng` itself never changes);
* the learning rate is a function of the step (`OptimConfig.total_steps`, not `fit(steps=)`);
* the data: pass `batches` as a function of the step, `batches(s) -> batch`, rather than an
  iterator. An iterator is accepted but is *not* rewound or skipped on resume (the caller owns
  its position; save it through `CheckpointManager.save(extra=...)` if needed).

Sharding plugs into `fit` only (`fit(..., mesh=make_mesh(), fsdp=...)`, see
`wmplan.train.sharding` and docs/scaling.md): `state_shardings` becomes the sharding tree of
the state (replicated or FSDP `NamedSharding`s), each batch is split over the mesh's data axis,
and both go to `jax.jit(..., in_shardings=..., out_shardings=...)` and to the abstract tree that
checkpoints restore into (so a run resumes on another device count). `train_step` itself does
not change. Without a mesh everything stays on the first local device, as before.

Several processes (one per host, after `sharding.initialize_distributed`): every process calls
`fit` with the same arguments, its own slice of each batch (`sharding.process_slice`) and a
mesh over every process's devices (`make_mesh()`); checkpoints are saved and restored by all
of them together, while `config.json`, `metrics.jsonl`, TensorBoard and the progress bar are
process 0's alone (the others keep their records in memory and return the same history).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import pathlib
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import optax
from tqdm.auto import tqdm

from wmplan.train.checkpoint import CheckpointManager, _atomic_write_text, normalize_config
from wmplan.train.logging import MetricsLog, tensorboard_writer
from wmplan.train.optim import OptimConfig, global_norm, make_optimizer, make_schedule
from wmplan.train.sharding import (
    batch_shardings,
    is_primary,
    jit_sharded_step,
    shard_batch,
    state_sharding,
)
from wmplan.train.state import TrainState

__all__ = ["fit", "train_step"]

LossFn = Callable[[Any, Any, jax.Array], tuple[jax.Array, dict[str, jax.Array]]]

_RESERVED = ("step", "time", "lr", "steps_per_sec", "throughput", "compile_time")


def train_step(
    state: TrainState,
    batch: Any,
    tx: optax.GradientTransformation,
    loss_fn: LossFn,
    *,
    ema_decay: float | jax.Array = 0.999,
    fused_norm: bool = True,
) -> tuple[TrainState, dict[str, jax.Array]]:
    """One optimizer update. Pure: jit it with `tx`, `loss_fn` bound (e.g. `functools.partial`).

    Args:
        state: the current state; its update index is `state.step`.
        batch: a pytree of arrays, passed to `loss_fn` unchanged.
        tx: the optimizer that built `state.opt_state`.
        loss_fn: `(params, batch, key) -> (loss f32 [], metrics {name: scalar})`; `key` is
            `fold_in(state.rng, state.step)`.
        ema_decay: see `TrainState.apply_gradients` (ignored without `ema_params`).
        fused_norm: `grad_norm` as one reduction over the concatenated gradients
            (`optim.global_norm`); False for parameters sharded over devices (FSDP).

    Returns:
        `(new_state, metrics)`: `metrics` holds `loss_fn`'s metrics plus `loss` and `grad_norm`
        (the global norm of the raw gradients, before clipping), all f32 [].

    Raises:
        ValueError (at trace time): a non-scalar loss or metric.
    """
    key = state.step_key()
    (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch, key)
    if jnp.shape(loss) != ():
        raise ValueError(f"loss_fn: the loss must be a scalar, got shape {jnp.shape(loss)}")
    if not isinstance(metrics, Mapping):
        raise ValueError(
            f"loss_fn: must return (loss, metrics dict), got metrics {type(metrics).__name__}"
        )
    for name, value in metrics.items():
        if jnp.shape(value) != ():
            raise ValueError(f"loss_fn: metric {name!r} must be a scalar, got {jnp.shape(value)}")
    new_state = state.apply_gradients(grads, tx, ema_decay=ema_decay)
    out = {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}
    out["loss"] = jnp.asarray(loss, jnp.float32)
    out["grad_norm"] = global_norm(grads, fused=fused_norm)
    return new_state, out


def _check_int(name: str, value: Any, minimum: int) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {value!r}")
    return value


def _batch_source(batches: Any) -> Callable[[int], Any]:
    if isinstance(batches, Mapping):
        raise ValueError(
            "batches: expected a function of the step or an iterator of batches, got a single "
            "dict (wrap it: `batches=lambda step: batch`)"
        )
    if callable(batches):
        return batches
    if isinstance(batches, Iterator):
        it = batches
    elif isinstance(batches, Iterable) and not isinstance(batches, str | bytes):
        it = iter(batches)
    else:
        raise ValueError(
            f"batches: expected Callable[[int], batch] or Iterator[batch], got "
            f"{type(batches).__name__}"
        )

    def get(step: int) -> Any:
        try:
            return next(it)
        except StopIteration:
            raise ValueError(f"batches: the iterator ran out before step {step}") from None

    return get


def _examples(batch: Any) -> int:
    leaves = jax.tree.leaves(batch)
    return int(jnp.shape(leaves[0])[0]) if leaves and jnp.ndim(leaves[0]) >= 1 else 1


def _scalar(name: str, value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"eval_fn: metric {name!r} is not a scalar ({value!r})") from None


def fit(
    *,
    init_fn: Callable[[jax.Array], Any],
    loss_fn: LossFn,
    batches: Callable[[int], Any] | Iterator[Any],
    optim: OptimConfig,
    steps: int,
    out: str | os.PathLike,
    config: Mapping[str, Any],
    seed: int,
    log_every: int = 100,
    ckpt_every: int = 1000,
    eval_fn: Callable[[TrainState], Mapping[str, Any]] | None = None,
    eval_every: int | None = None,
    progress: bool = True,
    max_to_keep: int | None = 3,
    allow_config_diff: Iterable[str] = (),
    tensorboard: bool = True,
    trainable: Callable[[Any], Any] | None = None,
    mesh: jax.sharding.Mesh | None = None,
    fsdp: bool = False,
) -> tuple[TrainState, list[dict[str, Any]]]:
    """Trains until `state.step == steps`, resuming from the latest checkpoint in `out`.

    Run directory::

        out/config.json        the run config: `config` plus {"fit": {"seed", "optim"}}
        out/metrics.jsonl      one record per logged step (see below)
        out/checkpoints/<s>/   orbax checkpoints (see wmplan.train.checkpoint)
        out/tb/                TensorBoard events (if `tensorboard` and tensorboardX imports)

    A record holds `step` (updates done), `time` (unix seconds), `lr` (of that update), `loss`,
    `grad_norm`, `loss_fn`'s metrics (of the logged update itself, not a window average),
    `steps_per_sec` and `throughput` (examples/s, where examples = the leading dimension of
    the batch's first leaf) over the window since the previous record excluding compilation,
    checkpointing and evaluation, `compile_time` (seconds, first record of each call) and
    `eval/<name>` at evaluation steps. Records are written every `log_every` steps, every
    `eval_every` steps and at `steps`.

    Args:
        init_fn: `key -> params`. Called under `jax.eval_shape` first (shapes only), then
            jitted once when there is no checkpoint to restore.
        loss_fn: `(params, batch, key) -> (loss f32 [], {name: f32 []})`, traced once.
        batches: `batches(step) -> batch` (preferred: exact resume), or an iterator of
            batches (not repositioned on resume). Every batch must have the structure,
            shapes and dtypes of the first one: the step is compiled once for them.
        optim: optimizer config; its `total_steps` sets the schedule and `ema_decay` the EMA.
        steps: train until this many updates are done in total (counting restored ones);
            a later call with a larger `steps` continues the run.
        out: the run directory (created if missing).
        config: the run's full config (JSON-serialisable; the key "fit" is reserved). Saved
            beside every checkpoint; on resume it must equal the saved one except for the
            fields in `allow_config_diff`.
        seed: seeds parameter init (`split(key(seed))[0]`) and `state.rng` (`[1]`).
        log_every, ckpt_every: record / checkpoint every this many steps (and at `steps`).
        eval_fn: `state -> {name: scalar}`, called on the host at evaluation steps; it must not
            keep references to `state`'s arrays (the next update donates them).
        eval_every: evaluation period; required with `eval_fn`.
        progress: show a tqdm bar.
        max_to_keep: checkpoints kept (None: all).
        allow_config_diff: dotted config paths allowed to differ from the checkpoint's (e.g.
            "fit.optim.total_steps" to extend a schedule, or a logging field of `config`).
        tensorboard: also write TensorBoard events when tensorboardX is importable.
        trainable: optional `params -> bool pytree`; leaves marked False are frozen (their
            updates are zeroed, so weight decay cannot shrink them either).
        mesh: a 1-D mesh (`wmplan.train.sharding.make_mesh`) to train data-parallel over its
            devices: each batch (this process's slice, on several hosts) is split over its
            axis, so its size must be a multiple of the (local) device count. None: one device.
            Required, and spanning every process, when there is more than one process.
        fsdp: with `mesh`, also split large parameters (and their optimizer state) over the
            devices (`sharding.param_sharding(fsdp=True)`).

    Returns:
        `(state, history)`: the state after `steps` updates and the run's records (those of
        earlier calls up to the restored step, then this call's).

    Raises:
        ValueError: a bad argument (named), a config that differs from the checkpoint's, a
            checkpoint ahead of `steps`, a batch unlike the first, or several processes
            without a mesh over all of them.
    """
    for name, fn in (("init_fn", init_fn), ("loss_fn", loss_fn)):
        if not callable(fn):
            raise ValueError(f"{name}: expected a callable, got {type(fn).__name__}")
    if not isinstance(optim, OptimConfig):
        raise ValueError(f"optim: expected an OptimConfig, got {type(optim).__name__}")
    _check_int("steps", steps, 1)
    _check_int("seed", seed, 0)
    _check_int("log_every", log_every, 1)
    _check_int("ckpt_every", ckpt_every, 1)
    if eval_fn is not None and not callable(eval_fn):
        raise ValueError(f"eval_fn: expected a callable or None, got {type(eval_fn).__name__}")
    if (eval_fn is None) != (eval_every is None):
        raise ValueError("eval_every: must be given exactly when eval_fn is")
    if eval_every is not None:
        _check_int("eval_every", eval_every, 1)
    if not isinstance(out, str | os.PathLike):
        raise ValueError(f"out: expected a path, got {type(out).__name__}")
    user_config = normalize_config(config, name="config")
    if "fit" in user_config:
        raise ValueError('config: the key "fit" is reserved (fit adds seed and optim there)')
    if isinstance(allow_config_diff, str):
        raise ValueError("allow_config_diff: expected a collection of dotted paths, got a str")
    allow = tuple(allow_config_diff)
    if mesh is not None and not isinstance(mesh, jax.sharding.Mesh):
        raise ValueError(f"mesh: expected a jax.sharding.Mesh or None, got {type(mesh).__name__}")
    if not isinstance(fsdp, bool) or (fsdp and mesh is None):
        raise ValueError(f"fsdp: expected a bool, and True only with a mesh, got {fsdp!r}")
    _check_processes(mesh)
    primary = is_primary()
    get_batch = _batch_source(batches)
    run_config = {**user_config, "fit": {"seed": seed, "optim": dataclasses.asdict(optim)}}

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tx = make_optimizer(optim, trainable, fused_norm=not fsdp)  # FSDP: no gathering norm
    schedule = make_schedule(optim)
    init_key, state_key = jax.random.split(jax.random.key(seed))

    def init_state(k_init: jax.Array, k_state: jax.Array) -> TrainState:
        return TrainState.create(init_fn(k_init), tx, k_state, ema=optim.ema_decay is not None)

    abstract, state_shardings = _abstract_state(init_state, (init_key, state_key), mesh, fsdp)

    ckpt = CheckpointManager(out / "checkpoints", max_to_keep=max_to_keep)
    try:
        start = ckpt.latest_step()
        if start is not None:
            if start > steps:
                raise ValueError(
                    f"steps: {steps} is behind the latest checkpoint (step {start}) in {out}"
                )
            state = ckpt.restore(abstract, start, config=run_config, allow_diff=allow)
            if int(state.step) != start:
                raise ValueError(
                    f"out: checkpoint {start} in {out} holds a state at step {int(state.step)}"
                )
        else:
            start = 0
            state = jax.jit(init_state, out_shardings=state_shardings)(init_key, state_key)
        if primary:
            _atomic_write_text(out / "config.json", json.dumps(run_config, indent=2) + "\n")
        log = MetricsLog(out / "metrics.jsonl", resume_step=start, write=primary)
        if start == steps:
            log.close()
            return state, log.records
        tb = tensorboard_writer(out / "tb", resume_step=start) if tensorboard and primary else None
        try:
            state = _run(
                state=state,
                abstract=abstract,
                state_shardings=state_shardings,
                tx=tx,
                loss_fn=loss_fn,
                ema_decay=optim.ema_decay if optim.ema_decay is not None else 0.0,
                schedule=schedule,
                get_batch=get_batch,
                start=start,
                steps=steps,
                log_every=log_every,
                ckpt_every=ckpt_every,
                eval_fn=eval_fn,
                eval_every=eval_every,
                progress=progress and primary,
                ckpt=ckpt,
                run_config=run_config,
                log=log,
                tb=tb,
                mesh=mesh,
                fsdp=fsdp,
            )
        finally:
            log.close()
            if tb is not None:
                tb.close()
        return state, log.records
    finally:
        ckpt.close()


def _check_processes(mesh: jax.sharding.Mesh | None) -> None:
    """With several processes, `fit` needs a mesh over the devices of every one of them."""
    count = jax.process_count()
    if count == 1:
        return
    if mesh is None:
        raise ValueError(
            f"mesh: required with {count} processes (pass sharding.make_mesh(), which spans "
            "every host's devices); without it every process would train its own copy"
        )
    spanned = {d.process_index for d in mesh.devices.flat}
    if len(spanned) != count:
        raise ValueError(
            f"mesh: spans the devices of processes {sorted(spanned)} of {count}; with several "
            "processes the mesh must include devices of every process (sharding.make_mesh())"
        )


def _abstract_state(init_state, keys, mesh, fsdp):
    """`(abstract, shardings)`: the state's shapes (`eval_shape`, with shardings attached) and
    its sharding tree (the first local device, or the mesh rule). Shapes first, never run."""
    abstract = jax.eval_shape(init_state, *keys)
    if mesh is None:
        device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        state_shardings = jax.tree.map(lambda _: device, abstract)
    else:
        state_shardings = state_sharding(abstract, mesh, fsdp=fsdp)
    abstract = jax.tree.map(
        lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, state_shardings
    )
    return abstract, state_shardings


def _compile_step(step_fn, abstract, state_shardings, first_batch, mesh):
    """The update program of `fit`: `(compiled, put, batch)`.

    `put(host batch) -> call argument`, `compiled(state, batch) -> (state, metrics)`
    AOT-compiled for `abstract` and `batch = put(first_batch)`, the state donated.
    `benchmarks/sharding.py` times exactly this program with and without a mesh.

    On one process `put` is the identity with a mesh too: the compiled call places the host
    batch by its input shardings. A `device_put` of each leaf first (`shard_batch`) cost
    ~1.3 ms of host time a step on a CPU (3 leaves, the previous update still running), and
    on an H100 the form without `in_shardings` and with `shard_batch` (benchmark variant
    `dp_arg_shardings`) was +9 / +10 % where this one was -1 / -0.5 % (one machine, two
    runs; another machine measured this form at +25 %: benchmarks/RESULTS.md, issue 8).
    Several processes must assemble global arrays from their slices, so there `put` is
    `shard_batch`.
    """
    identity = lambda b: b  # noqa: E731
    if mesh is None:
        put = identity
        jitted = jax.jit(step_fn, donate_argnums=0, out_shardings=(state_shardings, None))
    else:
        in_batch = batch_shardings(first_batch, mesh)  # also checks divisibility
        put = identity if jax.process_count() == 1 else functools.partial(shard_batch, mesh=mesh)
        jitted = jit_sharded_step(step_fn, mesh, state_shardings, in_batch)
    batch = put(first_batch)
    # AOT: compiled once for these shapes; a batch of other shapes raises instead of
    # recompiling silently.
    return jitted.lower(abstract, batch).compile(), put, batch


def _run(
    *,
    state,
    abstract,
    state_shardings,
    tx,
    loss_fn,
    ema_decay,
    schedule,
    get_batch,
    start,
    steps,
    log_every,
    ckpt_every,
    eval_fn,
    eval_every,
    progress,
    ckpt,
    run_config,
    log,
    tb,
    mesh,
    fsdp,
) -> TrainState:
    """The host loop of `fit` from `start` to `steps` (arguments as there)."""
    step_fn = functools.partial(
        train_step, tx=tx, loss_fn=loss_fn, ema_decay=ema_decay, fused_norm=not fsdp
    )
    first = get_batch(start)
    t = time.perf_counter()
    compiled, put, batch = _compile_step(step_fn, abstract, state_shardings, first, mesh)
    compile_time = time.perf_counter() - t
    examples = _examples(batch)
    reserved_checked = False

    bar = tqdm(total=steps, initial=start, disable=not progress, desc="train", dynamic_ncols=True)
    win_t, win_step = time.perf_counter(), start
    try:
        for s in range(start, steps):
            if s > start:
                batch = put(get_batch(s))
            try:
                state, metrics = compiled(state, batch)
            except TypeError as e:
                raise ValueError(
                    f"batches: the batch of step {s} differs in structure, shape or dtype from "
                    f"the batch of step {start} that the step was compiled for: {e}"
                ) from e
            done = s + 1
            bar.update(1)
            is_eval = eval_fn is not None and (done % eval_every == 0 or done == steps)
            is_log = is_eval or done % log_every == 0 or done == steps
            if is_log:
                values = {k: float(v) for k, v in jax.device_get(metrics).items()}
                if not reserved_checked:
                    clash = sorted(set(values) & set(_RESERVED))
                    if clash:
                        raise ValueError(f"loss_fn: metric names {clash} are reserved by fit")
                    reserved_checked = True
                dt = max(time.perf_counter() - win_t, 1e-9)
                record: dict[str, Any] = {"step": done, "time": time.time()}
                record["lr"] = float(schedule(s))
                record.update(values)
                record["steps_per_sec"] = (done - win_step) / dt
                record["throughput"] = (done - win_step) * examples / dt
                if compile_time is not None:
                    record["compile_time"] = compile_time
                    compile_time = None
                if is_eval:
                    for k, v in dict(eval_fn(state)).items():
                        record[f"eval/{k}"] = _scalar(k, v)
                log.write(record)
                if tb is not None:
                    for k, v in record.items():
                        if k not in ("step", "time") and math.isfinite(v):
                            tb.add_scalar(k, v, done)
                bar.set_postfix(loss=f"{values['loss']:.4g}", refresh=False)
            if done % ckpt_every == 0 or done == steps:
                ckpt.save(done, state, config=run_config)
            if is_log or done % ckpt_every == 0:
                win_t, win_step = time.perf_counter(), done
        ckpt.wait_until_finished()
    finally:
        bar.close()
    return state
