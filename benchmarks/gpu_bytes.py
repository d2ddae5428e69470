"""What the nav rollout moves on an H100, counted without one: a deviceless GPU compile.

XLA compiles for a GPU it is only told about (a `target_config` with the device's limits;
JAX's `jax.experimental.topologies`), so the optimised program -- the GPU's own fusion,
layouts and copies -- can be read on a machine with no GPU. This compiles the two loop-free
pieces of a rollout (`wmplan.bench.xla._nav_pieces`: one unmasking iteration from the
history cache, and a frame's work before its iterations: the history K/V and the adaLN
conditioning) at the plan's rows and counts, from the HLO text, the
bytes every top-level kernel reads and writes (`hlo_accessed_bytes`; the deviceless compile
has no cost analysis) and what it writes (`hlo_written_bytes`). A plan of H frames with S
unmasking steps moves about H x (S x iteration + history); at the target's memory bandwidth
that is the plan's memory floor. With `--train target compact` it counts the tokenizers'
training step instead (`wmplan bench train`'s program).

Needs the CUDA plugin of the installed jax next to it, e.g.

    V=$(python -c 'import jax; print(jax.__version__)')
    pip download --no-deps -d /tmp/w jax-cuda12-plugin==$V jax-cuda12-pjrt==$V
    pip install --no-deps --target /tmp/gpusite /tmp/w/*.whl
    PYTHONPATH=/tmp/gpusite:. python benchmarks/gpu_bytes.py --preset small --tokens 8 --rows 240

No CUDA library or driver is needed (the plugin's version check is skipped, the devices are
hidden). Caveats: without a device there is no autotuning, so the GEMM choices (cuBLAS vs
Triton fusions) and with them some fusion decisions may differ from a real compile; and
every operand counts in full (a slice, broadcast or gather read in part is over-counted).
Compare variants with it; take a measured time over a count.
"""

from __future__ import annotations

import os

os.environ.setdefault("CUDA_VISIBLE_DEVICES", "-1")  # compile for the target, run nothing
os.environ.setdefault("JAX_SKIP_CUDA_CONSTRAINTS_CHECK", "1")  # no CUDA libraries here

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import sys  # noqa: E402

# An H100 SXM (80 GB HBM3) as XLA's GPU compiler describes it (`GpuTargetConfig`).
H100 = """
gpu_device_info {
  threads_per_block_limit: 1024
  threads_per_warp: 32
  shared_memory_per_block: 49152
  shared_memory_per_core: 233472
  threads_per_core_limit: 2048
  core_count: 132
  fpus_per_core: 128
  block_dim_limit_x: 2147483647
  block_dim_limit_y: 65535
  block_dim_limit_z: 65535
  memory_bandwidth: 3352320000000
  l2_cache_size: 52428800
  clock_rate_ghz: 1.98
  device_memory_size: 84929347584
  shared_memory_per_block_optin: 232448
  cuda_compute_capability { major: 9 }
  registers_per_core_limit: 65536
  registers_per_block_limit: 65536
}
platform_name: "CUDA"
dnn_version_info { major: 9 minor: 8 }
runtime_version { major: 12 minor: 8 patch: 0 }
device_description_str: "NVIDIA H100 80GB HBM3"
"""
H100_BANDWIDTH = 3.35232e12  # bytes/s, the target config's memory_bandwidth


def gpu_mesh(target_config: str = H100):
    """A one-device mesh of the described GPU (no device needed), or a clear error."""
    from jax.experimental import topologies

    try:
        topology = topologies.get_topology_desc(
            platform="cuda", target_config=target_config, topology="1x1x1"
        )
    except Exception as e:  # no plugin, or one for another jax version
        raise RuntimeError(
            "a deviceless GPU compile needs the jax-cuda12-plugin and jax-cuda12-pjrt wheels "
            "of the installed jax on PYTHONPATH (this module's docstring says how): "
            f"{type(e).__name__}: {e}"
        ) from e
    return topologies.make_mesh(topology, (1,), ("x",))


def on_mesh(tree, mesh):
    """Abstract arguments (ShapeDtypeStructs) replicated on the mesh's device."""
    import jax

    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=replicated), tree)


def count(size: str, tokens: int, rows: int, dtype: str, head: str, mesh) -> dict:
    """Bytes of one iteration and of one frame's history K/V and conditioning ("history")
    of the nav world model, compiled for the mesh's GPU at `rows`, and the per-plan total
    H x (S x iteration + history)."""
    import jax

    from wmplan.bench import xla
    from wmplan.bench.models import ModelSpec, build_tokenizer, build_world_model

    spec = ModelSpec(size=size, tokens=tokens, head=head, dtype=dtype)
    _, tok = build_tokenizer(spec)
    wm = build_world_model(spec, tok)
    params = jax.eval_shape(wm.init, jax.random.key(0))
    row = {"size": size, "tokens": tokens, "rows": rows, "dtype": dtype, "head": head}
    for name, fn, args in xla._nav_pieces(wm, params, rows):
        text = jax.jit(fn).lower(*on_mesh(args, mesh)).compile().as_text()
        written = xla.hlo_written_bytes(text, top=6)
        row[name] = {
            "accessed": xla.hlo_accessed_bytes(text),
            "written": written["total"],
            "kernels": written["instructions"],
            "largest_written": written["by_shape"],
        }
    steps, horizon = wm.config.num_decode_steps, 8
    row["steps"], row["horizon"] = steps, horizon
    per_frame = steps * row["iteration"]["accessed"] + row["history"]["accessed"]
    row["plan_accessed"] = horizon * per_frame
    row["plan_floor_ms"] = row["plan_accessed"] / H100_BANDWIDTH * 1e3
    return row


