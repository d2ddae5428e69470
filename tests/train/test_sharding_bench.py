"""CPU smoke test of `benchmarks/sharding.py`: the tiny nav world model, 2 timed updates of each
code path (unsharded, 1-device mesh data parallel, FSDP), a JSON report with the overheads."""

import json
import math

from benchmarks import sharding as bench


def test_sharding_benchmark_smoke(tmp_path):
    out = tmp_path / "sharding.json"
    argv = ["--models", "wm", "--preset", "tiny", "--set", "depth=1", "--batch", "2"]
    report = bench.main([*argv, "--repeats", "2", "--warmup", "1", "--out", str(out)])
    assert json.loads(out.read_text()) == report
    (r,) = report["results"]
    assert r["model"] == "nav world model" and r["batch"] == 2 and r["params"] > 0
    for variant in ("unsharded", "dp", "fsdp"):
        t = r[variant]
        assert 0 < t["min_ms"] <= t["median_ms"] <= t["max_ms"] and t["compile_s"] >= 0
    assert set(r["overhead_pct"]) == {"dp", "fsdp"}
    assert all(math.isfinite(v) for v in r["overhead_pct"].values())
    assert isinstance(report["within_5pct"], bool)
