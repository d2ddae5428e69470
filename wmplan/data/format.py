"""On-disk episode datasets: a directory holding `metadata.json` and `.npz` shards.

Layout (the full specification, with resume and atomicity rules, is docs/data_format.md)::

    <root>/metadata.json                  format_version, task, source, obs spec, action spec, ...
    <root>/shards/shard-00000.npz         uncompressed np.savez: reading one key reads one array
    <root>/shards/shard-00001.npz ...

Episodes vary in length, so a shard stores its E episodes flattened along frames (F frames
in all) with offsets, as RLDS/Arrow-style ragged storage does:

    obs/<key>      [F, *obs[key].shape]  dtype obs[key].dtype   e.g. obs/image u8 [F, H, W, 3]
    action         f32 [F, A]   action taken at that frame; the last frame of an episode is zeros
    episode_id     i64 [E]
    episode_start  i64 [E + 1]  episode e is frames episode_start[e]:episode_start[e + 1]
    layout_id      i64 [E]      optional: procedural layout / source trajectory of the episode

Every file is written to a temporary name in its final directory, fsynced and renamed with
`os.replace`, so a reader (or a resumed writer) sees either a whole shard or none.

This module holds the `Dataset` reader. The write side lives in wmplan/data/metadata.py
(metadata.json, `create_dataset`), wmplan/data/shards.py (packing, validating, writing and
listing shards) and wmplan/data/atomic.py (atomic writes, stale temp files); their public
names are re-exported here, so `from wmplan.data.format import ...` covers the whole format.
"""

from __future__ import annotations

import os
import pathlib
import zipfile
from collections.abc import Iterable, Iterator, Mapping
from typing import Any

import numpy as np

from wmplan.data.atomic import STALE_TEMP_SECONDS
from wmplan.data.atomic import _hostname as _hostname  # re-exported: tests call it
from wmplan.data.metadata import (
    FORMAT_VERSION,
    METADATA_FILE,
    REQUIRED_FIELDS,
    SHARD_DIR,
    VOLATILE_FIELDS,
    _check_int,
    create_dataset,
    normalize_metadata,
    read_metadata,
)
from wmplan.data.shards import (
    _INDEX_KEYS,
    OBS_PREFIX,
    _as_index,
    complete_shards,
    empty_shard,
    episodes_from_batch,
    pack_episodes,
    shard_path,
    validate_shard_arrays,
    write_shard,
)

__all__ = [
    "FORMAT_VERSION",
    "METADATA_FILE",
    "OBS_PREFIX",
    "REQUIRED_FIELDS",
    "SHARD_DIR",
    "STALE_TEMP_SECONDS",
    "VOLATILE_FIELDS",
    "Dataset",
    "complete_shards",
    "create_dataset",
    "empty_shard",
    "episodes_from_batch",
    "normalize_metadata",
    "pack_episodes",
    "read_metadata",
    "shard_path",
    "validate_shard_arrays",
    "write_shard",
]

_LOAD_ERRORS = (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError)


