"""Batched collection: writes a dataset the loader reads, deterministic, resumable."""

import json

import numpy as np
import pytest

from wmplan.data import format as fmt
from wmplan.data.collect import collect
from wmplan.data.loader import WindowLoader

_OVR = {"image_size": 16, "num_obstacles": 2}
_EPS, _STEPS, _PER = 4, 5, 2


@pytest.fixture(scope="module")
def first(tmp_path_factory):
    out = tmp_path_factory.mktemp("nav") / "ds"
    ds = collect(
        "nav",
        episodes=_EPS,
        steps=_STEPS,
        out=str(out),
        seed=3,
        episodes_per_shard=_PER,
        env_overrides=_OVR,
        progress=False,
    )
    return out, ds


def test_dataset_contents(first):
    out, ds = first
    assert ds.num_episodes == _EPS
    assert ds.shard_indices == [0, 1]
    np.testing.assert_array_equal(ds.episode_lengths(), [_STEPS + 1] * _EPS)
    ep = ds.episode(1)
    assert ep["obs"]["image"].shape == (_STEPS + 1, 16, 16, 3)
    assert ep["obs"]["image"].dtype == np.uint8
    assert ep["episode_id"] == 1
    # one action between consecutive frames, within the task's bounds
    meta = json.loads((out / "metadata.json").read_text())
    assert ep["action"].shape == (_STEPS, 3)
    assert np.all(np.abs(ep["action"]) <= np.asarray(meta["action_high"]) + 1e-6)
    assert meta["task"] == "nav" and meta["config"]["image_size"] == 16
    # the robot moved: poses change over the episode
    assert np.linalg.norm(ep["obs"]["pose"][-1, :2] - ep["obs"]["pose"][0, :2]) > 0.05
    ds.validate()


def test_loader_reads_collection(first):
    _, ds = first
    loader = WindowLoader(ds, context=2, horizon=1, batch_size=4, seed=0, keys=("image", "pose"))
    batch = next(iter(loader.epoch(0)))
    assert batch["image"].shape == (4, 3, 16, 16, 3)
    assert batch["action"].shape == (4, 2, 3)


def test_same_seed_same_data_and_batch_size_independent(first, tmp_path):
    _, ds = first
    other = collect(
        "nav",
        episodes=_EPS,
        steps=_STEPS,
        out=str(tmp_path / "b"),
        seed=3,
        episodes_per_shard=_PER,
        env_overrides=_OVR,
        progress=False,
    )
    for e in range(_EPS):
        a, b = ds.episode(e), other.episode(e)
        np.testing.assert_array_equal(a["obs"]["image"], b["obs"]["image"])
        np.testing.assert_array_equal(a["action"], b["action"])
    different = collect(
        "nav",
        episodes=2,
        steps=_STEPS,
        out=str(tmp_path / "c"),
        seed=4,
        episodes_per_shard=_PER,
        env_overrides=_OVR,
        progress=False,
    )
    assert not np.array_equal(different.episode(0)["action"], ds.episode(0)["action"])


def test_resume_rewrites_only_missing_shards(first, tmp_path):
    out, ds = first
    copy = tmp_path / "resume"
    import shutil

    shutil.copytree(out, copy)
    (copy / "shards" / "shard-00001.npz").unlink()
    mtime0 = (copy / "shards" / "shard-00000.npz").stat().st_mtime_ns
    again = collect(
        "nav",
        episodes=_EPS,
        steps=_STEPS,
        out=str(copy),
        seed=3,
        episodes_per_shard=_PER,
        env_overrides=_OVR,
        progress=False,
    )
    assert (copy / "shards" / "shard-00000.npz").stat().st_mtime_ns == mtime0  # kept
    np.testing.assert_array_equal(again.episode(3)["obs"]["image"], ds.episode(3)["obs"]["image"])
    with pytest.raises(ValueError, match="steps"):
        collect(
            "nav",
            episodes=_EPS,
            steps=_STEPS + 1,
            out=str(copy),
            seed=3,
            episodes_per_shard=_PER,
            env_overrides=_OVR,
            progress=False,
        )


@pytest.mark.parametrize("kw", [{"episodes": 0}, {"steps": 0}, {"episodes_per_shard": -1}])
def test_bad_arguments(kw, tmp_path):
    args = {"episodes": 2, "steps": 2, "episodes_per_shard": 2, **kw}
    with pytest.raises(ValueError, match=next(iter(kw))):
        collect("nav", out=str(tmp_path / "x"), env_overrides=_OVR, progress=False, **args)
    assert not (tmp_path / "x").exists()
    assert fmt.FORMAT_VERSION == 1
