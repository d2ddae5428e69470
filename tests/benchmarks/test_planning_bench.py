"""CPU smoke test of `python -m benchmarks.planning` (the shim over `wmplan.bench.planning`):
tiny models, a few calls, the closed loop, sane numbers. The breakdown with both costs, the
sweeps and the FLOP counter are tested in tests/bench/."""

import json
import math

import jax.numpy as jnp
import pytest

from benchmarks import planning as bench
from wmplan.bench import models, timing
from wmplan.tokenizers import registry as tok_registry

_P, _M = 4, 2


def _positive(x) -> bool:
    return isinstance(x, int | float) and math.isfinite(x) and x > 0


def test_planning_benchmark_smoke(tmp_path, capsys):
    out = tmp_path / "planning.json"
    sizes = ["--population", str(_P), "--elites", "2", "--rollouts", str(_M), "--horizon", "2"]
    closed = ["--closed-loop-episodes", "3", "--closed-loop-steps", "2", "--closed-loop-chunk"]
    report = bench.main(
        [
            *("--presets", "tiny", "--tokens", "8", "--costs", "latent", "--heads", "factorized"),
            *("--repeats", "2", "--budget-s", "0", "--ceiling-size", "32", *sizes),
            *(*closed, "2", "--closed-loop-preset", "tiny", "--closed-loop-head", "factorized"),
            *("--xla-backend-opt-level", "0", "--no-xla-compiled", "--out", str(out)),
        ]
    )
    assert json.loads(out.read_text()) == json.loads(json.dumps(report))
    assert report["platform"] == "cpu" and report["args"]["repeats"] == 2
    assert (tmp_path / "planning_breakdown.png").exists()
    (r,) = report["results"]
    assert (r["tokens"], r["tokenizer"], r["cost"], r["error"]) == (8, "compact", "latent", None)
    assert (r["population"], r["rollouts"], r["horizon"], r["head"]) == (_P, _M, 2, "factorized")
    assert r["size"] == "tiny" and r["wm_params"] > 0 and r["tok_params"] > 0
    for t in (r["act"], r["parts"]["rollout"]):
        for name in ("median_ms", "min_ms", "max_ms", "compile_s"):
            assert _positive(t[name]), name
    assert r["act"]["min_ms"] <= r["act"]["median_ms"] <= r["act"]["max_ms"]
    assert r["act"]["repeats"] == 2 and r["rows"] == _P * _M
    assert math.isfinite(r["rest_ms"]) and r["breakdown_skipped"] is None

    c = report["closed_loop"]
    assert (c["episodes"], c["episodes_run"], c["chunk"], c["chunks"]) == (3, 4, 2, 2)
    assert c["steps"] == 2 and c["chunk_halved_from"] == [] and not c["stopped_early"]
    assert c["devices"] == 1
    assert c["planned_chunks"] == 2 and c["partial"] is False
    assert math.isclose(c["wall_s_per_chunk"], c["wall_s"] / 2)
    log = capsys.readouterr().out  # progress after the compile and each chunk but the last
    assert "closed loop: compiled + first chunk of 2 episodes" in log
    assert "closed loop: chunk 1/2" in log and "chunk 2/2" not in log
    assert c["meets_goal"] is None  # fewer than 1,000 episodes: no verdict
    for name in ("compile_s", "wall_s", "episodes_per_s", "acts_per_s"):
        assert _positive(c[name]), name
    assert 0.0 <= c["success_rate"] <= 1.0
    # T = 2 acts of a 2-episode chunk, each twice the FLOPs of the one-agent plan above
    assert math.isclose(c["flops_per_chunk"], 2 * 2 * r["flops"]["total"])
    assert c["rollout_bytes_per_chunk"] is None  # --no-xla-compiled
    assert _positive(c["floor"]["fraction"]) and c["memory_floor"]["floor_ms"] is None
    assert "of the matmul ceiling" in log


def test_repeats_budget_and_tokenizer_spec():
    x = jnp.ones(4)
    t = timing.timed_program(lambda a: a + 1, x, repeats=10, budget_s=1e-12)  # all over budget
    assert t["repeats"] == timing.MIN_REPEATS and _positive(t["median_ms"])
    assert timing.timed_program(lambda a: a + 1, x, repeats=4, budget_s=0)["repeats"] == 4

    assert models.tokenizer_spec("small", 8, "float32") == (
        "compact",
        {"num_tokens": 8, "dtype": "float32"},
    )
    for preset, tokens, grid in (("small", 64, 8), ("small", 256, 16), ("paper", 64, 8)):
        kind, overrides = models.tokenizer_spec(preset, tokens, "float32")
        config = tok_registry.make_config(kind, preset, **overrides)  # validates the levels
        assert kind == "target" and config.grid == grid, (preset, tokens)
    assert models.tokenizer_spec("paper", 64, "float32")[1]["channel_mult"] == (1, 1, 2, 2, 4, 4)


def test_attention_flag_reaches_the_world_model():
    from wmplan.bench import cli, planning

    args = cli.parser("planning").parse_args(["--dtype", "bfloat16", "--attention", "cudnn"])
    spec = planning.model_spec(args, "small", 8, "factorized")
    assert spec.attention == "cudnn" and spec.world_model_overrides()["attention"] == "cudnn"
    kind, tok = models.build_tokenizer(spec)
    wm = models.build_world_model(spec, tok)
    assert (wm.config.attention, wm.net.attention, wm.config.dtype) == (
        "cudnn",
        "cudnn",
        "bfloat16",
    )
    default = cli.parser("planning").parse_args([])
    assert planning.model_spec(default, "small", 8, "full").attention == "xla"


@pytest.mark.parametrize("devices", ["0", "2", "64"])  # 2 does not divide the chunk of 3
def test_closed_loop_devices_are_checked_first(devices, tmp_path):
    argv = ["--presets", "tiny", "--closed-loop-episodes", "3", "--closed-loop-chunk", "3"]
    with pytest.raises(ValueError, match="--closed-loop-devices"):
        bench.main([*argv, "--closed-loop-devices", devices, "--out", str(tmp_path / "p.json")])
    assert not (tmp_path / "p.json").exists()
