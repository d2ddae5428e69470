"""CPU smoke tests of the latency suite (`wmplan bench ...`): tiny models, tiny plans, two
repeats, XLA's backend optimisation lowered; numbers must be sane, files must be written."""

import json
import math
import subprocess
import sys

import jax
import pytest

from wmplan import cli
from wmplan.bench import ceiling, sweeps, timing
from wmplan.bench import cli as bench_cli

_PLAN = (
    "--preset",
    "tiny",
    "--tokens",
    "8",
    "--heads",
    "factorized",
    "--population",
    "4",
    "--elites",
    "2",
    "--rollouts",
    "2",
    "--horizon",
    "2",
)
_FAST = (
    "--repeats",
    "2",
    "--budget-s",
    "0",
    "--ceiling-size",
    "64",
    "--xla-backend-opt-level",
    "0",
)


def _positive(x) -> bool:
    return isinstance(x, int | float) and math.isfinite(x) and x > 0


def _timing_ok(t: dict) -> None:
    assert t["repeats"] == 2 and t["min_ms"] <= t["median_ms"] <= t["max_ms"]
    assert t["p10_ms"] <= t["p90_ms"] and _positive(t["compile_s"])


def test_planning_breakdown(tmp_path, capsys):
    ate = tmp_path / "planning_summary.json"  # rows as compact_nav writes them
    ate.write_text(json.dumps([{"tokenizer": "compact8", "num_tokens": 8, "ate": 1.5}]))
    argv = ["bench", "planning", *_PLAN, "--costs", "latent", "pixel", *_FAST, "--no-xla-compiled"]
    assert cli.main([*argv, "--out", str(tmp_path), "--ate-json", str(ate)]) == 0
    out = capsys.readouterr().out
    assert "act ms" in out and "x floor" in out  # the breakdown table
    report = json.loads((tmp_path / "planning.json").read_text())
    assert report["platform"] == "cpu" and report["jax"] and report["device"]
    assert _positive(report["ceiling"]["bfloat16"]["tflops"])
    rows = report["results"]
    assert [(r["tokenizer"], r["tokens"], r["cost"]) for r in rows] == [
        ("compact", 8, "latent"),
        ("compact", 8, "pixel"),
    ]
    for r in rows:
        assert r["error"] is None, r["error"]
        assert (r["population"], r["rollouts"], r["horizon"], r["rows"]) == (4, 2, 2, 8)
        _timing_ok(r["act"])
        assert r["act"]["memory"]["total"] > r["act"]["memory"]["argument"] > 0
        for name in ("encode", "rollout", "cost"):
            _timing_ok(r["parts"][name])
        assert math.isfinite(r["rest_ms"]) and r["breakdown_skipped"] is None
        f = r["flops"]
        assert f["total"] == f["encode"] + f["rollout"] + f["decode"] > 0
        assert _positive(r["floor"]["floor_ms"]) and _positive(r["floor"]["over_floor"])
        assert (
            r["xla"]["rows"]["iteration"]["lowered_dots"]
            == r["xla"]["rows"]["iteration"]["analytic"]
        )
        assert r["xla"]["batch1"]["iteration"]["compiled"] is None  # --no-xla-compiled
    assert rows[0]["parts"]["decode"] is None and rows[0]["flops"]["decode"] == 0
    _timing_ok(rows[1]["parts"]["decode"])
    assert rows[1]["flops"]["decode"] > 0
    # the rollout is timed once per models and shared by both costs
    assert rows[0]["parts"]["rollout"] == rows[1]["parts"]["rollout"]
    for name in ("breakdown", "tokens", "bubble"):
        assert (tmp_path / f"planning_{name}.png").stat().st_size > 1000, name

    # `bench report` merges the JSON of split runs into one table, JSON and set of pictures
    merged = tmp_path / "merged"
    one = str(tmp_path / "planning.json")
    assert cli.main(["bench", "report", one, one, "--out", str(merged)]) == 0
    both = json.loads((merged / "planning.json").read_text())
    assert both["results"] == rows + rows and both["inputs"] == [one, one]
    assert (merged / "planning_breakdown.png").exists()


