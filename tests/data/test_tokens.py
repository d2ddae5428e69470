"""Token datasets: `encode_dataset` equals `tok.encode` frame by frame, copies everything else,
and its cache is reused, keyed and resumed shard by shard.

This module also builds the tiny world that the world-model training, eval and CLI tests
import (`tiny_world`): a synthetic nav-like dataset, a held-out one and a tiny target tokenizer
trained for a few steps, made once per session under pytest's base temp folder (compiling the
tokenizer's train step is most of its ~10 s, so no module trains its own).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import shutil

import jax
import numpy as np
import pytest

from wmplan.data import format as fmt
from wmplan.data import tokens as tokens_lib
from wmplan.data.tokens import TOKENS_KEY, cache_key, encode_dataset
from wmplan.tokenizers import registry as tok_registry
from wmplan.train.tokenizer import TokenizerRun, load_tokenizer, train_tokenizer

# The tiny target tokenizer at 16 x 16 (the preset's 32 halves to one downsampling level, which
# cuts its compile by a third) still emits an 8 x 8 grid: 64 tokens of vocabulary 1000.
SIZE = 16
TOKENIZER_OVERRIDES = (("image_size", SIZE),)
ACTION_DIM = 3  # like nav: (forward, lateral, yaw)
EPISODES, FRAMES, PER_SHARD = 4, 8, 2  # training data: 2 shards of 2 episodes of 8 frames
HELDOUT_EPISODES = 2


def write_frames(path, *, episodes: int, frames: int, per_shard: int, seed: int, size=SIZE):
    """A coloured square moving over a two-tone background; obs image u8 + pose f32 [3]."""
    rng = np.random.default_rng(seed)
    meta = {
        "task": "synthetic",
        "source": "collect",
        "dt": 0.25,
        "action_low": [-1.0] * ACTION_DIM,
        "action_high": [1.0] * ACTION_DIM,
        "action_names": ["vx", "vy", "wz"],
        "obs": {
            "image": {"shape": [size, size, 3], "dtype": "uint8"},
            "pose": {"shape": [3], "dtype": "float32"},
        },
        "seed": seed,
        "episodes_per_shard": per_shard,
        "num_episodes": episodes,
    }
    fmt.create_dataset(path, meta)
    eps = []
    s = size // 4
    for e in range(episodes):
        img = np.zeros((frames, size, size, 3), np.uint8)
        img[:, :, : size // 2] = rng.integers(40, 200, 3)
        img[:, :, size // 2 :] = rng.integers(40, 200, 3)
        colour = rng.integers(0, 255, 3)
        pose = np.zeros((frames, 3), np.float32)
        for t in range(frames):
            x = (t * 2 + e) % (size - s)
            img[t, x : x + s, x : x + s] = colour
            pose[t] = (x, x, 0.1 * t)
        eps.append(
            {
                "obs": {"image": img, "pose": pose},
                "action": rng.uniform(-1, 1, (frames - 1, ACTION_DIM)).astype(np.float32),
                "episode_id": 10 + e,  # not 0..E-1, so a copy that renumbers shows
                "layout_id": 100 + e,
            }
        )
    for i in range(0, episodes, per_shard):
        fmt.write_shard(path, i // per_shard, fmt.pack_episodes(eps[i : i + per_shard]))
    return fmt.Dataset(path)


@dataclasses.dataclass(frozen=True)
class TinyWorld:
    data: str  # EPISODES x FRAMES, 2 shards
    heldout: str  # HELDOUT_EPISODES x FRAMES, 1 shard, other seed
    tokenizer: str  # target/tiny run at SIZE x SIZE, trained a few steps


def tiny_world(tmp_path_factory) -> TinyWorld:
    """The session's tiny world, built on first use (by whichever module asks first)."""
    root = tmp_path_factory.getbasetemp() / "tiny_world"
    world = TinyWorld(str(root / "ds"), str(root / "heldout"), str(root / "tokenizer"))
    if not (root / "done").exists():
        write_frames(world.data, episodes=EPISODES, frames=FRAMES, per_shard=PER_SHARD, seed=0)
        write_frames(world.heldout, episodes=HELDOUT_EPISODES, frames=FRAMES, per_shard=2, seed=1)
        run = TokenizerRun(
            kind="target",
            preset="tiny",
            overrides=TOKENIZER_OVERRIDES,
            steps=5,
            batch_size=8,
            lr=3e-3,
            warmup_steps=1,
            log_every=5,
            ckpt_every=5,
        )
        train_tokenizer(world.data, world.tokenizer, run, progress=False)
        (root / "done").touch()
    return world


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tiny_world(tmp_path_factory)


@pytest.fixture(scope="module")
def loaded(tiny):
    return load_tokenizer(tiny.tokenizer)


@pytest.fixture(scope="module")
def cached(tiny, loaded):
    """The token dataset in the default cache folder."""
    return encode_dataset(tiny.data, tiny.tokenizer, progress=False, tokenizer=loaded)


def _mtimes(ds) -> dict[int, int]:
    return {i: fmt.shard_path(ds.path, i).stat().st_mtime_ns for i in ds.shard_indices}


def _count_encodes(monkeypatch) -> list[int]:
    """Patches the per-shard encoder to record the frames it encodes."""
    calls: list[int] = []
    real = tokens_lib._encode_frames

    def counting(encode, params, frames, batch):
        calls.append(len(frames))
        return real(encode, params, frames, batch)

    monkeypatch.setattr(tokens_lib, "_encode_frames", counting)
    return calls


