"""Throughput of `WindowLoader` on a synthetic dataset (host-side numpy; no accelerator).

Writes a dataset of random 64x64 images (default 256 episodes x 65 frames, 32 per shard) to a
temporary directory, then times full epochs of batch 64, context 4, horizons 1 and 8, in
memory and streaming (2 resident shards). The first epoch (which includes the in-memory load
and warms the page cache) is timed separately as `first_epoch_s`; the reported rates are the
median (and min/max) over `--repeats` later epochs. Streaming epochs re-read every shard, from
the page cache here, so they measure decoding + gathering rather than disk speed.

Run from the repository root:

    python -m benchmarks.loader --out runs/bench/loader.json
    python -m benchmarks.loader --quick        # small sizes, a smoke test
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import platform
import shutil
import statistics
import sys
import tempfile
import time

import numpy as np

from wmplan.data import format as fmt
from wmplan.data.loader import WindowLoader


def _host_info() -> dict:
    cpu = platform.processor()
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {
        "hostname": platform.node(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "cpu": cpu,
        "cpus_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "cpus_host": os.cpu_count(),
        "device": "host CPU (the loader is numpy; no accelerator is used)",
    }
    try:
        import jax

        info["jax_default_device"] = str(jax.devices()[0].device_kind)
    except Exception:  # jax is optional here
        pass
    return info


def write_synthetic(root: pathlib.Path, *, episodes: int, frames: int, image: int, per_shard: int):
    """Random u8 images [image, image, 3], f32 pose [3] and action [2]; returns seconds taken."""
    rng = np.random.default_rng(0)
    md = {
        "task": "synthetic",
        "source": "collect",
        "dt": 0.1,
        "action_low": [-1.0, -1.0],
        "action_high": [1.0, 1.0],
        "action_names": ["v", "w"],
        "obs": {
            "image": {"shape": [image, image, 3], "dtype": "uint8"},
            "pose": {"shape": [3], "dtype": "float32"},
        },
        "seed": 0,
        "episodes_per_shard": per_shard,
        "num_episodes": episodes,
    }
    fmt.create_dataset(root, md)
    t0 = time.perf_counter()
    for k, first in enumerate(range(0, episodes, per_shard)):
        count = min(per_shard, episodes - first)
        obs = {
            "image": rng.integers(0, 256, (count, frames, image, image, 3), dtype=np.uint8),
            "pose": rng.normal(size=(count, frames, 3)).astype(np.float32),
        }
        action = rng.uniform(-1, 1, (count, frames - 1, 2)).astype(np.float32)
        eps = fmt.episodes_from_batch(obs, action, np.arange(first, first + count))
        fmt.write_shard(root, k, fmt.pack_episodes(eps))
    return time.perf_counter() - t0


def bench(loader: WindowLoader, repeats: int) -> dict:
    t0 = time.perf_counter()
    n_first = sum(1 for _ in loader.epoch(0))
    first = time.perf_counter() - t0
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        n = sum(1 for _ in loader.epoch(r + 1))
        times.append(time.perf_counter() - t0)
        assert n == n_first == loader.batches_per_epoch
    med = statistics.median(times)
    windows = n_first * loader.batch_size
    mb = n_first * loader.bytes_per_batch / 1e6
    return {
        "batches_per_epoch": n_first,
        "first_epoch_s": first,
        "epoch_s_median": med,
        "epoch_s_min": min(times),
        "epoch_s_max": max(times),
        "batches_per_s": n_first / med,
        "windows_per_s": windows / med,
        "mb_per_s": mb / med,
        "mb_per_batch": loader.bytes_per_batch / 1e6,
    }


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=256)
    p.add_argument("--frames", type=int, default=65, help="frames per episode (T + 1)")
    p.add_argument("--image", type=int, default=64)
    p.add_argument("--episodes-per-shard", type=int, default=32)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--context", type=int, default=4)
    p.add_argument("--horizons", type=int, nargs="+", default=[1, 8])
    p.add_argument("--buffer-shards", type=int, default=2)
    p.add_argument("--prefetch", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--dir", type=pathlib.Path, help="dataset directory (default: temp, deleted)")
    p.add_argument("--out", type=pathlib.Path, help="write results as JSON here")
    p.add_argument("--quick", action="store_true", help="32 episodes x 33 frames, 1 repeat")
    args = p.parse_args(argv)
    if args.quick:
        args.episodes, args.frames, args.episodes_per_shard, args.repeats = 32, 33, 8, 1

    tmp = None if args.dir else tempfile.mkdtemp(prefix="wmplan-loader-bench-")
    root = args.dir or pathlib.Path(tmp) / "ds"
    try:
        write_s = write_synthetic(
            root,
            episodes=args.episodes,
            frames=args.frames,
            image=args.image,
            per_shard=args.episodes_per_shard,
        )
        ds = fmt.Dataset(root)
        disk = sum(f.stat().st_size for f in (root / "shards").iterdir())
        results = []
        for horizon in args.horizons:
            for mode, buffer in (("memory", None), ("streaming", args.buffer_shards)):
                loader = WindowLoader(
                    ds,
                    context=args.context,
                    horizon=horizon,
                    batch_size=args.batch_size,
                    seed=0,
                    shuffle_buffer_shards=buffer,
                    prefetch=args.prefetch,
                )
                row = {"mode": mode, "context": args.context, "horizon": horizon}
                row |= {"buffer_shards": buffer, "num_windows": loader.num_windows}
                row |= bench(loader, args.repeats)
                results.append(row)
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)

    report = {
        "benchmark": "wmplan.data.loader.WindowLoader",
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "host": _host_info(),
        "dataset": {
            "episodes": args.episodes,
            "frames_per_episode": args.frames,
            "image": [args.image, args.image, 3],
            "episodes_per_shard": args.episodes_per_shard,
            "shards": len(ds.shard_indices),
            "bytes_on_disk": disk,
            "write_s": write_s,
            "write_mb_per_s": disk / 1e6 / write_s,
        },
        "batch_size": args.batch_size,
        "prefetch": args.prefetch,
        "repeats": args.repeats,
        "results": results,
    }
    print(
        f"dataset: {args.episodes} episodes x {args.frames} frames of {args.image}x{args.image}x3,"
        f" {len(ds.shard_indices)} shards, {disk / 1e6:.0f} MB, written at "
        f"{disk / 1e6 / write_s:.0f} MB/s; batch {args.batch_size}, prefetch {args.prefetch}"
    )
    header = (
        f"{'mode':<10} {'ctx':>3} {'hor':>3} {'windows':>8} {'first s':>8} {'batch/s':>8} "
        f"{'(min-max)':>13} {'window/s':>9} {'MB/s':>7}"
    )
    print(header)
    print("-" * len(header))
    for r in results:
        lo, hi = (
            r["batches_per_epoch"] / r["epoch_s_max"],
            r["batches_per_epoch"] / r["epoch_s_min"],
        )
        print(
            f"{r['mode']:<10} {r['context']:>3} {r['horizon']:>3} {r['num_windows']:>8} "
            f"{r['first_epoch_s']:>8.2f} {r['batches_per_s']:>8.1f} {f'{lo:.0f}-{hi:.0f}':>13} "
            f"{r['windows_per_s']:>9.0f} {r['mb_per_s']:>7.0f}"
        )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
