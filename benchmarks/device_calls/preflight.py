"""Imports everything the device calls use and says what is missing, before any GPU time is
spent on a run that would fail at its first env or benchmark import.

    python3 benchmarks/device_calls/preflight.py   # exit 1 (and the missing modules) if any
"""

from __future__ import annotations

import importlib
import sys

MODULES = (
    "jax", "flax", "optax", "orbax.checkpoint", "chex", "numpy", "PIL", "matplotlib", "tqdm",
    "mujoco", "mujoco.mjx", "brax.envs.base", "brax.envs.wrappers.training", "trimesh",
    "wmplan.envs.registry", "wmplan.bench.planning", "wmplan.bench.closed_loop",
    "wmplan.experiments.compact_nav", "wmplan.experiments.compact_manip",
    "benchmarks.sharding", "benchmarks.world_models",
)  # fmt: skip


def main() -> int:
    missing = []
    for name in MODULES:
        try:
            importlib.import_module(name)
        except Exception as e:  # noqa: BLE001  (any failure to import is what we report)
            missing.append(f"{name}: {type(e).__name__}: {e}")
    for line in missing:
        print("preflight: cannot import", line, flush=True)
    if not missing:
        print(f"preflight: all {len(MODULES)} modules import", flush=True)
        print(cache_key_parts(), flush=True)
    return 1 if missing else 0


def cache_key_parts() -> str:
    """The machine's parts of a persistent-compilation-cache key (jax._src.cache_key: jaxlib
    version, platform version, device kind): two machines whose lines differ cannot share
    compiled programs. The ninth session's second H100 recompiled CompACT's training step
    under a new key; this line says whether the machines differed."""
    import jax
    import jaxlib

    device = jax.devices()[0]
    return (
        f"preflight: jax {jax.__version__}, jaxlib {jaxlib.__version__}, "
        f"{device.platform} {device.device_kind!r}, platform_version "
        f"{device.client.platform_version!r}"
    )


if __name__ == "__main__":
    sys.exit(main())
