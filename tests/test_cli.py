"""The `wmplan` command: --help everywhere, collect + show end to end, errors exit 2."""

import json

import pytest

from tests.data.test_tokens import tiny_world
from wmplan import cli
from wmplan.config import parse_key_values

_SUBCOMMANDS = [
    ["tasks"],
    ["collect"],
    ["import"],
    ["import", "nwm"],
    ["show"],
    ["quickstart"],
    ["train"],
    ["train", "tokenizer"],
    ["eval"],
    ["eval", "tokenizer"],
    ["train", "world-model"],
    ["eval", "world-model"],
]


@pytest.mark.parametrize("argv", _SUBCOMMANDS)
def test_help(argv, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main([*argv, "--help"])
    assert e.value.code == 0
    assert "usage: wmplan" in capsys.readouterr().out


def test_collect_and_show(tmp_path, capsys):
    out = tmp_path / "ds"
    rc = cli.main(
        [
            "collect",
            "--task",
            "nav",
            "--episodes",
            "2",
            "--steps",
            "3",
            "--out",
            str(out),
            "--set",
            "image_size=16",
            "--set",
            "topdown=true",
            "--set",
            "num_obstacles=2",
            "--preview",
            str(tmp_path / "p.png"),
            "--no-progress",
        ]
    )
    assert rc == 0
    assert "wrote 2 episodes (8 frames)" in capsys.readouterr().out
    assert (tmp_path / "p.png").stat().st_size > 100
    assert cli.main(["show", str(out), "--out", str(tmp_path / "s.png")]) == 0
    assert (tmp_path / "s.png").exists()


def test_errors_exit_2(tmp_path, capsys):
    rc = cli.main(
        [
            "collect",
            "--task",
            "nope",
            "--episodes",
            "1",
            "--steps",
            "1",
            "--out",
            str(tmp_path / "x"),
            "--no-progress",
        ]
    )
    assert rc == 2
    assert "unknown task 'nope'" in capsys.readouterr().err
    assert cli.main(["show", str(tmp_path / "missing"), "--out", str(tmp_path / "y.png")]) == 2


def test_train_and_eval_world_model(tmp_path_factory, tmp_path, capsys):
    world = tiny_world(tmp_path_factory)
    run = tmp_path / "wm"
    rc = cli.main(
        [
            "train",
            "world-model",
            "--kind",
            "nav",
            "--preset",
            "tiny",
            "--tokenizer",
            world.tokenizer,
            "--data",
            world.data,
            "--out",
            str(run),
            "--steps",
            "2",
            "--batch-size",
            "4",
            "--log-every",
            "1",
            "--ckpt-every",
            "2",
            "--set",
            "depth=1",
            "--no-progress",
        ]
    )
    assert rc == 0
    assert "trained nav world model to step 2: {" in capsys.readouterr().out
    config = json.loads((run / "config.json").read_text())
    assert config["world_model"]["overrides"] == [["depth", 1]]
    assert config["world_model"]["action_scale"] == [1.0] * 3  # the data's actions are in [-1, 1]
    assert config["run"]["batch_size"] == 4 and config["run"]["steps"] == 2
    out = tmp_path / "eval"
    argv = ["eval", "world-model", str(run), "--data", world.heldout, "--out", str(out)]
    assert cli.main([*argv, "--horizon", "2", "--windows", "4"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[:4] == ["kind", "tokens", "1-step", "acc"]
    row = lines[1].split()
    assert row[:2] == ["nav", "64"] and len(row) == 4 + 2  # kind, N, acc, dist, 2 PSNRs
    assert lines[-1] == f"wrote {out / 'world_model_eval.json'}"
    (m,) = json.loads((out / "world_model_eval.json").read_text())["results"]
    assert (m["horizon"], m["windows"]) == (2, 4)  # 6 windows fit; --windows caps them
    assert row[4:] == [f"{x:.1f}" for x in m["rollout_psnr"]]


def test_world_model_errors_exit_2(tmp_path_factory, tmp_path, capsys):
    world = tiny_world(tmp_path_factory)
    missing = tmp_path / "no-tokenizer"
    argv = ["train", "world-model", "--kind", "nav", "--preset", "tiny", "--no-progress"]
    out = tmp_path / "x"
    rc = cli.main([*argv, "--tokenizer", str(missing), "--data", world.data, "--out", str(out)])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and str(missing) in err
    assert not out.exists()  # refused before anything is written
    rc = cli.main(
        [*argv, "--tokenizer", world.tokenizer, "--data", world.data, "--out", str(tmp_path / "y")]
        + ["--set", "action_dim=2"]  # the data's actions are 3-d
    )
    assert rc == 2
    assert "action_dim=2 disagrees" in capsys.readouterr().err
    rc = cli.main(
        ["eval", "world-model", world.tokenizer, "--data", world.heldout, "--out", str(tmp_path)]
    )
    assert rc == 2
    assert "not a world-model run" in capsys.readouterr().err


def test_set_items_parse_as_literals_or_strings():
    parsed = parse_key_values(["image_size=64", "head=factorized", "frozen=True", "x=false",
                               "levels=(8, 5)", " name =a=b"])  # fmt: skip
    assert parsed == {"image_size": 64, "head": "factorized", "frozen": True, "x": False,
                      "levels": (8, 5), "name": "a=b"}  # fmt: skip
    for bad in ("image_size", "=3"):
        with pytest.raises(ValueError, match=f"--set expects KEY=VALUE items; got '{bad}'"):
            parse_key_values([bad])
    with pytest.raises(SystemExit, match="error: --set expects KEY=VALUE items"):
        cli._parse_overrides(["image_size"])