def test_parser_imports_no_jax():
    code = "import sys, wmplan.cli; wmplan.cli.build_parser(); assert 'jax' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_sweeps(tmp_path):
    argv = [
        "bench",
        "sweep",
        *_PLAN,
        "--sweeps",
        "precision",
        "--agreement-keys",
        "2",
        *_FAST,
        "--no-xla-compiled",
        "--out",
        str(tmp_path),
    ]
    assert cli.main(argv) == 0
    report = json.loads((tmp_path / "sweep_precision.json").read_text())
    rows = report["results"]
    assert [(r["sweep_value"], r["dtype"]) for r in rows] == [
        ("float32", "float32"),
        ("bfloat16", "bfloat16"),
    ]
    assert all(r["error"] is None and r["parts"] is None for r in rows)
    a = rows[1]["agreement"]
    assert a["keys"] == 2 and 0.0 <= a["same_best_index"] <= 1.0 and a["action_l2_max"] >= 0
    assert a["weights"] == "random"
    assert (tmp_path / "sweep_precision.png").stat().st_size > 1000


@pytest.mark.parametrize("name", sorted(bench_cli.SWEEP_DEFAULTS))
def test_sweep_points(name):
    args = bench_cli.parser("sweep").parse_args(list(_PLAN))
    value = sweeps.parse_values(name, None)[-1]
    mspec, spec = sweeps.point(args, name, value, "tiny", 8, "factorized", "latent")
    got = {
        "population": spec.population,
        "rollouts": spec.rollouts,
        "horizon": spec.horizon,
        "agents": spec.agents,
        "wm_steps": mspec.wm_steps,
        "size": mspec.size,
        "precision": mspec.dtype,
    }[name]
    assert got == value
    assert spec.rows == spec.agents * spec.population * spec.rollouts


def test_train(tmp_path):
    argv = [
        "bench",
        "train",
        "--what",
        "target",
        "world-model",
        "--preset",
        "tiny",
        "--tokens",
        "8",
        "--heads",
        "factorized",
        "--batch-size",
        "2",
        *_FAST,
        "--out",
        str(tmp_path),
    ]
    assert cli.main(argv) == 0
    rows = json.loads((tmp_path / "train.json").read_text())["results"]
    assert [(r["what"], r["tokens"]) for r in rows] == [("target", 64), ("world-model", 8)]
    for r in rows:
        assert r["error"] is None, r["error"]
        _timing_ok(r["step"])
        assert _positive(r["examples_per_s"]) and _positive(r["flops_per_step"])
        assert _positive(r["bytes_per_step"]) and _positive(r["memory_floor"]["fraction"])
        w = r["written"]
        sizes = [b for _, b, _ in w["by_shape"]]
        assert 0 < sum(sizes) <= w["total"] and sizes == sorted(sizes, reverse=True)
    assert rows[1]["tokens_per_s"] == pytest.approx(8 * rows[1]["examples_per_s"])
    assert rows[0]["attention"] is None and rows[1]["attention"] == "xla"


def test_train_attention_reaches_the_compact_tokenizer(tmp_path):
    """--attention cudnn builds the compact tokenizer with cuDNN attention: on a CPU its
    tracing fails in JAX's cuDNN attention and the row records that error."""
    argv = ["bench", "train", "--what", "compact", "--preset", "tiny", "--tokens", "8"]
    argv += ["--dtype", "bfloat16", "--attention", "cudnn", "--batch-size", "2", *_FAST]
    assert cli.main([*argv, "--out", str(tmp_path)]) == 0
    (row,) = json.loads((tmp_path / "train.json").read_text())["results"]
    if jax.default_backend() == "cpu":
        assert "cuDNN" in row["error"], row["error"]
    else:
        assert row["error"] is None and row["attention"] == "cudnn"


