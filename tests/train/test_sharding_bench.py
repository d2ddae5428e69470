"""CPU smoke test of `benchmarks/sharding.py`: the tiny nav world model, 2 timed updates of each
code path (unsharded, 1-device mesh data parallel, FSDP), a JSON report with the overheads and
the diagnosis (dispatch and device-batch times, compiled-HLO fingerprints, HLO files)."""

import gzip
import json
import math

from benchmarks import sharding as bench


def test_sharding_benchmark_smoke(tmp_path):
    out = tmp_path / "sharding.json"
    argv = ["--models", "wm", "--preset", "tiny", "--set", "depth=1", "--batch", "2"]
    hlo_dir = tmp_path / "hlo"
    argv += ["--hlo-dir", str(hlo_dir)]
    report = bench.main(
        [*argv, "--repeats", "2", "--warmup", "1", "--stream", "3", "--out", str(out)]
    )
    assert json.loads(out.read_text()) == report
    (r,) = report["results"]
    assert r["model"] == "nav world model" and r["batch"] == 2 and r["params"] > 0
    diagnosis = r["diagnosis"]
    for variant in ("unsharded", "dp", "fsdp", "dp_arg_shardings"):
        t = r[variant]
        assert 0 < t["min_ms"] <= t["median_ms"] <= t["max_ms"] and t["compile_s"] >= 0
        d = diagnosis[variant]
        assert 0 < d["dispatch_ms"] and 0 < d["device_batch_ms"]
        assert d["hlo"]["ops"]["dot"] > 0 and d["hlo"]["instructions"] >= d["hlo"]["ops"]["dot"]
        assert d["hlo"]["memory"]["alias"] > 0  # the donated state is aliased to the output
        text = gzip.open(hlo_dir / f"wm_tiny_{variant}.hlo.txt.gz", "rt").read()
        assert text.startswith("HloModule")
    # on the CPU the mesh compiles to the same instructions as no mesh
    assert diagnosis["dp"]["hlo_diff_vs_unsharded"] == {}
    assert math.isfinite(diagnosis["dp_arg_shardings_overhead_pct"])
    assert set(r["overhead_pct"]) == {"dp", "fsdp"}
    assert set(r["stream_overhead_pct"]) == {"dp", "fsdp", "dp_arg_shardings"}
    assert all(r[v]["stream_ms"] > 0 for v in ("unsharded", "dp", "fsdp", "dp_arg_shardings"))
    assert all(math.isfinite(v) for v in r["overhead_pct"].values())
    assert isinstance(report["within_5pct"], bool)
