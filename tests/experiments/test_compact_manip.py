"""The manipulation pipeline end to end (`wmplan.experiments.compact_manip.main`) at toy sizes:
push collection, target tokenizer, manip world model, world-model eval, IDM and its table,
the hierarchical and direct-CEM closed loop in one program, and the Fig. 10 comparison, all
writing their files and `table.md`; a rerun reuses everything.

Only the target tokenizer (``--tokens`` with no counts): each CompACT tokenizer adds its own
tokenizer, world model, IDM and closed-loop compiles (~2.5 minutes more on 2 busy CPU
cores); the compact path runs in the launcher exactly as the target path does. Compiling
dominates: ~100 s on 2 CPU cores (collection ~40 s, closed loop ~20 s).
"""

import json

import pytest

from wmplan.experiments.compact_manip import main
from wmplan.planning import AgentConfig
from wmplan.planning.hierarchical import from_runs

_ARGS = [
    "--task", "push", "--preset", "tiny", "--image-size", "16", "--episodes", "6",
    "--heldout-episodes", "3", "--steps-per-episode", "8", "--target-steps", "4",
    "--wm-steps", "4", "--target-wm-steps", "3", "--idm-steps", "4", "--tokens",
    "--closed-loop-episodes", "2",
    "--closed-loop-steps", "2", "--population", "8", "--elites", "2", "--iterations", "1",
    "--idm-sample-steps", "4", "--video-windows", "4", "--batch-size", "4", "--fast-compile",
    "--wm-set", "token_embed=digits", "--idm-set", "token_embed=digits", "--no-progress",
]  # fmt: skip


@pytest.mark.slow
def test_tiny_pipeline_writes_the_tables(tmp_path, capsys):
    out = tmp_path / "manip"
    assert main([*_ARGS, "--out", str(out)]) == 0
    table = (out / "table.md").read_text()
    for heading in ("Tab. 3", "Tab. 2", "Fig. 10", "World models"):
        assert heading in table, heading
    assert (
        "| target | 64 | IDM (hierarchical) |" in table and "| target | 64 | direct CEM |" in table
    )
    assert "true frames (estimator floor)" in table
    report = json.loads((out / "manip_target" / "manipulation.json").read_text())
    assert set(report["modes"]) == {"idm", "cem"} and report["episodes"] == 2
    assert report["measured"] == "block (x, y, yaw)" and report["tolerance"] == 0.02
    for mode in report["modes"].values():
        assert 0.0 <= mode["success_rate"] <= 1.0 and mode["final_dist"] >= 0
        assert len(mode["per_episode"]["final_dist"]) == 2
        assert mode["idm_vs_planner_l1"] is not None
    video = json.loads((out / "video" / "video_prediction.json").read_text())
    assert video["task"] == "push" and video["horizon"] == 4  # the tiny WM's trained horizon
    ee = video["results"][0]["ee"]
    assert len(ee["ee_error_m"]) == 4 and 0.0 <= ee["mean_found"] <= 1.0
    for picture in ("manip_target/closed_loop.png", "video/video_prediction.png",
                    "wm_eval/rollouts.png"):  # fmt: skip
        assert (out / picture).stat().st_size > 0, picture
    wm_config = json.loads((out / "wm_target" / "config.json").read_text())
    assert wm_config["run"]["steps"] == 3  # --target-wm-steps over --wm-steps
    readout = json.loads((out / "stages" / "action_readout.json").read_text())["result"]
    assert readout["pairs"] == 3 * 8 and set(readout["results"]) == {"target"}
    assert "| true frames (locator floor) |" in table and "R² read off reconstructions" in table
    idm = json.loads((out / "stages" / "idm_target.json").read_text())["result"]
    assert idm["pairs"] > 0 and idm["l1"] >= 0
    assert idm["train_pairs"] == 2 * idm["pairs"]  # 6 training episodes, 3 held out
    assert "R² on training pairs" in table and f"| {idm['train_r2']:.3f} |" in table
    # --wm-set / --idm-set reach the runs' configs
    assert ["token_embed", "digits"] in wm_config["world_model"]["overrides"]
    idm_config = json.loads((out / "idm_target" / "config.json").read_text())["idm"]
    assert ["token_embed", "digits"] in idm_config["overrides"]
    config = AgentConfig(parametrization="free", horizon=2, max_step=(0.05, 0.05))
    h = from_runs(str(out / "wm_target"), str(out / "idm_target"), config)
    assert (h.num_tokens, h.action_dim, h.context) == (64, 2, 2)

    # a rerun finds every stage done: same table, nothing evaluated again
    capsys.readouterr()
    before = {p: p.stat().st_mtime_ns for p in (out / "stages").iterdir()}
    assert main([*_ARGS, "--out", str(out)]) == 0
    assert (out / "table.md").read_text() == table
    assert {p: p.stat().st_mtime_ns for p in (out / "stages").iterdir()} == before
