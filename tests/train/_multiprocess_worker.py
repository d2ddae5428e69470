"""One of two processes of a real multi-process run (2 processes x 2 CPU devices), started by
test_multiprocess.py through `$JAX_COORDINATOR_ADDRESS`, `$JAX_NUM_PROCESSES` and
`$JAX_PROCESS_ID`, as on two hosts (JAX's CPU backend talks over gloo).

Each process feeds its own half of every global batch (`sharding.process_slice`) to `fit`
with a mesh over all 4 devices, data parallel and FSDP; it writes `result-<pid>.json` (and
process 0 the final parameters, gathered) under `argv[1]`. The test then checks them against
a one-process run and restores the checkpoint on one device. Importable: the model, data and
`fit` arguments are shared with the test.
"""

import json
import os
import sys

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from wmplan.train import OptimConfig, fit
from wmplan.train import sharding as sh
from wmplan.train.runs import restore_params

# [16, 1024] = 2**14 elements: the first kernel is split under FSDP (over its 1024 axis,
# 256 columns per device), the rest stays replicated.
_B, _D, _W = 8, 16, 1024
STEPS = 3


class _MLP(nn.Module):
    @nn.compact
    def __call__(self, x):  # f32 [..., D] -> f32 [..., 1]
        x = nn.LayerNorm()(nn.Dense(_W)(x))  # Dense_0: the [D, W] kernel
        return nn.Dense(1)(jnp.tanh(x))


_model = _MLP()


def init(key):
    return _model.init(key, jnp.zeros((1, _D)))["params"]


def global_batch(step):
    rng = np.random.default_rng(100 + step)
    x = rng.normal(size=(_B, _D)).astype(np.float32)
    return {"x": x, "y": np.sin(x.sum(-1, keepdims=True)).astype(np.float32)}


def loss(params, batch, key):
    del key  # deterministic: the rbg PRNG's bits differ once a step is partitioned
    mse = jnp.mean((_model.apply({"params": params}, batch["x"]) - batch["y"]) ** 2)
    return mse, {"mse": mse}


def fit_args(out, **kw):
    args = dict(
        init_fn=init,
        loss_fn=loss,
        batches=global_batch,
        optim=OptimConfig(lr=1e-2, warmup_steps=1, total_steps=10),
        steps=STEPS,
        out=out,
        config={"model": "mlp"},
        seed=0,
        log_every=1,
        ckpt_every=STEPS,
        progress=False,
        tensorboard=False,
    )
    args.update(kw)
    return args


def main(root):
    from jax.experimental import multihost_utils

    pid, count = sh.initialize_distributed()  # from $JAX_* as set by the test
    result = {
        "pid": pid,
        "count": count,
        "devices": jax.device_count(),
        "local": jax.local_device_count(),
        "primary": sh.is_primary(),
    }
    mesh = sh.make_mesh()
    try:
        fit(**fit_args(f"{root}/none"))
        result["no_mesh_error"] = None
    except ValueError as e:
        result["no_mesh_error"] = str(e)
    local_batch = lambda step: sh.process_slice(global_batch(step))  # noqa: E731
    params = {}
    for name, fsdp in (("dp", False), ("fsdp", True)):
        state, history = fit(
            **fit_args(f"{root}/{name}", batches=local_batch, tensorboard=name == "dp"),
            mesh=mesh,
            fsdp=fsdp,
        )
        kernel = state.params["Dense_0"]["kernel"]
        result[name] = {
            "losses": [r["loss"] for r in history],
            "throughput_examples": history[-1]["throughput"] / history[-1]["steps_per_sec"],
            "kernel_spec": str(kernel.sharding.spec),
            "kernel_local_shards": [list(s.data.shape) for s in kernel.addressable_shards],
        }
        params[name] = multihost_utils.process_allgather(state.params, tiled=True)
    # Every process restores a checkpoint into single-device arrays (what `load_tokenizer`
    # does after training).
    restored = restore_params(f"{root}/dp", init)
    result["restored_diff"] = float(
        max(
            jax.tree.leaves(
                jax.tree.map(lambda a, b: np.max(np.abs(np.asarray(a) - b)), restored, params["dp"])
            )
        )
    )
    if pid == 0:
        flat = {
            f"{name}/{jax.tree_util.keystr(path)}": np.asarray(leaf)
            for name, tree in params.items()
            for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]
        }
        np.savez(f"{root}/params.npz", **flat)
    sh.barrier("test.done")
    with open(f"{root}/result-{pid}.json", "w") as f:
        json.dump(result, f)


if __name__ == "__main__":
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    main(sys.argv[1])