class Dataset:
    """Read access to a dataset directory.

    Opening reads metadata.json and each shard's `episode_start` (a few bytes per episode), so
    `num_episodes`, `num_frames` and `episode_lengths()` need no array data. Shards appended
    after opening are not seen; open the dataset again.

    Attributes:
      path: the dataset directory.
      metadata: normalised metadata.json.
      shard_indices: sorted indices of the complete shards.
      num_episodes: episodes in those shards (<= metadata["num_episodes"], the target).
      num_frames: frames in those shards.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = pathlib.Path(path)
        self.metadata = read_metadata(self.path)
        self.shard_indices = complete_shards(self.path, clean=False)
        self._starts = {i: self._read_starts(i) for i in self.shard_indices}
        counts = [self._starts[i].size - 1 for i in self.shard_indices]
        self._offsets = np.concatenate([[0], np.cumsum(counts, dtype=np.int64)]).astype(np.int64)
        self.num_episodes = int(self._offsets[-1])
        self.num_frames = int(sum(int(self._starts[i][-1]) for i in self.shard_indices))

    def __repr__(self) -> str:
        return (
            f"Dataset({str(self.path)!r}, task={self.metadata['task']!r}, "
            f"episodes={self.num_episodes}, frames={self.num_frames}, "
            f"shards={len(self.shard_indices)})"
        )

    @property
    def obs_keys(self) -> tuple[str, ...]:
        return tuple(self.metadata["obs"])

    def _load(self, index: int, keys: Iterable[str]) -> dict[str, np.ndarray]:
        file = shard_path(self.path, index)
        try:
            with np.load(file, allow_pickle=False) as f:
                return {k: f[k] for k in keys if k in f.files}
        except _LOAD_ERRORS as e:
            raise ValueError(f"corrupt or truncated shard {str(file)!r}: {e!r}") from e

    def _read_starts(self, index: int) -> np.ndarray:
        starts = self._load(index, ["episode_start"]).get("episode_start")
        file = shard_path(self.path, index)
        if starts is None:
            raise ValueError(f"corrupt shard {str(file)!r}: missing 'episode_start'")
        starts = _as_index(starts, "episode_start", f"shard {str(file)!r}")
        if starts.size < 1 or starts[0] != 0 or np.any(np.diff(starts) < 1):
            raise ValueError(f"corrupt shard {str(file)!r}: bad 'episode_start'")
        return starts

    def _check_index(self, index: int) -> int:
        if index not in self._starts:
            raise ValueError(f"shard {index!r} is not in this dataset; have {self.shard_indices}")
        return index

    def episode_starts(self, index: int) -> np.ndarray:
        """i64 [E + 1] frame offsets of the episodes in shard `index` (no array data read)."""
        return self._starts[self._check_index(index)].copy()

    def shard(self, index: int, obs_keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """Loads and validates shard `index` (an entry of `shard_indices`).

        Args:
          index: shard index.
          obs_keys: observation keys to load (default all); only those arrays are read.

        Returns:
          ``{"obs/<key>": [F, ...], "action": f32 [F, A], "episode_id": i64 [E],
          "episode_start": i64 [E + 1], ["layout_id": i64 [E]]}``.

        Raises:
          ValueError: naming the file, for a corrupt/truncated shard or one that does not match
            the metadata.
        """
        self._check_index(index)
        keys = list(self.metadata["obs"]) if obs_keys is None else list(obs_keys)
        for k in keys:
            if k not in self.metadata["obs"]:
                raise ValueError(f"unknown obs key {k!r}; dataset has {list(self.metadata['obs'])}")
        wanted = [OBS_PREFIX + k for k in keys] + [*_INDEX_KEYS, "layout_id"]
        arrays = self._load(index, wanted)
        file = shard_path(self.path, index)
        arrays = validate_shard_arrays(
            arrays, self.metadata, obs_keys=keys, where=f"shard {str(file)!r}"
        )
        if not np.array_equal(arrays["episode_start"], self._starts[index]):
            raise ValueError(f"shard {str(file)!r} changed on disk since the dataset was opened")
        return arrays

    def _split(self, index: int, arrays: Mapping[str, np.ndarray]) -> Iterator[dict[str, Any]]:
        starts = arrays["episode_start"]
        for e in range(starts.size - 1):
            s, t = int(starts[e]), int(starts[e + 1])
            ep: dict[str, Any] = {
                "obs": {
                    k.removeprefix(OBS_PREFIX): v[s:t]
                    for k, v in arrays.items()
                    if k.startswith(OBS_PREFIX)
                },
                "action": arrays["action"][s : t - 1],
                "episode_id": int(arrays["episode_id"][e]),
            }
            if "layout_id" in arrays:
                ep["layout_id"] = int(arrays["layout_id"][e])
            yield ep

    def episode(self, global_index: int) -> dict[str, Any]:
        """Episode `global_index` (0 <= i < num_episodes, in shard order; negatives count back).

        Reads its whole shard. Returns the `pack_episodes` input form: ``{"obs": {key:
        [T + 1, ...]}, "action": f32 [T, A], "episode_id": int, ["layout_id": int]}``.
        """
        i = _check_int("global_index", global_index)
        if not -self.num_episodes <= i < self.num_episodes:
            raise IndexError(f"episode {i} out of range for {self.num_episodes} episodes")
        i %= self.num_episodes
        pos = int(np.searchsorted(self._offsets, i, side="right")) - 1
        index = self.shard_indices[pos]
        local = i - int(self._offsets[pos])
        eps = self._split(index, self.shard(index))
        for _ in range(local):
            next(eps)
        return next(eps)

    def iter_episodes(self, obs_keys: Iterable[str] | None = None) -> Iterator[dict[str, Any]]:
        """All episodes in order, reading each shard once (see `episode` for the dict)."""
        for index in self.shard_indices:
            yield from self._split(index, self.shard(index, obs_keys))

    def episode_lengths(self) -> np.ndarray:
        """i64 [num_episodes]: frames (T + 1) of each episode, in global order."""
        if not self.shard_indices:
            return np.zeros((0,), np.int64)
        return np.concatenate([np.diff(self._starts[i]) for i in self.shard_indices])

    def validate(self) -> None:
        """Reads and checks every shard fully, then that episode ids are unique across shards.

        Raises:
          ValueError: naming the file and the problem.
        """
        ids = []
        for index in self.shard_indices:
            ids.append(self.shard(index)["episode_id"])
        all_ids = np.concatenate(ids) if ids else np.zeros((0,), np.int64)
        uniq, counts = np.unique(all_ids, return_counts=True)
        if np.any(counts > 1):
            raise ValueError(f"{str(self.path)!r}: episode_id {int(uniq[counts > 1][0])} repeats")
        if self.num_episodes > self.metadata["num_episodes"]:
            raise ValueError(
                f"{str(self.path)!r}: {self.num_episodes} episodes, more than num_episodes="
                f"{self.metadata['num_episodes']}"
            )
