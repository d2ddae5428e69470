"""Test-wide settings: CPU-friendly XLA flags before JAX is imported anywhere."""

import os

# MJX's deep kinematic chains compile and run much faster on CPU without the fusion emitters.
os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_cpu_use_fusion_emitters=false"
).strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")