def test_tokens_equal_encode_and_the_rest_is_copied(tiny, loaded, cached):
    tok, params = loaded
    src = fmt.Dataset(tiny.data)
    key = cache_key(src, tiny.tokenizer)
    assert len(key) == 12 and int(key, 16) >= 0
    assert cached.path == pathlib.Path(tiny.tokenizer) / "tokens" / f"ds-{key}"
    assert set(cached.obs_keys) == {TOKENS_KEY, "pose"}  # the image is dropped
    assert cached.metadata["obs"][TOKENS_KEY] == {"shape": [64], "dtype": "int32"}
    extra = cached.metadata["extra"]["tokens"]
    assert (extra["num_tokens"], extra["vocab_size"]) == (64, 1000)
    assert extra["cache_key"] == key and extra["image_key"] == "image"
    assert cached.metadata["source"] == "import:tokens"
    cached.validate()
    assert cached.shard_indices == src.shard_indices == [0, 1]
    encode = jax.jit(tok.encode)
    distinct = set()
    for i in src.shard_indices:
        a, b = src.shard(i), cached.shard(i)
        want = np.asarray(encode(params, a["obs/image"]))  # i32 [F, 64]
        assert b["obs/tokens"].dtype == np.int32 and b["obs/tokens"].shape == (16, 64)
        np.testing.assert_array_equal(b["obs/tokens"], want)
        for k in ("obs/pose", "action", "episode_id", "episode_start", "layout_id"):
            np.testing.assert_array_equal(b[k], a[k], err_msg=k)
        distinct |= set(np.unique(want).tolist())
    assert len(distinct) > 1  # not a degenerate encoder


def test_cache_is_reused_and_an_interrupted_encoding_resumes(
    tiny, loaded, cached, tmp_path, monkeypatch
):
    calls = _count_encodes(monkeypatch)
    again = encode_dataset(tiny.data, tiny.tokenizer, progress=False, tokenizer=loaded)
    assert again.path == cached.path and calls == []  # found in the default cache
    # An explicit `out`, with a batch that leaves a padded tail (16 frames = 5 + 5 + 5 + 1).
    out = tmp_path / "tok"
    first = encode_dataset(
        tiny.data, tiny.tokenizer, out, batch_size=5, progress=False, tokenizer=loaded
    )
    assert calls == [16, 16]
    for i in first.shard_indices:
        np.testing.assert_array_equal(first.shard(i)["obs/tokens"], cached.shard(i)["obs/tokens"])
    before = _mtimes(first)
    encode_dataset(tiny.data, tiny.tokenizer, out, batch_size=5, progress=False, tokenizer=loaded)
    assert calls == [16, 16] and _mtimes(first) == before
    # "Interrupted" after shard 0: only shard 1 is encoded again.
    fmt.shard_path(out, 1).unlink()
    resumed = encode_dataset(
        tiny.data, tiny.tokenizer, out, batch_size=5, progress=False, tokenizer=loaded
    )
    assert calls == [16, 16, 16]
    assert resumed.shard_indices == [0, 1]
    after = _mtimes(resumed)
    assert after[0] == before[0] and after[1] != before[1]
    np.testing.assert_array_equal(resumed.shard(1)["obs/tokens"], cached.shard(1)["obs/tokens"])


def test_cache_key_tracks_data_tokenizer_step_and_image_key(tiny, tmp_path):
    src, held = fmt.Dataset(tiny.data), fmt.Dataset(tiny.heldout)
    key = cache_key(src, tiny.tokenizer)
    assert cache_key(src, tiny.tokenizer) == key
    assert cache_key(held, tiny.tokenizer) != key
    assert cache_key(src, tiny.tokenizer, image_key="pose") != key
    retrained = tmp_path / "tokenizer"  # the same run, trained on: a later checkpoint
    shutil.copytree(tiny.tokenizer, retrained, ignore=shutil.ignore_patterns("tokens"))
    (retrained / "checkpoints" / "99").mkdir()
    assert cache_key(src, retrained) != key


def test_out_of_other_data_is_refused(tiny, loaded, cached):
    # heldout's tokens must not be written into (or mixed with) the training data's cache
    with pytest.raises(ValueError, match="already exists with a different"):
        encode_dataset(tiny.heldout, tiny.tokenizer, cached.path, progress=False, tokenizer=loaded)


def test_bad_image_key_size_or_batch_raise(tiny, loaded):
    with pytest.raises(ValueError, match="image_key: 'topdown'"):
        encode_dataset(tiny.data, tiny.tokenizer, progress=False, image_key="topdown")
    with pytest.raises(ValueError, match="batch_size"):
        encode_dataset(tiny.data, tiny.tokenizer, progress=False, batch_size=0, tokenizer=loaded)
    other = tok_registry.make_tokenizer("target", "tiny")  # the preset's 32 x 32
    with pytest.raises(ValueError, match=r"frames are \(16, 16, 3\).*encodes \(32, 32, 3\)"):
        encode_dataset(tiny.data, tiny.tokenizer, progress=False, tokenizer=(other, None))


def test_tokens_metadata_is_json_of_the_source(tiny, cached):
    src = json.loads((pathlib.Path(tiny.data) / "metadata.json").read_text())
    md = json.loads((cached.path / "metadata.json").read_text())
    for field in ("task", "dt", "action_low", "action_high", "action_names", "num_episodes"):
        assert md[field] == src[field], field
    assert md["obs"]["pose"] == src["obs"]["pose"]
