"""Multi-device checks of wmplan.train.sharding, run by test_sharding.py in a subprocess.

XLA's host device count is fixed when JAX starts, and the pytest process has started it with
one device, so this script runs with `--xla_force_host_platform_device_count=4` and prints
one JSON line `RESULT {check: {"ok": bool, ...}}` that the tests assert on.
"""

import os
import sys
import tempfile

if "jax" in sys.modules:  # pragma: no cover - the device count must be set before import
    raise RuntimeError("_sharding_worker must run in a fresh interpreter")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

# The multi-process test's model, data and loss. Hidden width 1024 makes the first kernel
# [16, 1024] = 2**14 elements, exactly the default FSDP threshold: it is split (over its
# 1024 axis), the rest ([1024, 1] kernel, biases, LayerNorm) stays replicated, so both rules
# are exercised. The loss draws no randomness: with the rbg PRNG the bits drawn inside a
# partitioned step may differ from the single-device ones.
from tests.train._multiprocess_worker import _D, _model  # noqa: E402
from tests.train._multiprocess_worker import global_batch as _batch  # noqa: E402
from tests.train._multiprocess_worker import init as _init  # noqa: E402
from tests.train._multiprocess_worker import loss as _loss  # noqa: E402
from tests.train._workers import report_checks  # noqa: E402
from wmplan.train import CheckpointManager, OptimConfig, TrainState, fit, train_step  # noqa: E402
from wmplan.train import sharding as sh  # noqa: E402
from wmplan.train.optim import make_optimizer  # noqa: E402

_E, _T = 8, 5  # episodes, episode length of the vmapped evaluation
_ATOL, _RTOL = 1e-5, 1e-4


def _maxdiff(a, b):
    d = jax.tree.map(
        lambda x, y: float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)))),
        a,
        b,
    )
    return max(jax.tree.leaves(d), default=0.0)


def _close(a, b):
    ok = jax.tree.map(
        lambda x, y: bool(np.allclose(np.asarray(x), np.asarray(y), rtol=_RTOL, atol=_ATOL)), a, b
    )
    return all(jax.tree.leaves(ok)), _maxdiff(a, b)


def _spec_of(x):
    return str(x.sharding.spec) if hasattr(x.sharding, "spec") else "single"


def check_steps(results):
    optim = OptimConfig(lr=1e-2, total_steps=10)
    tx = make_optimizer(optim)
    params = _init(jax.random.key(0))
    # Fresh per use: `shard_state` may alias device 0's buffers, which the steps donate.
    new_state = lambda: TrainState.create(jax.tree.map(jnp.copy, params), tx, jax.random.key(1))  # noqa: E731
    state0 = new_state()
    step_fn = lambda s, b: train_step(s, b, tx, _loss, ema_decay=0.0)  # noqa: E731
    batches = [_batch(0), _batch(1)]

    ref, ref_metrics = state0, []
    single = jax.jit(step_fn)
    for b in batches:
        ref, m = single(ref, b)
        ref_metrics.append(m)
    grad = jax.jit(jax.grad(lambda p, b: _loss(p, b, None)[0]))
    ref_grads = grad(params, batches[0])

    mesh = sh.make_mesh(4)
    for name, fsdp in (("dp", False), ("fsdp", True)):
        state = sh.shard_state(new_state(), mesh, fsdp)
        shardings = sh.state_sharding(state0, mesh, fsdp=fsdp)
        first = sh.shard_batch(batches[0], mesh)
        jitted = sh.jit_sharded_step(
            step_fn, mesh, shardings, jax.tree.map(lambda x: x.sharding, first)
        )
        metrics = []
        for b in batches:
            state, m = jitted(state, sh.shard_batch(b, mesh))
            metrics.append(m)
        grads = grad(sh.shard_state(jax.tree.map(jnp.copy, params), mesh, fsdp), first)
        ok_m, d_m = _close(metrics, ref_metrics)
        ok_g, d_g = _close(grads, ref_grads)
        ok_p, d_p = _close(state.params, ref.params)
        ok_o, d_o = _close(state.opt_state, ref.opt_state)
        kernel = state.params["Dense_0"]["kernel"]
        results[f"step_{name}"] = {
            "ok": ok_m and ok_g and ok_p and ok_o,
            "loss_diff": d_m,
            "grad_diff": d_g,
            "param_diff": d_p,
            "opt_diff": d_o,
            "kernel_spec": _spec_of(kernel),
            "kernel_shard_shape": list(kernel.addressable_shards[0].data.shape),
            "mu_spec": _spec_of(state.opt_state[1][0].mu["Dense_0"]["kernel"]),
            "head_spec": _spec_of(state.params["Dense_1"]["kernel"]),
            "devices": len(kernel.sharding.device_set),
        }


def _fit(out, **kw):
    args = dict(
        init_fn=_init,
        loss_fn=_loss,
        batches=_batch,
        optim=OptimConfig(lr=1e-2, warmup_steps=1, total_steps=10),
        steps=3,
        out=out,
        config={"model": "mlp"},
        seed=0,
        log_every=1,
        ckpt_every=3,
        progress=False,
        tensorboard=False,
    )
    args.update(kw)
    return fit(**args)


