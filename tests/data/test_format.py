"""Tests of the on-disk dataset format: pack/write/read round trips, validation, atomicity."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from wmplan.data import format as fmt

_H, _W, _A = 4, 5, 2


def _metadata(**overrides):
    md = {
        "task": "nav",
        "source": "collect",
        "config": {"arena": 3.0, "walls": [1, 2]},
        "dt": 0.1,
        "action_low": [-1.0, -1.0],
        "action_high": [1.0, 1.0],
        "action_names": ["v", "w"],
        "obs": {
            "image": {"shape": [_H, _W, 3], "dtype": "uint8"},
            "pose": {"shape": [3], "dtype": "float32"},
        },
        "seed": 7,
        "episodes_per_shard": 3,
        "num_episodes": 6,
        "extra": {"steps": 5},
        "notes": {"host": "first run"},
    }
    md.update(overrides)
    return md


def _episodes(rng, steps, first_id=0, layout=False):
    eps = []
    for i, t in enumerate(steps):
        ep = {
            "obs": {
                "image": rng.integers(0, 256, (t + 1, _H, _W, 3), dtype=np.uint8),
                "pose": rng.normal(size=(t + 1, 3)).astype(np.float32),
            },
            "action": rng.normal(size=(t, _A)).astype(np.float32),
            "episode_id": first_id + i,
        }
        if layout:
            ep["layout_id"] = 100 + first_id + i
        eps.append(ep)
    return eps


@pytest.fixture
def root(tmp_path):
    path = tmp_path / "ds"
    fmt.create_dataset(path, _metadata())
    return path


def _assert_episode_equal(got, want):
    assert sorted(got["obs"]) == sorted(want["obs"])
    for k in want["obs"]:
        np.testing.assert_array_equal(got["obs"][k], want["obs"][k])
        assert got["obs"][k].dtype == want["obs"][k].dtype
    np.testing.assert_array_equal(got["action"], want["action"])
    assert got["episode_id"] == want["episode_id"]
    assert got.get("layout_id") == want.get("layout_id")


def test_pack_episodes_layout():
    rng = np.random.default_rng(0)
    eps = _episodes(rng, [2, 0, 3], layout=True)
    arrays = fmt.pack_episodes(eps)
    # frames per episode are T + 1 = 3, 1, 4 -> offsets 0, 3, 4, 8
    np.testing.assert_array_equal(arrays["episode_start"], [0, 3, 4, 8])
    assert arrays["episode_start"].dtype == np.int64
    assert arrays["obs/image"].shape == (8, _H, _W, 3) and arrays["obs/image"].dtype == np.uint8
    assert arrays["obs/pose"].shape == (8, 3) and arrays["obs/pose"].dtype == np.float32
    assert arrays["action"].shape == (8, _A) and arrays["action"].dtype == np.float32
    np.testing.assert_array_equal(arrays["episode_id"], [0, 1, 2])
    np.testing.assert_array_equal(arrays["layout_id"], [100, 101, 102])
    # the last frame of each episode (2, 3, 7) holds a zero action
    np.testing.assert_array_equal(arrays["action"][[2, 3, 7]], 0)
    np.testing.assert_array_equal(arrays["action"][0:2], eps[0]["action"])
    np.testing.assert_array_equal(arrays["action"][4:7], eps[2]["action"])
    np.testing.assert_array_equal(arrays["obs/image"][4:8], eps[2]["obs"]["image"])


def test_round_trip(root):
    rng = np.random.default_rng(1)
    eps = _episodes(rng, [4, 1, 6], layout=True) + _episodes(rng, [0, 2], 3, layout=True)
    assert fmt.write_shard(root, 0, fmt.pack_episodes(eps[:3])).name == "shard-00000.npz"
    fmt.write_shard(root, 1, fmt.pack_episodes(eps[3:]))
    ds = fmt.Dataset(root)
    assert ds.shard_indices == [0, 1]
    assert ds.num_episodes == 5
    assert ds.num_frames == 5 + 2 + 7 + 1 + 3
    np.testing.assert_array_equal(ds.episode_lengths(), [5, 2, 7, 1, 3])
    for i, want in enumerate(eps):
        _assert_episode_equal(ds.episode(i), want)
    _assert_episode_equal(ds.episode(-1), eps[-1])
    for got, want in zip(ds.iter_episodes(), eps, strict=True):
        _assert_episode_equal(got, want)
    with pytest.raises(IndexError):
        ds.episode(5)
    ds.validate()
    assert ds.metadata["config"] == {"arena": 3.0, "walls": [1, 2]}
    # an obs subset reads only those arrays
    assert "obs/image" not in ds.shard(1, ["pose"]) and "obs/pose" in ds.shard(1, ["pose"])


def test_npz_keys_and_metadata_on_disk(root):
    fmt.write_shard(root, 0, fmt.pack_episodes(_episodes(np.random.default_rng(2), [3])))
    with np.load(root / "shards" / "shard-00000.npz") as f:
        assert sorted(f.files) == ["action", "episode_id", "episode_start", "obs/image", "obs/pose"]
    md = json.loads((root / "metadata.json").read_text())
    assert md["format_version"] == fmt.FORMAT_VERSION == 1
    assert md["obs"]["image"] == {"shape": [_H, _W, 3], "dtype": "uint8"}
    assert "created" in md


def test_episodes_from_batch(root):
    rng = np.random.default_rng(3)
    obs = {
        "image": rng.integers(0, 256, (3, 5, _H, _W, 3), dtype=np.uint8),
        "pose": rng.normal(size=(3, 5, 3)).astype(np.float32),
    }
    action = rng.normal(size=(3, 4, _A)).astype(np.float32)
    eps = fmt.episodes_from_batch(obs, action, np.array([7, 8, 9]), layout_ids=np.array([1, 1, 2]))
    assert [e["episode_id"] for e in eps] == [7, 8, 9]
    assert [e["layout_id"] for e in eps] == [1, 1, 2]
    fmt.write_shard(root, 0, fmt.pack_episodes(eps))
    ds = fmt.Dataset(root)
    for e in range(3):
        got = ds.episode(e)
        np.testing.assert_array_equal(got["obs"]["image"], obs["image"][e])
        np.testing.assert_array_equal(got["action"], action[e])
    with pytest.raises(ValueError, match=r"obs\['pose'\]"):
        fmt.episodes_from_batch({"pose": obs["pose"][:, :4]}, action, np.arange(3))
    with pytest.raises(ValueError, match="episode_ids"):
        fmt.episodes_from_batch(obs, action, np.arange(2))


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda eps: eps[1]["obs"].pop("pose"), "obs keys"),
        (lambda eps: eps[1].update(action=np.zeros((2, 3))), r"\[T, 2\]"),
        (lambda eps: eps[1]["obs"].update(pose=np.zeros((2, 3), np.float32)), "T \\+ 1"),
        (lambda eps: eps[0].pop("episode_id"), "episode_id"),
        (lambda eps: eps[1].update(layout_id=4), "layout_id"),
        (lambda eps: eps[1]["obs"].update(image=eps[1]["obs"]["image"].astype(np.int32)), "dtype"),
    ],
)
def test_pack_episodes_errors(change, match):
    eps = _episodes(np.random.default_rng(4), [3, 2])
    change(eps)
    with pytest.raises(ValueError, match=match):
        fmt.pack_episodes(eps)


def test_pack_episodes_empty():
    with pytest.raises(ValueError, match="empty_shard"):
        fmt.pack_episodes([])


def _nan_pose(a):
    a["obs/pose"] = a["obs/pose"].copy()
    a["obs/pose"][1, 0] = np.nan


def _nan_action(a):
    a["action"] = a["action"].copy()
    a["action"][0, 1] = np.inf


def _last_action(a):
    a["action"] = a["action"].copy()
    a["action"][3] = 1.0  # frame 3 is the last of episode 0


@pytest.mark.parametrize(
    ("corrupt", "match"),
    [
        (
            lambda a: a.update({"obs/image": a["obs/image"].astype(np.float32)}),
            "'obs/image'.*uint8",
        ),
        (
            lambda a: a.update({"obs/image": a["obs/image"][:, :, :4]}),
            r"'obs/image'.*\(7, 4, 5, 3\)",
        ),
        (lambda a: a.pop("obs/pose"), "missing key 'obs/pose'"),
        (lambda a: a.update({"obs/depth": a["obs/pose"]}), "unexpected key 'obs/depth'"),
        (lambda a: a.update(action=a["action"][:, :1]), r"'action'.*\(7, 2\)"),
        (lambda a: a.update(action=a["action"].astype(np.float64)), "'action'.*float32"),
        (lambda a: a.update(episode_start=np.array([0, 4, 6])), r"\(6, 2\).*F from episode_start"),
        (lambda a: a.update(episode_start=np.array([1, 4, 7])), "episode_start"),
        (lambda a: a.update(episode_id=np.array([5, 5])), "unique"),
        (lambda a: a.update(episode_id=np.array([5])), "'episode_id'"),
        (_nan_pose, "'obs/pose' has non-finite"),
        (_nan_action, "'action' has non-finite"),
        (_last_action, "last frame"),
    ],
)
def test_write_shard_validates(root, corrupt, match):
    arrays = fmt.pack_episodes(_episodes(np.random.default_rng(5), [3, 2]))
    corrupt(arrays)
    with pytest.raises(ValueError, match=match):
        fmt.write_shard(root, 0, arrays)
    assert fmt.complete_shards(root) == []


def test_write_shard_too_many_episodes(root):
    arrays = fmt.pack_episodes(_episodes(np.random.default_rng(6), [1, 1, 1, 1]))
    with pytest.raises(ValueError, match="episodes_per_shard=3"):
        fmt.write_shard(root, 0, arrays)


def test_empty_shard(root):
    fmt.write_shard(root, 0, fmt.pack_episodes(_episodes(np.random.default_rng(7), [2])))
    fmt.write_shard(root, 1, fmt.empty_shard(fmt.read_metadata(root)))
    ds = fmt.Dataset(root)
    assert ds.shard_indices == [0, 1]
    assert ds.num_episodes == 1 and ds.num_frames == 3
    assert ds.shard(1)["obs/image"].shape == (0, _H, _W, 3)
    ds.validate()


def test_create_dataset_resume_agrees(tmp_path):
    first = fmt.create_dataset(tmp_path / "ds", _metadata())
    # config given as tuples / numpy values normalises to the same JSON; notes are volatile
    again = fmt.create_dataset(
        tmp_path / "ds",
        _metadata(config={"arena": np.float32(3.0), "walls": (1, 2)}, notes={"host": "rerun"}),
    )
    assert again == first
    assert again["notes"] == {"host": "first run"}


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"dt": 0.2}, "'dt'"),
        ({"num_episodes": 7}, "'num_episodes'"),
        ({"seed": 8}, "'seed'"),
        ({"config": {"arena": 4.0, "walls": [1, 2]}}, "'config.arena'"),
        ({"config": {"arena": 3.0}}, "'config.walls'"),
        ({"obs": {"image": {"shape": [_H, _W, 3], "dtype": "uint8"}}}, "'obs.pose'"),
        ({"source": "import:nwm"}, "'source'"),
        ({"extra": {"steps": 6}}, "'extra.steps'"),
    ],
)
def test_create_dataset_resume_disagrees(tmp_path, overrides, field):
    fmt.create_dataset(tmp_path / "ds", _metadata())
    with pytest.raises(ValueError, match=field):
        fmt.create_dataset(tmp_path / "ds", _metadata(**overrides))


def test_create_dataset_dataclass_config_and_specs(tmp_path):
    import jax

    @dataclasses.dataclass(frozen=True)
    class Config:
        size: tuple[int, int] = (2, 3)
        scale: float = 0.5

    md = _metadata(
        config=Config(),
        obs={"image": jax.ShapeDtypeStruct((_H, _W, 3), np.uint8)},
    )
    on_disk = fmt.create_dataset(tmp_path / "ds", md)
    assert on_disk["config"] == {"size": [2, 3], "scale": 0.5}
    assert on_disk["obs"] == {"image": {"shape": [_H, _W, 3], "dtype": "uint8"}}


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"task": None}, "task"),
        ({"source": "scraped"}, "source"),
        ({"format_version": 2}, "format_version"),
        ({"bogus": 1}, "unknown metadata field 'bogus'"),
        ({"action_names": ["v"]}, "action_names"),
        ({"action_high": [1.0, -2.0]}, "action_high"),
        ({"obs": {"a/b": {"shape": [1], "dtype": "uint8"}}}, "no '/'"),
        ({"obs": {"x": {"shape": [1], "dtype": "object"}}}, "dtype"),
        ({"episodes_per_shard": 0}, "episodes_per_shard"),
        ({"notes": []}, "notes"),
        ({"dt": float("nan")}, "dt|JSON|Out of range"),
    ],
)
def test_metadata_errors(tmp_path, overrides, match):
    with pytest.raises(ValueError, match=match):
        fmt.create_dataset(tmp_path / "ds", _metadata(**overrides))
    assert not (tmp_path / "ds" / "metadata.json").exists()


def test_metadata_missing_field(tmp_path):
    md = _metadata()
    del md["action_low"]
    with pytest.raises(ValueError, match="'action_low'"):
        fmt.create_dataset(tmp_path / "ds", md)


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_leftover_temp_files_ignored_and_cleaned(root):
    fmt.write_shard(root, 0, fmt.pack_episodes(_episodes(np.random.default_rng(8), [2])))
    shards = root / "shards"
    host = fmt._hostname()
    crashed = shards / f"shard-00001.npz.{host}.{_dead_pid()}.0123abcd.tmp"
    old = shards / "shard-00002.npz.tmp"
    fresh = shards / "shard-00003.npz.tmp"
    live = shards / f"shard-00004.npz.{host}.{os.getpid()}.0123abcd.tmp"
    meta_crashed = root / f"metadata.json.{host}.{_dead_pid()}.00ff.tmp"
    for f in (crashed, old, fresh, live, meta_crashed):
        f.write_bytes(b"partial zip")
    hours_ago = time.time() - 2 * fmt.STALE_TEMP_SECONDS
    os.utime(old, (hours_ago, hours_ago))

    ds = fmt.Dataset(root)  # readers ignore temp files and delete nothing
    assert ds.shard_indices == [0]
    assert crashed.exists() and old.exists()

    assert fmt.complete_shards(root) == [0]
    assert not crashed.exists()  # its writer is dead
    assert not old.exists()  # older than STALE_TEMP_SECONDS
    assert not meta_crashed.exists()
    assert fresh.exists()  # may belong to a live writer elsewhere
    assert live.exists()  # belongs to this (live) process


def test_failed_replace_leaves_no_shard(root, monkeypatch):
    arrays = fmt.pack_episodes(_episodes(np.random.default_rng(9), [2]))
    fmt.write_shard(root, 0, arrays)
    before = (root / "shards" / "shard-00000.npz").read_bytes()

    def crash(src, dst):
        raise OSError("simulated crash before rename")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="simulated"):
        fmt.write_shard(root, 1, arrays)
    with pytest.raises(OSError, match="simulated"):
        fmt.write_shard(root, 0, fmt.pack_episodes(_episodes(np.random.default_rng(10), [3])))
    monkeypatch.undo()
    assert sorted(p.name for p in (root / "shards").iterdir()) == ["shard-00000.npz"]
    assert (root / "shards" / "shard-00000.npz").read_bytes() == before
    assert fmt.complete_shards(root) == [0]


def test_truncated_shard_names_file(root):
    rng = np.random.default_rng(11)
    fmt.write_shard(root, 0, fmt.pack_episodes(_episodes(rng, [5])))
    fmt.write_shard(root, 1, fmt.pack_episodes(_episodes(rng, [5], 1)))
    file = root / "shards" / "shard-00001.npz"
    file.write_bytes(file.read_bytes()[: file.stat().st_size // 2])
    with pytest.raises(ValueError, match="shard-00001.npz"):
        fmt.Dataset(root)


def test_corrupt_shard_bytes_names_file(root):
    fmt.write_shard(root, 0, fmt.pack_episodes(_episodes(np.random.default_rng(12), [30])))
    file = root / "shards" / "shard-00000.npz"
    raw = bytearray(file.read_bytes())
    raw[len(raw) // 3] ^= 0xFF  # inside obs/image's data: the zip CRC no longer matches
    file.write_bytes(bytes(raw))
    ds = fmt.Dataset(root)  # the index (episode_start) is intact
    with pytest.raises(ValueError, match="shard-00000.npz"):
        ds.shard(0)
    with pytest.raises(ValueError, match="shard-00000.npz"):
        ds.validate()


def test_dataset_open_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        fmt.Dataset(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="metadata.json"):
        fmt.Dataset(tmp_path / "empty")
    fmt.create_dataset(tmp_path / "ds", _metadata())
    meta = tmp_path / "ds" / "metadata.json"
    good = meta.read_text()
    meta.write_text(good[: len(good) // 2])
    with pytest.raises(ValueError, match="corrupt dataset metadata"):
        fmt.Dataset(tmp_path / "ds")
    meta.write_text(json.dumps({**json.loads(good), "format_version": 2}))
    with pytest.raises(ValueError, match="format_version 2"):
        fmt.Dataset(tmp_path / "ds")
    meta.write_text(json.dumps({**json.loads(good), "dt": -1.0}))
    with pytest.raises(ValueError, match="dt"):
        fmt.Dataset(tmp_path / "ds")


def test_validate_duplicate_ids_across_shards(root):
    rng = np.random.default_rng(13)
    fmt.write_shard(root, 0, fmt.pack_episodes(_episodes(rng, [2, 2])))
    fmt.write_shard(root, 1, fmt.pack_episodes(_episodes(rng, [2], first_id=1)))
    with pytest.raises(ValueError, match="episode_id 1 repeats"):
        fmt.Dataset(root).validate()


def test_shard_unknown_index_and_key(root):
    fmt.write_shard(root, 2, fmt.pack_episodes(_episodes(np.random.default_rng(14), [2])))
    ds = fmt.Dataset(root)
    assert ds.shard_indices == [2]
    with pytest.raises(ValueError, match="shard 0"):
        ds.shard(0)
    with pytest.raises(ValueError, match="'depth'"):
        ds.shard(2, ["depth"])
    assert fmt.shard_path(root, 2) == root / "shards" / "shard-00002.npz"
