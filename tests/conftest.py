"""Test-wide settings: CPU-friendly XLA flags before JAX is imported anywhere."""

import os

from wmplan import runtime

# MJX's deep kinematic chains compile and run much faster on CPU without the fusion emitters.
runtime.configure()
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Threefry's random-bit kernels compile pathologically slowly on CPU with the flag above
# (a tiny conv net's jitted init: ~90 s with threefry, ~5 s with rbg), and model inits draw
# many multi-axis random tensors. The suite therefore uses the RngBitGenerator-based PRNG;
# the library's default (threefry) is unchanged.
os.environ.setdefault("JAX_DEFAULT_PRNG_IMPL", "rbg")