def count_train(what: str, size: str, tokens: int, dtype: str, batch: int, mesh) -> dict:
    """Bytes of one training step of a tokenizer (`what` = "target" | "compact"), the
    trainers' own step as `wmplan bench train` compiles it (loss, gradients, AdamW)."""
    import functools

    import jax
    import numpy as np

    from wmplan.bench import xla
    from wmplan.bench.models import ModelSpec, tokenizer_spec
    from wmplan.bench.training import _loss_and_batch
    from wmplan.tokenizers import registry
    from wmplan.train.loop import train_step
    from wmplan.train.optim import make_optimizer
    from wmplan.train.runs import optim_config
    from wmplan.train.state import TrainState
    from wmplan.train.tokenizer import TokenizerRun

    preset = ModelSpec(size=size, tokens=tokens, dtype=dtype).tok_preset
    if what == "target":
        tok = registry.make_tokenizer("target", preset, dtype=dtype)
    else:
        kind, overrides = tokenizer_spec(preset, tokens, dtype)
        tok = registry.make_tokenizer(kind, preset, **overrides)
    init, loss, trainable, data, flops = _loss_and_batch(
        what, tok, None, batch, np.random.default_rng(0)
    )
    tx = make_optimizer(optim_config(TokenizerRun(kind=what, preset=preset)), trainable)
    key = jax.random.key(0)
    state = jax.eval_shape(lambda: TrainState.create(init(key), tx, key, ema=False))
    step = functools.partial(train_step, tx=tx, loss_fn=loss, ema_decay=0.0)
    lowered = jax.jit(step, donate_argnums=0).lower(
        on_mesh(state, mesh), on_mesh(jax.eval_shape(lambda: data), mesh)
    )
    text = lowered.compile().as_text()
    written, accessed = xla.hlo_written_bytes(text, top=6), xla.hlo_accessed_bytes(text)
    return {
        "train": what,
        "size": size,
        "tokens": int(tok.num_tokens),
        "dtype": dtype,
        "batch": batch,
        "flops": flops,
        "accessed": accessed,
        "written": written["total"],
        "kernels": written["instructions"],
        "largest_written": written["by_shape"],
        "floor_ms": accessed / H100_BANDWIDTH * 1e3,
    }


def _line(r: dict) -> str:
    """One printed line of a count (`count` or `count_train`)."""
    if "train" in r:
        head = (
            f"train {r['train']:8s} {r['size']:6s} {r['dtype']:9s} batch {r['batch']}: "
            f"{r['accessed'] / 1e9:.1f} GB a step ({r['floor_ms']:.1f} ms at the bandwidth), "
            f"{r['written'] / 1e9:.1f} GB written by {r['kernels']} kernels"
        )
        largest = r["largest_written"]
    else:
        it, hi = r["iteration"], r["history"]
        head = (
            f"{r['size']:6s} {r['tokens']:3d} tokens, {r['rows']:5d} rows, {r['dtype']}: "
            f"iteration {it['accessed'] / 1e9:.3f} GB ({it['kernels']} kernels), history "
            f"{hi['accessed'] / 1e9:.3f} GB; a plan {r['plan_accessed'] / 1e9:.1f} GB = "
            f"{r['plan_floor_ms']:.1f} ms at the bandwidth"
        )
        largest = it["largest_written"]
    return head + "; largest written " + ", ".join(f"{s} x{c}" for s, _, c in largest[:3])


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--presets", nargs="+", default=["small"])
    p.add_argument("--tokens", type=int, nargs="+", default=[8])
    p.add_argument("--rows", type=int, nargs="+", default=[240], help="N x M (x agents)")
    p.add_argument("--dtype", choices=["float32", "bfloat16"], default="bfloat16")
    p.add_argument("--head", choices=["full", "factorized"], default="factorized")
    p.add_argument(
        "--train",
        nargs="+",
        choices=["target", "compact"],
        default=None,
        help="count these tokenizers' training step instead (batch --batch-size)",
    )
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--out", default=None, help="JSON file for the rows")
    args = p.parse_args(argv)
    mesh = gpu_mesh()
    if args.train:
        rows = [
            count_train(what, size, args.tokens[0], args.dtype, args.batch_size, mesh)
            for what in args.train
            for size in args.presets
        ]
    else:
        rows = [
            count(size, tokens, n, args.dtype, args.head, mesh)
            for size in args.presets
            for tokens in args.tokens
            for n in args.rows
        ]
    for r in rows:
        print(_line(r), flush=True)
    if args.out:
        path = pathlib.Path(args.out)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps({"target": "H100 (deviceless)", "rows": rows}, indent=1))
        os.replace(tmp, path)
    return rows


if __name__ == "__main__":
    try:
        main()
    except RuntimeError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
