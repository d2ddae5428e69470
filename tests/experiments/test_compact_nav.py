"""The CompACT nav experiment end to end at the smallest sizes, its resume and its settings."""

import argparse
import dataclasses
import json
import math

import pytest
from PIL import Image

from wmplan.experiments import compact_nav

# One compact tokenizer and one world model keep the run to ~2 minutes on 2 CPU cores.
_TINY = dataclasses.replace(
    compact_nav.PRESETS["quickstart"],
    episodes=8, steps_per_episode=13, heldout_episodes=4, target_steps=4, tok_steps=4,
    wm_steps=4, tokens=(8,), wm_on=("compact8",), batch_size=4, pairs=3, population=4,
    rollouts=1, closed_loop_episodes=0, closed_loop_steps=2, tokenizer_eval_frames=8,
    latency_repeats=1,
)  # fmt: skip


def test_pipeline_runs_end_to_end_and_resumes(tmp_path):
    lines = []
    result = compact_nav.run(_TINY, tmp_path, progress=False, log=lines.append)
    assert list(result["tokenizers"]) == ["target", "compact8"]
    assert list(result["world_models"]) == ["compact8"]
    (row,) = result["rows"]
    assert row["tokenizer"] == "compact8" and row["num_tokens"] == 8
    assert math.isfinite(row["ate"]) and row["ate"] >= 0 and math.isfinite(row["rpe"])
    assert row["closed_loop"] is None  # (closed loop: tests/planning/test_mpc.py)
    table = (tmp_path / "table.md").read_text()
    assert "| compact8 | 8 |" in table and "plan latency (ms)" in table
    assert f"{row['ate_stand_still']:.3f} / {row['rpe_stand_still']:.3f}" in table
    assert f"{row['ate_oracle']:.3f} / {row['rpe_oracle']:.3f}" in table
    summary = json.loads((tmp_path / "planning_summary.json").read_text())
    assert summary[0]["tokenizer"] == "compact8"
    for name in ("eval/tokenizer_eval.json", "wm_eval/world_model_eval.json",
                 "plan_compact8/planning.json", "plan_compact8/trajectories.png",
                 "ate_latency.png"):  # fmt: skip
        assert (tmp_path / name).is_file(), name
    # the world model was trained with the factorised head of the preset
    wm_config = json.loads((tmp_path / "wm_compact8" / "config.json").read_text())
    assert ["head", "factorized"] in wm_config["world_model"]["overrides"]

    # a rerun finds every stage done: no training step runs again, evaluations come from
    # <out>/stages/, the same table comes back
    def steps_logged(run_dir):
        return (tmp_path / run_dir / "metrics.jsonl").read_text().count("\n")

    before = {d: steps_logged(d) for d in ("target", "compact8", "wm_compact8")}
    again = compact_nav.run(_TINY, tmp_path, progress=False, log=lines.append)
    assert {d: steps_logged(d) for d in before} == before
    assert again["rows"][0]["ate"] == pytest.approx(row["ate"])
    assert (tmp_path / "stages" / "plan_compact8.json").is_file()
    # the closed loop is a stage of its own: asking for it (and skipping the evaluations)
    # reuses the cached open-loop row and adds the closed-loop columns to the table
    looped = dataclasses.replace(
        _TINY, closed_loop_episodes=2, closed_loop_steps=2, skip=("tokenizer_eval", "wm_eval")
    )
    lines.clear()
    (row3,) = compact_nav.run(looped, tmp_path, progress=False, log=lines.append)["rows"]
    assert row3["ate"] == row["ate"] and row3["plan_latency"] == row["plan_latency"]
    cl = row3["closed_loop"]
    assert cl["episodes"] == 2 and cl["max_steps"] == 2 and 0.0 <= cl["success_rate"] <= 1.0
    assert math.isfinite(cl["final_dist"]) and cl["final_dist"] >= 0
    assert not any("evaluating" in line for line in lines)
    assert any("closed loop with the compact8" in line for line in lines)
    assert (tmp_path / "stages" / "closed_loop_compact8.json").is_file()
    assert "| compact8 | 8 |" in (table := (tmp_path / "table.md").read_text())
    assert f"{cl['success_rate']:.2f} (2)" in table
    # a changed setting invalidates the cached evaluations (the planning pairs here)
    fewer = dataclasses.replace(_TINY, pairs=2)
    assert (
        compact_nav.run(fewer, tmp_path, progress=False, log=lines.append)["rows"][0]["pairs"] == 2
    )


