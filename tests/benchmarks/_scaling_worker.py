"""Runs `benchmarks/scaling.py` on the host devices it was started with (2, set by the test)
and prints its report as one `RESULT {...}` line."""

import json

from benchmarks import scaling

report = scaling.main(
    ["--preset", "tiny", "--set", "depth=1", "--per-device-batch", "2", "--updates", "2",
     "--warmup", "1", "--devices", "1", "2"]
)  # fmt: skip
print("RESULT " + json.dumps(report["results"], default=str), flush=True)
