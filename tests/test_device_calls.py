"""The GPU runs in benchmarks/device_calls/*.sh use flags their programs accept.

A device session is 30 minutes; a flag renamed in the code but not in a script costs a whole
call. Every command a script times is parsed here by the program's own argument parser (the
real `parse_args`, stopped right after it returns), and the nav experiment's settings are
validated as its `main` would.
"""

from __future__ import annotations

import argparse
import pathlib
import re
import shlex

import pytest

from benchmarks import scaling as scaling_bench
from benchmarks import sharding as sharding_bench
from benchmarks import world_models as wm_bench
from wmplan import cli
from wmplan.experiments import compact_manip, compact_nav

CALLS = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "device_calls"
MAINS = {
    ("-m", "benchmarks.sharding"): sharding_bench.main,
    ("-m", "benchmarks.scaling"): scaling_bench.main,
    ("-m", "benchmarks.world_models"): wm_bench.main,
    ("experiments/compact_nav.py",): compact_nav.main,
    ("experiments/compact_manip.py",): compact_manip.main,
}


class _Parsed(Exception):
    def __init__(self, namespace: argparse.Namespace):
        super().__init__("parsed")
        self.namespace = namespace


def _commands() -> list[tuple[str, list[str]]]:
    """(script name, argv after `timeout N` or `due NAME`) of every timed command of every
    script."""
    found = []
    for script in sorted(CALLS.glob("call*.sh")):
        defined = {"B": "python3 -m wmplan.cli bench"}  # env.sh's
        for line in script.read_text().splitlines():
            for name, value in defined.items():
                line = line.replace(f"${name} ", f"{value} ")
            computed = re.match(r"([A-Z][A-Z0-9]*)=\$\(", line)  # N=$(nvidia-smi ...), C=$((..))
            if computed:  # known only on the device: a device count of 2 stands in for it
                defined[computed.group(1)] = "2"
                continue
            words = shlex.split(line, comments=True)
            if len(words) == 1 and re.fullmatch(r"[A-Z0-9]+=.+", words[0]):  # S8="planning ..."
                name, value = words[0].split("=", 1)
                defined[name] = value
                continue
            while words and ("=" in words[0] or words[0] == "base"):  # VAR=value, call8's base
                words = words[1:]
            if not words or words[0] not in ("timeout", "due"):  # `due NAME CMD`: call18.sh's
                continue
            argv = words[2:]
            for stop in (">", ">>", "2>&1"):  # drop redirections
                if stop in argv:
                    argv = argv[: argv.index(stop)]
            found.append((script.name, [w.replace("$OUT", "/tmp/out") for w in argv]))
    return found


def test_every_script_has_commands():
    names = {name for name, _ in _commands()}
    assert {"call0.sh", "call1.sh", "call2.sh", "call3.sh"} <= names


@pytest.mark.parametrize("script,argv", _commands(), ids=lambda v: v if isinstance(v, str) else "")
def test_command_parses(script, argv, monkeypatch):
    assert argv[0] == "python3", (script, argv)
    if argv[1:4] == ["-m", "wmplan.cli", "bench"]:
        run, args = cli.main, argv[3:]
    else:
        key = next((k for k in MAINS if tuple(argv[1 : 1 + len(k)]) == k), None)
        assert key is not None, f"{script}: no parser known for {argv[:3]}"
        run, args = MAINS[key], argv[1 + len(key) :]

    real = argparse.ArgumentParser.parse_args

    def parse_then_stop(self, args=None, namespace=None):
        raise _Parsed(real(self, args, namespace))

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
    with pytest.raises(_Parsed) as parsed:  # a bad flag raises SystemExit(2) instead
        run(args)
    if run is compact_nav.main:
        compact_nav.config_from_args(parsed.value.namespace).validate()


def test_cache_pack_keeps_the_largest_entries_within_the_budget(tmp_path):
    import tarfile

    from benchmarks.device_calls import cache_pack

    cache = tmp_path / "jaxcache"
    cache.mkdir()
    for name, size in (("big", 6000), ("mid", 3000), ("small", 1500), ("tiny", 100)):
        (cache / f"jit_{name}-cache").write_bytes(b"x" * size)
        (cache / f"jit_{name}-atime").write_bytes(b"t" * 8)
    out = tmp_path / "jaxcache_1.tgz"
    # 8,000 bytes: big (6,000) fits, mid (3,000) would not, small and tiny fill in after it
    names = cache_pack.pack(str(cache), str(out), max_mb=8000 / 2**20)
    assert names == ["jit_big-cache", "jit_big-atime", "jit_small-cache", "jit_small-atime",
                     "jit_tiny-cache", "jit_tiny-atime"]  # fmt: skip
    with tarfile.open(out) as tar:
        assert sorted(tar.getnames()) == sorted(names)
        assert tar.extractfile("jit_big-cache").read() == b"x" * 6000
    assert not list(tmp_path.glob("*.tmp"))
    # no cache folder, or nothing in it: no tarball
    assert cache_pack.pack(str(tmp_path / "none"), str(tmp_path / "none.tgz")) == []
    assert not (tmp_path / "none.tgz").exists()


def test_env_sh_packs_the_cache_at_exit():
    env = (CALLS / "env.sh").read_text()
    assert "trap " in env and "cache_pack.py /tmp/jaxcache" in env
    assert "jaxcache.tgz" in env  # and unpacks a carried one
