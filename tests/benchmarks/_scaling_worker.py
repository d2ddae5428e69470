"""Runs `benchmarks/scaling.py` and the planning benchmark's closed loop split over the host
devices it was started with (2, set by the test); prints both as one `RESULT {...}` line."""

import json
import sys
import tempfile

from benchmarks import planning, scaling

report = scaling.main(
    ["--preset", "tiny", "--set", "depth=1", "--per-device-batch", "2", "--updates", "2",
     "--warmup", "1", "--devices", "1", "2"]
)  # fmt: skip
out = tempfile.mkdtemp()
closed = {}
for devices in ("1", "2"):  # the same 4 episodes on one device and split over two
    closed[devices] = planning.main(
        ["--presets", "tiny", "--tokens", "8", "--costs", "latent", "--heads", "factorized",
         "--repeats", "1", "--budget-s", "0", "--ceiling-size", "32", "--population", "4",
         "--elites", "2", "--rollouts", "2", "--horizon", "2", "--closed-loop-episodes", "4",
         "--closed-loop-steps", "2", "--closed-loop-chunk", "4", "--closed-loop-preset", "tiny",
         "--closed-loop-head", "factorized", "--closed-loop-devices", devices,
         "--xla-backend-opt-level", "0", "--no-xla-compiled", "--out", f"{out}/p{devices}.json"]
    )["closed_loop"]  # fmt: skip
result = {"scaling": report["results"], "closed_loop": closed}
print("RESULT " + json.dumps(result, default=str), flush=True)
sys.stdout.flush()
