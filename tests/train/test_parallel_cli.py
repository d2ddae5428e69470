"""The sharding and distributed flags of `wmplan train tokenizer|world-model|idm` and `wmplan
collect` parse and reach `fit` (`mesh=`, `fsdp=`) or `collect` (`mesh=`); without them nothing
changes. `fit` is replaced by a stub that records its arguments and stops the run, so nothing
is compiled; the world-model and IDM trainers run on the session's tiny world up to `fit`.
Also the pieces of multi-process support that need one process only: the metrics log of a
non-primary process and `initialize_distributed`'s auto-detection path.
"""

import numpy as np
import pytest

from tests.data.test_tokens import tiny_world
from wmplan import cli
from wmplan.train import MetricsLog, read_metrics
from wmplan.train import sharding as sh


class _Reached(Exception):
    """Raised by the stub `fit` with the keyword arguments it was called with."""


def _stub_fit(**kwargs):
    raise _Reached(kwargs)


def _fit_kwargs(argv):
    with pytest.raises(_Reached) as e:
        cli.main(argv)
    return e.value.args[0]


@pytest.fixture
def frames(monkeypatch):
    import wmplan.train.tokenizer as tok_train

    images = np.random.default_rng(0).integers(0, 256, (6, 16, 16, 3), dtype=np.uint8)
    monkeypatch.setattr(tok_train, "load_frames", lambda data: images)
    monkeypatch.setattr(tok_train, "fit", _stub_fit)
    return images


_TOKENIZER = ["train", "tokenizer", "--kind", "target", "--preset", "tiny", "--data", "unused"]
_TOKENIZER += ["--set", "image_size=16", "--batch-size", "4", "--no-progress"]


@pytest.mark.parametrize(
    "flags, devices, fsdp",
    [
        ([], None, False),  # default: one device, exactly as before
        (["--data-parallel"], 1, False),
        (["--fsdp"], 1, True),
        (["--devices", "1"], 1, False),
        (["--devices", "1", "--fsdp", "--num-processes", "1", "--process-id", "0"], 1, True),
    ],
)
def test_tokenizer_flags_reach_fit(frames, tmp_path, flags, devices, fsdp):
    kw = _fit_kwargs([*_TOKENIZER, "--out", str(tmp_path / "run"), *flags])
    mesh = kw["mesh"]
    assert (None if mesh is None else mesh.size) == devices and kw["fsdp"] is fsdp
    if mesh is not None:
        assert mesh.axis_names == ("data",)
    # the global batch of 4, all of it this (only) process's
    assert kw["batches"](0)["image"].shape == (4, 16, 16, 3)
    assert "mesh" not in str(kw["config"])  # not part of the saved config: resumes anywhere


def test_bad_parallel_flags_exit_2(frames, tmp_path, capsys):
    out = ["--out", str(tmp_path / "run")]
    assert cli.main([*_TOKENIZER, *out, "--devices", "0"]) == 2
    assert "--devices" in capsys.readouterr().err
    assert cli.main([*_TOKENIZER, *out, "--local-device-ids", "a,b", "--data-parallel"]) == 2
    assert "--local-device-ids" in capsys.readouterr().err
    assert cli.main([*_TOKENIZER, *out, "--num-processes", "2", "--process-id", "0"]) == 2
    assert "coordinator" in capsys.readouterr().err


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tiny_world(tmp_path_factory)


@pytest.mark.parametrize("what", ["world-model", "idm"])
def test_world_model_and_idm_flags_reach_fit(tiny, tmp_path, monkeypatch, what):
    import wmplan.train.idm as idm_train
    import wmplan.train.world_model as wm_train

    monkeypatch.setattr(wm_train if what == "world-model" else idm_train, "fit", _stub_fit)
    argv = ["train", what, "--tokenizer", tiny.tokenizer, "--data", tiny.data, "--preset", "tiny"]
    argv += ["--batch-size", "2", "--no-progress", "--out", str(tmp_path / what)]
    argv += ["--kind", "nav"] if what == "world-model" else []
    plain = _fit_kwargs(argv)
    assert plain["mesh"] is None and plain["fsdp"] is False
    kw = _fit_kwargs([*argv, "--fsdp"])
    assert kw["mesh"].size == 1 and kw["fsdp"] is True
    batch = kw["batches"](0)
    assert all(len(v) == 2 for v in batch.values())  # the global batch (one process)


def test_train_idm_help(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["train", "idm", "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for flag in ("--data-parallel", "--fsdp", "--distributed", "--coordinator", "--num-processes"):
        assert flag in text


def test_collect_flags_reach_collect(monkeypatch, tmp_path, capsys):
    import wmplan.data.collect as collect_lib

    seen = {}

    def fake_collect(task, **kwargs):
        seen.update(kwargs)
        raise _Reached(kwargs)

    monkeypatch.setattr(collect_lib, "collect", fake_collect)
    argv = ["collect", "--task", "nav", "--episodes", "4", "--steps", "2", "--out", str(tmp_path)]
    with pytest.raises(_Reached):
        cli.main(argv)
    assert seen["mesh"] is None
    with pytest.raises(_Reached):
        cli.main([*argv, "--data-parallel"])
    assert seen["mesh"].size == 1
    with pytest.raises(SystemExit):  # no FSDP for collection
        cli.main([*argv, "--fsdp"])
    capsys.readouterr()


def test_metrics_log_of_a_non_primary_process(tmp_path):
    path = tmp_path / "metrics.jsonl"
    with_file = MetricsLog(path, resume_step=0)
    for step in (1, 2, 3):
        with_file.write({"step": step, "loss": float(step)})
    with_file.close()
    text = path.read_text()
    reader = MetricsLog(path, resume_step=2, write=False)  # resumes from step 2
    assert [r["step"] for r in reader.records] == [1, 2]
    reader.write({"step": 3, "loss": 0.5})
    reader.close()
    assert [r["step"] for r in reader.records] == [1, 2, 3]
    assert path.read_text() == text  # never touched
    assert [r["loss"] for r in read_metrics(path)] == [1.0, 2.0, 3.0]
    assert not list(tmp_path.glob(".*tmp*"))
    MetricsLog(tmp_path / "missing.jsonl", resume_step=0, write=False).close()
    assert not (tmp_path / "missing.jsonl").exists()


def test_initialize_distributed_auto_detect(monkeypatch):
    for name in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        monkeypatch.delenv(name, raising=False)
    calls = []

    def fake_initialize(**kwargs):
        calls.append(kwargs)
        raise ValueError("coordinator_address should be defined.")  # no cluster found

    monkeypatch.setattr(sh.jax.distributed, "initialize", fake_initialize)
    assert sh.initialize_distributed() == (0, 1) and not calls  # nothing asked: no-op
    with pytest.raises(ValueError, match="distributed: JAX could not start"):
        sh.initialize_distributed(auto_detect=True, local_device_ids=[0, 1])
    assert calls == [
        {
            "coordinator_address": None,
            "num_processes": None,
            "process_id": None,
            "local_device_ids": [0, 1],
        }
    ]
    assert sh.initialize_distributed(num_processes=1, auto_detect=True) == (0, 1)
    assert len(calls) == 1  # one process: never initialised
    assert sh.is_primary()
    sh.barrier("single process: a no-op")
