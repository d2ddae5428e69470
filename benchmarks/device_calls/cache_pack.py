"""Packs the largest entries of JAX's persistent compilation cache into one tarball, so that
a later session's fresh machine skips those compiles (`env.sh` unpacks `.whl/jaxcache.tgz`).

A fresh device machine compiles every program again (CompACT-16's training step: 86-93 s of a
10-minute call). The cache key is the program with its debug info stripped, the compile
options, the device kind and the jax version, so an entry is reused wherever the same code
runs on the same kind of GPU with the same jax; anything else is a miss, never an error. A
call returns at most 16 MiB a file and `.whl` travels in at most 64 MiB with the wheels (~45
MB), so only the largest entries, the training steps and rollouts that take longest to
compile, fit:

    python3 cache_pack.py /tmp/jaxcache $OUT/jaxcache_1.tgz --max-mb 15
"""

from __future__ import annotations

import argparse
import os
import pathlib
import tarfile

CACHE, ATIME = "-cache", "-atime"  # jax._src.lru_cache's file suffixes


def largest_entries(cache_dir: pathlib.Path, max_bytes: int) -> list[pathlib.Path]:
    """The files of the largest cache entries (value and access time) whose values add up to
    at most `max_bytes`, largest first; entries that do not fit are skipped."""
    values = sorted(cache_dir.glob(f"*{CACHE}"), key=lambda p: p.stat().st_size, reverse=True)
    chosen, total = [], 0
    for value in values:
        size = value.stat().st_size
        if total + size > max_bytes:
            continue
        total += size
        chosen.append(value)
        atime = value.with_name(value.name.removesuffix(CACHE) + ATIME)
        if atime.is_file():
            chosen.append(atime)
    return chosen


def pack(cache_dir: str, out: str, max_mb: float = 15.0) -> list[str]:
    """Writes the largest entries of `cache_dir` to the gzipped tarball `out` (atomically:
    a temporary file renamed); returns the member names. No cache or no entry: no file."""
    root = pathlib.Path(cache_dir)
    files = largest_entries(root, int(max_mb * 2**20)) if root.is_dir() else []
    if not files:
        return []
    tmp = f"{out}.tmp"
    with tarfile.open(tmp, "w:gz") as tar:
        for f in files:
            tar.add(f, arcname=f.name)
    os.replace(tmp, out)
    return [f.name for f in files]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("cache_dir")
    p.add_argument("out", help="the .tgz to write")
    p.add_argument("--max-mb", type=float, default=15.0, help="the entries' total, MiB")
    args = p.parse_args(argv)
    names = pack(args.cache_dir, args.out, args.max_mb)
    entries = sum(n.endswith(CACHE) for n in names)
    print(f"cache_pack: {entries} entries -> {args.out}" if names else "cache_pack: nothing")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
