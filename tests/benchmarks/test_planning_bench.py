"""CPU smoke test of `benchmarks/planning.py`: tiny models, a few calls, sane numbers."""

import json
import math

import jax.numpy as jnp

from benchmarks import planning as bench
from wmplan.tokenizers import registry as tok_registry

_P, _M = 4, 2


def _positive(x) -> bool:
    return isinstance(x, int | float) and math.isfinite(x) and x > 0


def test_planning_benchmark_smoke(tmp_path):
    out = tmp_path / "planning.json"
    sizes = ["--population", str(_P), "--elites", "2", "--rollouts", str(_M), "--horizon", "2"]
    closed = ["--closed-loop-episodes", "3", "--closed-loop-steps", "2", "--closed-loop-chunk"]
    report = bench.main(
        [
            *("--presets", "tiny", "--tokens", "8", "--costs", "latent", "pixel"),
            *("--heads", "factorized", "--repeats", "2", "--budget-s", "0", *sizes),
            *(*closed, "2", "--closed-loop-preset", "tiny", "--closed-loop-head", "factorized"),
            *("--xla-backend-opt-level", "0", "--out", str(out)),
        ]
    )
    assert json.loads(out.read_text()) == report
    assert report["platform"] == "cpu" and report["args"]["repeats"] == 2
    rows = report["results"]
    assert [(r["tokens"], r["tokenizer"], r["cost"]) for r in rows] == [
        (8, "compact", "latent"),
        (8, "compact", "pixel"),
    ]
    for r in rows:
        assert r["error"] is None, r["error"]
        assert (r["population"], r["rollouts"], r["horizon"], r["head"]) == (
            _P,
            _M,
            2,
            "factorized",
        )
        assert r["preset"] == "tiny" and r["wm_params"] > 0 and r["tok_params"] > 0
        for name in ("median_ms", "min_ms", "max_ms", "compile_s"):
            assert _positive(r["act"][name]), name
            assert _positive(r["rollout"][name]), name
        assert r["act"]["min_ms"] <= r["act"]["median_ms"] <= r["act"]["max_ms"]
        assert r["act"]["repeats"] == 2 and r["rollout"]["batch"] == _P * _M
        assert math.isfinite(r["rest_ms"]) and r["breakdown_skipped"] is None
    assert rows[0]["decode"] is None
    assert _positive(rows[1]["decode"]["median_ms"]) and rows[1]["decode"]["batch"] == _P * _M
    # the rollout is timed once per (preset, tokens, head) and shared by both costs
    assert rows[0]["rollout"] == rows[1]["rollout"]

    c = report["closed_loop"]
    assert (c["episodes"], c["episodes_run"], c["chunk"], c["chunks"]) == (3, 4, 2, 2)
    assert c["steps"] == 2 and c["chunk_halved_from"] == [] and not c["stopped_early"]
    assert c["meets_goal"] is None  # fewer than 1,000 episodes: no verdict
    for name in ("compile_s", "wall_s", "episodes_per_s", "acts_per_s"):
        assert _positive(c[name]), name
    assert 0.0 <= c["success_rate"] <= 1.0


def test_repeats_budget_and_tokenizer_spec():
    x = jnp.ones(4)
    t = bench._timed(lambda a: a + 1, x, repeats=10, budget_s=1e-12)  # every call over budget
    assert t["repeats"] == bench.MIN_REPEATS and _positive(t["median_ms"])
    assert bench._timed(lambda a: a + 1, x, repeats=4, budget_s=0)["repeats"] == 4

    assert bench.tokenizer_spec("small", 8, "float32") == (
        "compact",
        {"num_tokens": 8, "dtype": "float32"},
    )
    for preset, tokens, grid in (("small", 64, 8), ("small", 256, 16), ("paper", 64, 8)):
        kind, overrides = bench.tokenizer_spec(preset, tokens, "float32")
        config = tok_registry.make_config(kind, preset, **overrides)  # validates the levels
        assert kind == "target" and config.grid == grid, (preset, tokens)
    assert bench.tokenizer_spec("paper", 64, "float32")[1]["channel_mult"] == (1, 1, 2, 2, 4, 4)