def check_fit_and_checkpoints(results, tmp):
    ref, ref_hist = _fit(f"{tmp}/plain")
    for name, fsdp in (("dp", False), ("fsdp", True)):
        out = f"{tmp}/{name}"
        state, hist = _fit(out, mesh=sh.make_mesh(4), fsdp=fsdp)
        ok_p, d_p = _close(state.params, ref.params)
        ok_s, d_s = _close(state.opt_state, ref.opt_state)
        losses = [r["loss"] for r in hist], [r["loss"] for r in ref_hist]
        results[f"fit_{name}"] = {
            "ok": ok_p and ok_s and np.allclose(*losses, rtol=_RTOL, atol=_ATOL),
            "param_diff": d_p,
            "opt_diff": d_s,
            "step": int(state.step),
            "kernel_spec": _spec_of(state.params["Dense_0"]["kernel"]),
            "devices": len(state.params["Dense_0"]["kernel"].sharding.device_set),
        }

    # The FSDP run's step-3 checkpoint (saved from 4 devices) onto 1 and 2 devices.
    saved = state
    abstract = jax.eval_shape(lambda: saved)
    with CheckpointManager(f"{tmp}/fsdp/checkpoints", create=False) as ckpt:
        for n in (1, 2):
            mesh = sh.make_mesh(n)
            target = jax.tree.map(
                lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
                abstract,
                sh.state_sharding(abstract, mesh, fsdp=True),
            )
            restored = ckpt.restore(target)
            ok, d = _close(
                (restored.params, restored.opt_state, restored.step),
                (saved.params, saved.opt_state, saved.step),
            )
            kernel = restored.params["Dense_0"]["kernel"]
            same_key = bool(
                np.array_equal(jax.random.key_data(restored.rng), jax.random.key_data(saved.rng))
            )
            results[f"restore_{n}"] = {
                "ok": ok and same_key,
                "diff": d,
                "devices": len(kernel.sharding.device_set),
                "kernel_spec": _spec_of(kernel),
            }
    # fit resumes the 4-device run on 2 devices and continues it; compare with a plain run.
    more, _ = _fit(f"{tmp}/fsdp", mesh=sh.make_mesh(2), fsdp=True, steps=4)
    plain, _ = _fit(f"{tmp}/plain", steps=4)
    ok, d = _close(more.params, plain.params)
    results["resume_2"] = {
        "ok": ok,
        "diff": d,
        "step": int(more.step),
        "devices": len(more.params["Dense_0"]["kernel"].sharding.device_set),
    }

    try:
        _fit(f"{tmp}/bad", mesh=sh.make_mesh(4), batches=lambda s: {"x": np.zeros((6, _D))})
        results["bad_batch"] = {"ok": False, "error": None}
    except ValueError as e:
        msg = str(e)
        results["bad_batch"] = {"ok": "batch size 6" in msg and "4 devices" in msg, "error": msg}


def check_vmapped_eval(results):
    params = _init(jax.random.key(2))
    obs = np.random.default_rng(3).normal(size=(_E, _T, _D)).astype(np.float32)

    def episode_return(params, obs):  # f32 [T, D] -> f32 []: a scan over the episode
        def step(total, o):
            return total + _model.apply({"params": params}, o[None])[0, 0], None

        return jax.lax.scan(step, jnp.zeros(()), obs)[0]

    fn = jax.vmap(episode_return, in_axes=(None, 0))  # -> f32 [E]
    ref = jax.jit(fn)(params, obs)
    mesh = sh.make_mesh(4)
    sharded = jax.jit(
        fn,
        in_shardings=(sh.replicated(mesh), sh.batch_sharding(mesh)),
        out_shardings=sh.batch_sharding(mesh),
    )(sh.shard_state(params, mesh), sh.shard_batch(obs, mesh))
    ok, d = _close(sharded, ref)
    results["vmap_eval"] = {
        "ok": ok,
        "diff": d,
        "devices": len(sharded.sharding.device_set),
        "shard_shape": list(sharded.addressable_shards[0].data.shape),
    }


def check_helpers(results):
    out = {"ok": True}
    try:
        sh.initialize_distributed(num_processes=1)
        out["single_noop"] = sh.initialize_distributed() == (0, 1)
    except Exception as e:  # noqa: BLE001
        out["single_noop"] = repr(e)
    try:
        sh.initialize_distributed(num_processes=2, process_id=0)
        out["missing_coordinator"] = "no error"
    except ValueError as e:
        out["missing_coordinator"] = "coordinator" in str(e)
    out["data_shard"] = sh.data_shard() == {"shard_index": 0, "shard_count": 1}
    out["ok"] = all(v is True for k, v in out.items() if k != "ok")
    results["helpers"] = out


def main():
    assert jax.device_count() == 4, jax.devices()
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        checks = {
            "helpers": lambda: check_helpers(results),
            "steps": lambda: check_steps(results),
            "fit": lambda: check_fit_and_checkpoints(results, tmp),
            "vmap": lambda: check_vmapped_eval(results),
        }
        report_checks(checks, results)


if __name__ == "__main__":
    main()
