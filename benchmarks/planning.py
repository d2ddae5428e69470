"""Planning latency: a thin shim over `wmplan.bench.planning` (`wmplan bench planning`).

The suite (plan breakdown, FLOPs against the measured matmul floor, memory, closed loop)
lives in `wmplan/bench/`; see its docstrings and benchmarks/RESULTS.md. For example:

    python -m benchmarks.planning --presets small paper --tokens 8 16 64 256 \
        --costs latent pixel --heads full factorized --repeats 20 \
        --out benchmarks/results/planning_h100
"""

from __future__ import annotations

from wmplan import runtime

runtime.configure()

from wmplan.bench.planning import main  # noqa: E402

__all__ = ["main"]

if __name__ == "__main__":
    main()
