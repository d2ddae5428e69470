"""Process-level JAX settings, applied before JAX is first imported.

`configure()` adds `--xla_cpu_use_fusion_emitters=false` to XLA_FLAGS, which makes MJX's
deep kinematic chains compile and run far faster on CPU (and halves compile times), but only
for jaxlib releases that know the flag: jaxlib 0.11 removed it, and an unknown flag in
XLA_FLAGS aborts the process.
"""

from __future__ import annotations

import os
from importlib import metadata

_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _jaxlib_version() -> tuple[int, int]:
    try:
        major, minor = metadata.version("jaxlib").split(".")[:2]
        return int(major), int(minor)
    except (metadata.PackageNotFoundError, ValueError):
        return (0, 0)


def configure() -> None:
    """Sets CPU-friendly XLA flags for this process when the installed jaxlib supports them."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" in flags or _jaxlib_version() >= (0, 11):
        return
    os.environ["XLA_FLAGS"] = (flags + " " + _FLAG).strip()