def test_ceiling_and_floor(tmp_path):
    report = ceiling.run(
        bench_cli.parser("ceiling").parse_args(
            ["--ceiling-size", "32", "--repeats", "2", "--out", str(tmp_path / "c.json")]
        )
    )
    assert json.loads((tmp_path / "c.json").read_text()) == json.loads(json.dumps(report))
    assert all(_positive(report["ceiling"][p]["tflops"]) for p in ceiling.PRECISIONS)
    f = ceiling.against_floor(2e12, measured_ms=4.0, tflops=1.0)  # floor 2 s, measured 4 ms
    assert f["floor_ms"] == pytest.approx(2000.0) and f["achieved_tflops"] == pytest.approx(500)
    assert f["over_floor"] == pytest.approx(0.002) and f["fraction"] == pytest.approx(500)
    assert ceiling.against_floor(0.0, 1.0, 1.0)["over_floor"] is None
    mem = report["ceiling"]["memory"]
    assert mem["bytes_per_call"] == 2 * mem["passes"] * mem["array_bytes"]
    assert _positive(mem["gbps"])
    b = ceiling.against_bandwidth(4e9, measured_ms=4.0, gbps=2000.0)  # floor 2 ms
    assert b["floor_ms"] == pytest.approx(2.0) and b["achieved_gbps"] == pytest.approx(1000)
    assert b["over_floor"] == pytest.approx(2.0) and b["fraction"] == pytest.approx(0.5)
    assert ceiling.against_bandwidth(None, 1.0, 1.0)["floor_ms"] is None
    with pytest.raises(ValueError, match="array_bytes"):
        ceiling.bandwidth_ceiling(2)
    assert timing.output_paths(tmp_path / "x.json", "planning")[1].endswith("x_")
    assert timing.output_paths(tmp_path, "planning")[0] == tmp_path / "planning.json"
    s = timing.summarize_ms([0.001, 0.003, 0.002])
    assert (s["median_ms"], s["min_ms"], s["max_ms"], s["repeats"]) == (2.0, 1.0, 3.0, 3)


def test_save_figure_writes_a_whole_png_or_nothing(tmp_path):
    import matplotlib.pyplot as plt

    from wmplan.bench.plots import save_figure

    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    out = save_figure(fig, tmp_path / "sub" / "ok.png")
    assert (tmp_path / "sub" / "ok.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert out == str(tmp_path / "sub" / "ok.png")
    assert not plt.fignum_exists(fig.number)  # closed

    fig, ax = plt.subplots()
    ax.set_title("$\\notacommand$")  # mathtext fails while drawing
    with pytest.raises(ValueError):
        save_figure(fig, tmp_path / "bad.png")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sub"]
    assert not plt.fignum_exists(fig.number)


def _sweep_row(size, value, ms):
    act = {"median_ms": ms, "p10_ms": ms, "p90_ms": ms, "memory": {"total": 2**20}}
    return {
        "sweep": "precision", "sweep_value": value, "size": size, "tokenizer": "compact",
        "tokens": 16, "head": "full", "cost": "latent", "act": act, "error": None,
        "floor": {"floor_ms": ms / 4}, "device_peak_bytes": None,
    }  # fmt: skip


def test_sweep_plot_draws_one_line_per_model_size(tmp_path):
    from wmplan.bench import plots

    rows = [
        _sweep_row(size, value, ms)
        for size, value, ms in [
            ("small", "float32", 219.0),
            ("small", "bfloat16", 121.0),
            ("paper", "float32", 571.0),
            ("paper", "bfloat16", 289.0),
        ]
    ]
    values, lines = plots.sweep_lines(rows, "precision")
    assert values == ["float32", "bfloat16"]
    assert {k: [x for x, _ in v] for k, v in lines.items()} == {"small": [0, 1], "paper": [0, 1]}
    assert [r["act"]["median_ms"] for _, r in lines["paper"]] == [571.0, 289.0]
    # the size sweep is one line over the sizes
    sized = [{**r, "sweep": "size", "sweep_value": r["size"]} for r in rows[::2]]
    assert list(plots.sweep_lines(sized, "size")[1]) == ["all"]
    path = plots.sweep(rows, "precision", str(tmp_path / "p.png"))
    assert (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG" and path.endswith("p.png")
