"""Shard files: their paths, listing complete shards, and packing, validating and writing
their arrays.

A shard `<root>/shards/shard-<index:05d>.npz` stores E episodes flattened along frames with
offsets (the arrays are listed in wmplan/data/format.py and docs/data_format.md); it is
written atomically (wmplan/data/atomic.py) and checked against the dataset's metadata
(wmplan/data/metadata.py).
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import re
import time
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from wmplan.data.atomic import _atomic_write, _is_stale_temp
from wmplan.data.metadata import SHARD_DIR, _check_int, normalize_metadata, read_metadata

OBS_PREFIX = "obs/"
_INDEX_KEYS = ("action", "episode_id", "episode_start")

_SHARD_RE = re.compile(r"^shard-(\d{5,})\.npz$")


def shard_path(path: str | os.PathLike, index: int) -> pathlib.Path:
    """`<path>/shards/shard-<index:05d>.npz`."""
    return pathlib.Path(path) / SHARD_DIR / f"shard-{index:05d}.npz"


def complete_shards(path: str | os.PathLike, *, clean: bool = True) -> list[int]:
    """Sorted indices of the shard files present (each one complete, since writes are atomic).

    Temp files (`*.tmp`) are never listed. With `clean`, stale ones are deleted: those whose
    writer process on this host has exited, and any older than `STALE_TEMP_SECONDS`.
    """
    root = pathlib.Path(path)
    indices: list[int] = []
    now = time.time()
    for directory, is_shard_dir in ((root, False), (root / SHARD_DIR, True)):
        if not directory.is_dir():
            continue
        for entry in os.scandir(directory):
            m = _SHARD_RE.match(entry.name)
            if m and is_shard_dir and entry.is_file():
                indices.append(int(m[1]))
            elif entry.name.endswith(".tmp") and clean:
                file = pathlib.Path(entry.path)
                if _is_stale_temp(file, now):
                    with contextlib.suppress(FileNotFoundError):
                        file.unlink()
    return sorted(indices)


# -- packing and validation ----------------------------------------------------------------------


def _as_index(x: Any, key: str, where: str) -> np.ndarray:
    arr = np.asarray(x)
    if arr.ndim != 1 or not (arr.dtype.kind in "iu" or arr.size == 0):
        raise ValueError(
            f"{where}: '{key}' must be a 1-D integer array, got shape {arr.shape} {arr.dtype}"
        )
    return arr.astype(np.int64)


def _expected(key: str, shape: Sequence[int], dtype: Any) -> str:
    return f"'{key}' must have shape {tuple(shape)} and dtype {np.dtype(dtype).name}"


def validate_shard_arrays(
    arrays: Mapping[str, Any],
    metadata: Mapping[str, Any],
    *,
    obs_keys: Iterable[str] | None = None,
    where: str = "shard",
) -> dict[str, np.ndarray]:
    """Checks a shard's arrays against the metadata; returns them as numpy arrays.

    Checks keys, per-frame shapes and dtypes of `obs/<key>` (all metadata obs keys, or just
    `obs_keys`), `action` f32 [F, A] finite with zero rows at episode ends, `episode_start`
    i64 [E + 1] (0, strictly increasing, ending at F), `episode_id` / `layout_id` i64 [E]
    (ids unique within the shard), E <= episodes_per_shard, and finite floating obs.

    Raises:
      ValueError: starting with `where`, naming the key and what was expected.
    """
    obs_spec = metadata["obs"]
    keys = list(obs_spec) if obs_keys is None else list(obs_keys)
    for k in keys:
        if k not in obs_spec:
            raise ValueError(f"{where}: unknown obs key {k!r}; dataset has {sorted(obs_spec)}")
    expected = [OBS_PREFIX + k for k in keys] + list(_INDEX_KEYS)
    for key in expected:
        if key not in arrays:
            raise ValueError(f"{where}: missing key {key!r}")
    if obs_keys is None:
        extra = sorted(set(arrays) - set(expected) - {"layout_id"})
        if extra:
            raise ValueError(
                f"{where}: unexpected key {extra[0]!r}; expected {expected} (+ 'layout_id')"
            )
    out: dict[str, np.ndarray] = {}
    starts = _as_index(arrays["episode_start"], "episode_start", where)
    if starts.size < 1 or starts[0] != 0 or np.any(np.diff(starts) < 1):
        raise ValueError(
            f"{where}: 'episode_start' must be i64 [E + 1] starting at 0 and strictly "
            f"increasing (every episode has >= 1 frame), got {starts[:8].tolist()}..."
        )
    num_eps, num_frames = starts.size - 1, int(starts[-1])
    if num_eps > metadata["episodes_per_shard"]:
        raise ValueError(
            f"{where}: {num_eps} episodes, more than episodes_per_shard="
            f"{metadata['episodes_per_shard']}"
        )
    out["episode_start"] = starts
    for key in ("episode_id", "layout_id"):
        if key not in arrays:
            continue
        ids = _as_index(arrays[key], key, where)
        if ids.shape != (num_eps,):
            raise ValueError(f"{where}: {_expected(key, (num_eps,), np.int64)}, got {ids.shape}")
        out[key] = ids
    if np.unique(out["episode_id"]).size != num_eps:
        raise ValueError(f"{where}: 'episode_id' values must be unique")
    num_actions = len(metadata["action_low"])
    action = np.asarray(arrays["action"])
    if action.shape != (num_frames, num_actions) or action.dtype != np.float32:
        raise ValueError(
            f"{where}: {_expected('action', (num_frames, num_actions), np.float32)} "
            f"(F from episode_start, A from action_low), got {action.shape} {action.dtype}"
        )
    if not np.all(np.isfinite(action)):
        raise ValueError(f"{where}: 'action' has non-finite values")
    if np.any(action[starts[1:] - 1] != 0):
        raise ValueError(f"{where}: 'action' must be zeros at the last frame of every episode")
    out["action"] = action
    for k in keys:
        key, spec = OBS_PREFIX + k, obs_spec[k]
        arr = np.asarray(arrays[key])
        shape = (num_frames, *spec["shape"])
        if arr.shape != shape or arr.dtype != np.dtype(spec["dtype"]):
            raise ValueError(
                f"{where}: {_expected(key, shape, spec['dtype'])}, got {arr.shape} {arr.dtype}"
            )
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            raise ValueError(f"{where}: {key!r} has non-finite values")
        out[key] = arr
    return out


def pack_episodes(episodes: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
    """Flattens episodes into one shard's arrays.

    Args:
      episodes: non-empty list of ``{"obs": {key: [T_i + 1, ...]}, "action": [T_i, A],
        "episode_id": int}`` plus optional ``"layout_id": int`` (all episodes or none).
        Observations keep their dtype; actions are cast to f32.

    Returns:
      ``{"obs/<key>": [F, ...], "action": f32 [F, A], "episode_id": i64 [E],
      "episode_start": i64 [E + 1], ["layout_id": i64 [E]]}`` with F = sum(T_i + 1) and a
      zero action row at each episode's last frame.

    Raises:
      ValueError: naming the episode and field that is missing or inconsistent.
    """
    if not episodes:
        raise ValueError("episodes must be non-empty; use empty_shard(metadata) for no episodes")
    keys = sorted(episodes[0].get("obs", {}))
    has_layout = "layout_id" in episodes[0]
    lengths, actions, ids, layouts = [], [], [], []
    for i, ep in enumerate(episodes):
        for field in ("obs", "action", "episode_id"):
            if field not in ep:
                raise ValueError(f"episodes[{i}] is missing {field!r}")
        if sorted(ep["obs"]) != keys:
            raise ValueError(f"episodes[{i}] obs keys {sorted(ep['obs'])} != episodes[0]'s {keys}")
        if ("layout_id" in ep) != has_layout:
            raise ValueError(f"episodes[{i}]: 'layout_id' must be given for all episodes or none")
        act = np.asarray(ep["action"], dtype=np.float32)
        if act.ndim != 2 or (actions and act.shape[1] != actions[0].shape[1]):
            a = actions[0].shape[1] if actions else "A"
            raise ValueError(f"episodes[{i}] action must have shape [T, {a}], got {act.shape}")
        for k in keys:
            n = np.shape(ep["obs"][k])[:1]
            if n != (act.shape[0] + 1,):
                raise ValueError(
                    f"episodes[{i}] obs[{k!r}] must have T + 1 = {act.shape[0] + 1} frames "
                    f"(action has T = {act.shape[0]}), got shape {np.shape(ep['obs'][k])}"
                )
        lengths.append(act.shape[0] + 1)
        actions.append(act)
        ids.append(_check_int(f"episodes[{i}] episode_id", ep["episode_id"]))
        if has_layout:
            layouts.append(_check_int(f"episodes[{i}] layout_id", ep["layout_id"]))
    starts = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    out: dict[str, np.ndarray] = {}
    for k in keys:
        parts = [np.asarray(ep["obs"][k]) for ep in episodes]
        if any(p.dtype != parts[0].dtype or p.shape[1:] != parts[0].shape[1:] for p in parts):
            raise ValueError(f"obs[{k!r}] must have the same per-frame shape and dtype in all")
        out[OBS_PREFIX + k] = np.concatenate(parts)
    action = np.zeros((int(starts[-1]), actions[0].shape[1]), np.float32)
    for s, act in zip(starts[:-1], actions, strict=True):
        action[s : s + act.shape[0]] = act
    out["action"] = action
    out["episode_id"] = np.asarray(ids, np.int64)
    out["episode_start"] = starts
    if has_layout:
        out["layout_id"] = np.asarray(layouts, np.int64)
    return out


def empty_shard(metadata: Mapping[str, Any], *, with_layout: bool = False) -> dict[str, np.ndarray]:
    """Arrays of a shard with no episodes (E = F = 0), e.g. when every source item was skipped."""
    md = normalize_metadata(metadata)
    out = {OBS_PREFIX + k: np.zeros((0, *s["shape"]), s["dtype"]) for k, s in md["obs"].items()}
    out["action"] = np.zeros((0, len(md["action_low"])), np.float32)
    out["episode_id"] = np.zeros((0,), np.int64)
    out["episode_start"] = np.zeros((1,), np.int64)
    if with_layout:
        out["layout_id"] = np.zeros((0,), np.int64)
    return out


def episodes_from_batch(
    obs: Mapping[str, Any],
    action: Any,
    episode_ids: Any,
    layout_ids: Any | None = None,
) -> list[dict[str, Any]]:
    """Splits fixed-length batched episodes (e.g. from a vmapped collect) into episode dicts.

    Args:
      obs: ``{key: [E, T + 1, ...]}`` (numpy or jax arrays).
      action: [E, T, A].
      episode_ids: int [E].
      layout_ids: optional int [E].

    Returns:
      E dicts ready for `pack_episodes` (numpy views, no copies).
    """
    action = np.asarray(action)
    if action.ndim != 3:
        raise ValueError(f"action must have shape [E, T, A], got {action.shape}")
    num_eps, num_steps = action.shape[:2]
    ids = np.asarray(episode_ids)
    if ids.shape != (num_eps,) or ids.dtype.kind not in "iu":
        raise ValueError(f"episode_ids must be int [E] = [{num_eps}], got {ids.shape} {ids.dtype}")
    layouts = None if layout_ids is None else np.asarray(layout_ids)
    if layouts is not None and (layouts.shape != (num_eps,) or layouts.dtype.kind not in "iu"):
        raise ValueError(f"layout_ids must be int [E] = [{num_eps}], got {layouts.shape}")
    obs_np = {k: np.asarray(v) for k, v in obs.items()}
    for k, v in obs_np.items():
        if v.shape[:2] != (num_eps, num_steps + 1):
            raise ValueError(
                f"obs[{k!r}] must have shape [E, T + 1, ...] = [{num_eps}, {num_steps + 1}, ...],"
                f" got {v.shape}"
            )
    episodes = []
    for e in range(num_eps):
        ep: dict[str, Any] = {
            "obs": {k: v[e] for k, v in obs_np.items()},
            "action": action[e],
            "episode_id": int(ids[e]),
        }
        if layouts is not None:
            ep["layout_id"] = int(layouts[e])
        episodes.append(ep)
    return episodes


def write_shard(path: str | os.PathLike, index: int, arrays: Mapping[str, Any]) -> pathlib.Path:
    """Validates a shard against the dataset's metadata and writes it atomically.

    Args:
      path: dataset directory made by `create_dataset`.
      index: shard index >= 0; the file is `shards/shard-<index:05d>.npz` (replaced if present).
      arrays: as returned by `pack_episodes` (see `validate_shard_arrays` for the checks).

    Returns:
      The path of the written shard.

    Raises:
      ValueError: naming the key and what was expected, for arrays that do not match.
    """
    md = read_metadata(path)
    index = _check_int("index", index, 0)
    arrays = validate_shard_arrays(arrays, md, where=f"write_shard(index={index})")
    dest = shard_path(path, index)
    dest.parent.mkdir(exist_ok=True)
    _atomic_write(dest, lambda f: np.savez(f, **arrays))
    return dest
