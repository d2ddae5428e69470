"""The `wmplan` command: --help everywhere, collect + show end to end, errors exit 2."""

import pytest

from wmplan import cli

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
