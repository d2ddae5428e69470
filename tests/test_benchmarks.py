"""CPU smoke tests of the benchmark scripts: they run at tiny sizes and report sane numbers."""

import json

import pytest

from benchmarks import envs as env_bench
from benchmarks import tokenizers as tok_bench
from benchmarks import world_models as wm_bench


def test_env_benchmark_smoke(tmp_path):
    out = tmp_path / "envs.json"
    report = env_bench.main(
        [
            "--tasks",
            "nav",
            "--batch",
            "2",
            "--steps",
            "1",
            "--repeats",
            "1",
            "--image-size",
            "16",
            "--out",
            str(out),
        ]
    )
    (r,) = report["results"]
    assert r["physics"]["physics_steps_per_s"] == pytest.approx(
        r["physics"]["control_steps_per_s"] * 10, rel=1e-9
    )
    assert r["env"]["env_steps_per_s"] > 0 and r["render"]["frames_per_s"] > 0
    assert json.loads(out.read_text())["device"] == report["device"]


def test_tokenizer_benchmark_smoke(tmp_path):
    report = tok_bench.main(
        [
            "--preset",
            "tiny",
            "--tokens",
            "8",
            "--encode-batch",
            "2",
            "--steps",
            "2",
            "--repeats",
            "1",
            "--out",
            str(tmp_path / "t.json"),
        ]
    )
    kinds = [(r["kind"], r["num_tokens"]) for r in report["results"]]
    assert kinds == [("target", 64), ("compact", 8)]
    assert all(r["encode"]["images_per_s"] > 0 for r in report["results"])
    assert report["results"][1]["decode"]["steps"] == 2


def test_world_model_benchmark_smoke(tmp_path):
    out = tmp_path / "wm.json"
    argv = ["--kinds", "nav", "manip", "--presets", "tiny", "--tokens", "8", "--batches", "1"]
    report = wm_bench.main([*argv, "--horizon", "2", "--repeats", "1", "--out", str(out)])
    assert json.loads(out.read_text()) == report
    assert [(r["kind"], r["num_tokens"], r["batch"]) for r in report["results"]] == [
        ("nav", 8, 1),
        ("manip", 8, 1),
    ]
    for r in report["results"]:
        assert r["vocab_size"] == 64000 and r["decode_steps"] == 4 and r["params"] > 0
        for name in ("step1", "rollout"):
            assert r[name]["median_s"] > 0 and r[name]["compile_s"] > 0, name
        # 2 frames x 4 unmasking steps ~ 8 single-step calls; XLA's own count of the compiled
        # rollout is ~1-2 of them (each loop body counted once), which this would catch
        assert r["rollout"]["flops"] > 2 * r["horizon"] * r["step1"]["flops"], r["kind"]


def test_world_model_benchmark_heads():
    argv = ["--kinds", "manip", "--presets", "tiny", "--tokens", "8", "--batches", "1"]
    report = wm_bench.main(
        [*argv, "--heads", "full", "factorized", "--horizon", "2", "--repeats", "1"]
    )
    full, fact = report["results"]
    assert (full["head"], fact["head"]) == ("full", "factorized")
    # only the output layer differs: dim 64 (+ bias) -> 64,000 logits vs 8+8+8+5+5+5 = 39
    assert full["params"] - fact["params"] == (64 + 1) * (64000 - 39)
    # and at tiny (dim 64) that layer is most of a step's FLOPs
    assert fact["step1"]["flops"] < full["step1"]["flops"] / 2