def test_each_planning_row_rewrites_the_table_atomically(tmp_path):
    # the table is rewritten after every world model's row, so a run stopped between two
    # planning stages still leaves the rows it has
    row = {"tokenizer": "compact8", "num_tokens": 8, "ate": 0.5, "rpe": 0.1, "device": "cpu",
           "plan_latency": {"median_s": 0.01}, "closed_loop": None}  # fmt: skip
    for rows in ([row], [row, {**row, "tokenizer": "target", "num_tokens": 64}]):
        compact_nav._write_table(tmp_path, rows, _TINY)
        summary = json.loads((tmp_path / "planning_summary.json").read_text())
        assert [r["tokenizer"] for r in summary] == [r["tokenizer"] for r in rows]
        table = (tmp_path / "table.md").read_text()
        assert table.count("| compact8 | 8 |") == 1 and ("| target | 64 |" in table) == (
            len(rows) == 2
        )
    assert not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob("*.tmp.png"))
    # Fig. 8's picture is redrawn with the rows (these have no memory: equal bubbles)
    assert Image.open(tmp_path / "ate_latency.png").size[0] > 0


def test_ate_latency_picture_needs_a_latency(tmp_path):
    from wmplan.eval.planning import plot_ate_latency

    assert plot_ate_latency([{"tokenizer": "compact8", "num_tokens": 8, "ate": 0.5}],
                            tmp_path / "a.png") is None  # fmt: skip
    assert not (tmp_path / "a.png").exists()


def test_deadline_skips_later_stages(tmp_path):
    cfg = dataclasses.replace(_TINY, deadline=0.0)
    lines = []
    result = compact_nav.run(cfg, tmp_path, progress=False, log=lines.append)
    assert result["rows"] == [] and result["tokenizers"] == {}
    assert any("deadline reached" in line for line in lines)
    assert not (tmp_path / "table.md").exists()


def test_decode_steps_cap_applies_only_to_many_token_models():
    cfg = dataclasses.replace(_TINY, max_wm_decode_steps=16, wm_overrides=(("head", "full"),))
    assert compact_nav.world_model_overrides(cfg, 16) == (("head", "full"),)  # 8 steps
    assert compact_nav.world_model_overrides(cfg, 32) == (("head", "full"),)  # 16 steps
    assert compact_nav.world_model_overrides(cfg, 256) == (("head", "full"), ("decode_steps", 16))
    uncapped = dataclasses.replace(cfg, max_wm_decode_steps=None)
    assert compact_nav.world_model_overrides(uncapped, 256) == (("head", "full"),)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"preset": "huge"}, "preset"),
        ({"episodes": 0}, "episodes"),
        ({"steps_per_episode": 8}, "steps_per_episode"),
        ({"tokens": ()}, "tokens"),
        ({"closed_loop_episodes": -1}, "closed_loop_episodes"),
        ({"max_wm_decode_steps": 0}, "max_wm_decode_steps"),
        ({"closed_loop_on": ("compact32",)}, "closed_loop_on"),
        ({"wm_on": ("compact7",)}, "wm_on"),
        ({"skip": ("planning",)}, "skip"),
    ],
)
def test_bad_settings_name_the_field(change, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(_TINY, **change).validate()


def test_flags_override_the_preset():
    p = argparse.ArgumentParser()
    compact_nav.add_arguments(p)
    args = p.parse_args(["--preset", "quickstart", "--wm-steps", "7", "--tokens", "16",
                         "--model-preset", "small", "--skip", "wm_eval"])  # fmt: skip
    cfg = compact_nav.config_from_args(args)
    assert cfg.wm_steps == 7 and cfg.tokens == (16,) and cfg.preset == "small"
    assert cfg.skip == ("wm_eval",)
    assert cfg.pairs == compact_nav.PRESETS["quickstart"].pairs
    assert cfg.compact_overrides == ()
    args = p.parse_args(["--compact-set", "features=target", "usage_weight=0.2"])
    cfg = compact_nav.config_from_args(args)
    assert cfg.compact_overrides == (("features", "target"), ("usage_weight", 0.2))
    with pytest.raises(ValueError, match="--compact-set expects KEY=VALUE items; got 'target'"):
        compact_nav.config_from_args(p.parse_args(["--compact-set", "target"]))
    # --wm-set goes on top of the preset's world-model overrides (quickstart: factorised head)
    args = p.parse_args(["--preset", "quickstart", "--wm-set", "token_embed=digits"])
    cfg = compact_nav.config_from_args(args)
    assert dict(cfg.wm_overrides) == {"head": "factorized", "token_embed": "digits"}
    args = p.parse_args(["--preset", "quickstart", "--wm-set", "head=full"])
    assert compact_nav.config_from_args(args).wm_overrides == (("head", "full"),)
