"""Tests of WindowLoader: window contents, determinism, coverage, streaming, host sharding."""

from __future__ import annotations

import threading
import weakref

import numpy as np
import pytest

from wmplan.data import format as fmt
from wmplan.data import loader as loader_lib
from wmplan.data.loader import WindowLoader

_A = 2
# Episode lengths in frames (T + 1), three per shard; the last shard is short.
_LENGTHS = [9, 4, 12, 6, 1, 10, 7, 8, 15, 5, 11]
_PER_SHARD = 3


def _encoded_episode(episode_id: int, frames: int) -> dict:
    """Frames encode (episode, index): image[t] = (id, t, 7), pose[t] = (id, t, -1).

    action[t] = (1000 * id + t, 1) so sums over skipped steps are checkable.
    """
    t = np.arange(frames)
    image = np.zeros((frames, 2, 2, 3), np.uint8)
    image[..., 0] = episode_id
    image[..., 1] = t[:, None, None]
    image[..., 2] = 7
    pose = np.stack([np.full(frames, episode_id), t, -np.ones(frames)], 1).astype(np.float32)
    action = np.stack([1000.0 * episode_id + t[:-1], np.ones(frames - 1)], 1)
    return {"obs": {"image": image, "pose": pose}, "action": action, "episode_id": episode_id}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("windows") / "ds"
    md = {
        "task": "test",
        "source": "collect",
        "dt": 0.1,
        "action_low": [-1e6, 0.0],
        "action_high": [1e6, 1.0],
        "action_names": ["code", "one"],
        "obs": {
            "image": {"shape": [2, 2, 3], "dtype": "uint8"},
            "pose": {"shape": [3], "dtype": "float32"},
        },
        "seed": 0,
        "episodes_per_shard": _PER_SHARD,
        "num_episodes": len(_LENGTHS),
    }
    fmt.create_dataset(root, md)
    eps = [_encoded_episode(i, n) for i, n in enumerate(_LENGTHS)]
    for k in range(0, len(eps), _PER_SHARD):
        fmt.write_shard(root, k // _PER_SHARD, fmt.pack_episodes(eps[k : k + _PER_SHARD]))
    return fmt.Dataset(root)


def _all_windows(span, episode_ids=None):
    ids = range(len(_LENGTHS)) if episode_ids is None else episode_ids
    return {(e, s) for e in ids for s in range(_LENGTHS[e] - span + 1)}


def _collect(batches):
    return [
        (int(e), int(s)) for b in batches for e, s in zip(b["episode_id"], b["start"], strict=True)
    ]


def _check_contents(batch, context, horizon, frame_skip):
    length = context + horizon
    ids, starts = batch["episode_id"], batch["start"]
    for b in range(ids.size):
        e, s = int(ids[b]), int(starts[b])
        frames = s + frame_skip * np.arange(length)
        # never past the end of the episode: the last frame exists in episode e
        assert frames[-1] < _LENGTHS[e]
        np.testing.assert_array_equal(batch["image"][b, :, 0, 0, 0], e)  # all from episode e
        np.testing.assert_array_equal(batch["image"][b, :, 1, 1, 1], frames)
        np.testing.assert_array_equal(batch["pose"][b, :, 1], frames)
        # action i sums dataset actions frames[i] ... frames[i] + frame_skip - 1
        want = [
            sum(1000.0 * e + frames[i] + j for j in range(frame_skip)) for i in range(length - 1)
        ]
        np.testing.assert_allclose(batch["action"][b, :, 0], want)
        np.testing.assert_allclose(batch["action"][b, :, 1], frame_skip)


@pytest.mark.parametrize("buffer", [None, 1, 2])
@pytest.mark.parametrize(("context", "horizon", "frame_skip"), [(2, 1, 1), (3, 2, 2), (1, 0, 1)])
def test_windows_stay_in_episodes_and_align(dataset, buffer, context, horizon, frame_skip):
    loader = WindowLoader(
        dataset,
        context=context,
        horizon=horizon,
        batch_size=5,
        seed=0,
        frame_skip=frame_skip,
        shuffle_buffer_shards=buffer,
        drop_remainder=False,
    )
    span = (context + horizon - 1) * frame_skip + 1
    assert loader.num_windows == len(_all_windows(span))
    batches = list(loader.epoch(0))
    assert len(batches) == loader.batches_per_epoch
    for batch in batches:
        _check_contents(batch, context, horizon, frame_skip)
    # every window exactly once per epoch, in both modes
    seen = _collect(batches)
    assert len(seen) == len(set(seen))
    assert set(seen) == _all_windows(span)


def test_batch_shapes_and_dtypes(dataset):
    loader = WindowLoader(dataset, context=3, horizon=2, batch_size=4, seed=1)
    batch = next(iter(loader.epoch(0)))
    assert batch["image"].shape == (4, 5, 2, 2, 3) and batch["image"].dtype == np.uint8
    assert batch["pose"].shape == (4, 5, 3) and batch["pose"].dtype == np.float32
    assert batch["action"].shape == (4, 4, _A) and batch["action"].dtype == np.float32
    assert batch["episode_id"].shape == (4,) and batch["episode_id"].dtype == np.int64
    assert batch["start"].shape == (4,) and batch["start"].dtype == np.int64
    assert sorted(batch) == ["action", "episode_id", "image", "pose", "start"]
    only_pose = WindowLoader(dataset, context=1, horizon=0, batch_size=4, seed=1, keys=("pose",))
    batch = next(iter(only_pose.epoch(0)))
    assert "image" not in batch and batch["action"].shape == (4, 0, _A)


@pytest.mark.parametrize("buffer", [None, 2])
def test_determinism(dataset, buffer):
    def run(seed, epoch, prefetch):
        loader = WindowLoader(
            dataset,
            context=2,
            horizon=1,
            batch_size=4,
            seed=seed,
            shuffle_buffer_shards=buffer,
            prefetch=prefetch,
        )
        return list(loader.epoch(epoch))

    a, b = run(3, 0, 2), run(3, 0, 0)
    assert len(a) == len(b) > 0
    for x, y in zip(a, b, strict=True):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    assert _collect(run(4, 0, 2)) != _collect(a)  # another seed, another order
    assert _collect(run(3, 1, 2)) != _collect(a)  # another epoch, another order


def test_drop_remainder(dataset):
    kwargs = dict(context=2, horizon=1, batch_size=7, seed=0)
    n = WindowLoader(dataset, **kwargs).num_windows
    kept = list(WindowLoader(dataset, **kwargs, drop_remainder=True).epoch(0))
    assert len(kept) == n // 7 and all(b["start"].size == 7 for b in kept)
    assert len(set(_collect(kept))) == 7 * (n // 7)
    streamed = list(WindowLoader(dataset, **kwargs, shuffle_buffer_shards=1).epoch(0))
    assert len(streamed) == n // 7 and all(b["start"].size == 7 for b in streamed)
    assert len(set(_collect(streamed))) == 7 * (n // 7)
    full = list(WindowLoader(dataset, **kwargs, drop_remainder=False).epoch(0))
    assert [b["start"].size for b in full][-1] == n % 7


def test_streaming_keeps_at_most_k_shards(dataset, monkeypatch):
    blocks = weakref.WeakSet()
    peak = [0]
    original = loader_lib._Block.__init__

    def tracked(self, *args, **kwargs):
        original(self, *args, **kwargs)
        blocks.add(self)
        peak[0] = max(peak[0], len(blocks))

    monkeypatch.setattr(loader_lib._Block, "__init__", tracked)
    loads = []
    shard = fmt.Dataset.shard
    monkeypatch.setattr(
        fmt.Dataset, "shard", lambda s, i, k=None: loads.append(i) or shard(s, i, k)
    )
    loader = WindowLoader(
        dataset, context=2, horizon=1, batch_size=3, seed=0, shuffle_buffer_shards=2, prefetch=0
    )
    for _ in loader.epoch(0):
        assert len(blocks) <= 2
    assert peak[0] == 2
    assert sorted(loads) == dataset.shard_indices  # each shard read once per epoch


def test_streaming_shuffles_within_buffer(dataset):
    loader = WindowLoader(
        dataset, context=2, horizon=1, batch_size=8, seed=0, shuffle_buffer_shards=2
    )
    batches = list(loader.epoch(0))
    # with 2 shards resident, batches draw from both rather than one shard after the other
    assert any(len({int(e) // _PER_SHARD for e in b["episode_id"]}) == 2 for b in batches[:3])
    # and windows of one shard come out of order
    first = _collect(batches[:1])
    assert first != sorted(first)


def test_in_memory_loads_once(dataset, monkeypatch):
    loads = []
    shard = fmt.Dataset.shard
    monkeypatch.setattr(
        fmt.Dataset, "shard", lambda s, i, k=None: loads.append(i) or shard(s, i, k)
    )
    loader = WindowLoader(dataset, context=2, horizon=1, batch_size=3, seed=0)
    list(loader.epoch(0))
    list(loader.epoch(1))
    assert sorted(loads) == dataset.shard_indices


@pytest.mark.parametrize("buffer", [None, 1])
def test_host_sharding_partitions_shards(dataset, buffer):
    kwargs = dict(context=2, horizon=1, batch_size=2, seed=0, drop_remainder=False)
    single = WindowLoader(dataset, **kwargs)
    hosts = [
        WindowLoader(dataset, **kwargs, shard_index=i, shard_count=3, shuffle_buffer_shards=buffer)
        for i in range(3)
    ]
    shards = [set(h.shards) for h in hosts]
    assert set.union(*shards) == set(dataset.shard_indices)
    assert sum(len(s) for s in shards) == len(dataset.shard_indices)  # disjoint
    assert sum(h.num_windows for h in hosts) == single.num_windows
    seen = []
    for h in hosts:
        windows = _collect(h.epoch(0))
        shard_of = {e // _PER_SHARD for e, _ in windows}  # shard k holds episodes 3k..3k+2
        assert shard_of <= set(h.shards)
        seen += windows
    assert sorted(seen) == sorted(_all_windows(3))


def test_endless_iteration_chains_epochs(dataset):
    loader = WindowLoader(dataset, context=2, horizon=1, batch_size=8, seed=5)
    n = loader.batches_per_epoch
    it = iter(loader)
    got = [next(it) for _ in range(n + 2)]
    want = list(loader.epoch(0)) + list(loader.epoch(1))[:2]
    for x, y in zip(got, want, strict=True):
        np.testing.assert_array_equal(x["start"], y["start"])
        np.testing.assert_array_equal(x["episode_id"], y["episode_id"])


def test_early_stop_ends_prefetch_thread(dataset):
    before = threading.active_count()
    loader = WindowLoader(dataset, context=2, horizon=1, batch_size=2, seed=0, prefetch=1)
    batches = loader.epoch(0)
    next(batches)
    assert threading.active_count() == before + 1
    batches.close()
    assert threading.active_count() == before


def test_producer_errors_reach_consumer(tmp_path, dataset):
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(dataset.path, root)
    ds = fmt.Dataset(root)
    file = root / "shards" / "shard-00002.npz"
    raw = bytearray(file.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    file.write_bytes(bytes(raw))
    loader = WindowLoader(ds, context=2, horizon=1, batch_size=2, seed=0, shuffle_buffer_shards=1)
    with pytest.raises(ValueError, match="shard-00002.npz"):
        list(loader.epoch(0))


def test_accepts_path(dataset):
    loader = WindowLoader(str(dataset.path), context=2, horizon=1, batch_size=2, seed=0)
    assert loader.num_windows == len(_all_windows(3))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"context": 0}, "context"),
        ({"horizon": -1}, "horizon"),
        ({"batch_size": 0}, "batch_size"),
        ({"batch_size": 10_000}, "batch_size=10000"),
        ({"keys": ("image", "depth")}, "keys: 'depth'"),
        ({"keys": "image"}, "keys"),
        ({"frame_skip": 0}, "frame_skip"),
        ({"seed": -1}, "seed"),
        ({"shard_index": 2, "shard_count": 2}, "shard_index"),
        ({"shard_count": 5}, "shard_count=5"),
        ({"shuffle_buffer_shards": 0}, "shuffle_buffer_shards"),
        ({"prefetch": -1}, "prefetch"),
        ({"context": 14, "horizon": 2}, "no window fits"),
        ({"context": 8, "frame_skip": 3}, "no window fits"),
    ],
)
def test_bad_args(dataset, kwargs, match):
    args = dict(context=2, horizon=1, batch_size=2, seed=0) | kwargs
    with pytest.raises(ValueError, match=match):
        WindowLoader(dataset, **args)


def test_bad_epoch(dataset):
    loader = WindowLoader(dataset, context=2, horizon=1, batch_size=2, seed=0)
    with pytest.raises(ValueError, match="epoch"):
        loader.epoch(-1)


def test_window_starts():
    # episodes of 4, 1 and 3 frames, span 2: starts 0, 1, 2 | none | 5, 6
    frame, episode = loader_lib.window_starts(np.array([0, 4, 5, 8]), 2)
    np.testing.assert_array_equal(frame, [0, 1, 2, 5, 6])
    np.testing.assert_array_equal(episode, [0, 0, 0, 2, 2])
