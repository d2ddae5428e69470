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
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import json
import math
import os
import pathlib
import re
import secrets
import socket
import time
import zipfile
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import IO, Any

import numpy as np

FORMAT_VERSION = 1
METADATA_FILE = "metadata.json"
SHARD_DIR = "shards"
OBS_PREFIX = "obs/"

REQUIRED_FIELDS = (
    "task",
    "source",
    "dt",
    "action_low",
    "action_high",
    "action_names",
    "obs",
    "seed",
    "episodes_per_shard",
    "num_episodes",
)
# Fields that may differ between the run that created a dataset and a run that resumes it
# (provenance, not content); the values on disk are kept. `extra` is not one of them: it
# often records settings that shape the data (e.g. steps per episode).
VOLATILE_FIELDS = ("created", "notes")
_OPTIONAL_FIELDS = ("format_version", "config", "extra") + VOLATILE_FIELDS
_INDEX_KEYS = ("action", "episode_id", "episode_start")
# A temp file younger than this is assumed to belong to a live writer on another host.
STALE_TEMP_SECONDS = 3600.0

_SHARD_RE = re.compile(r"^shard-(\d{5,})\.npz$")
_TEMP_RE = re.compile(r"^(?P<dest>.+)\.(?P<host>[A-Za-z0-9_-]+)\.(?P<pid>\d+)\.[0-9a-f]+\.tmp$")


# -- metadata ----------------------------------------------------------------------------------


def _jsonable(x: Any, where: str) -> Any:
    """Converts configs (dataclasses), numpy values and shape/dtype specs to plain JSON values."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        fields = dataclasses.fields(x)
        return {f.name: _jsonable(getattr(x, f.name), f"{where}.{f.name}") for f in fields}
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v, f"{where}.{k}") for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist(), where)
    if isinstance(x, list | tuple):
        return [_jsonable(v, f"{where}[{i}]") for i, v in enumerate(x)]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.dtype):
        return x.name
    if isinstance(x, pathlib.PurePath):
        return str(x)
    if hasattr(x, "__array__"):  # jax.Array
        return _jsonable(np.asarray(x), where)
    if hasattr(x, "shape") and hasattr(x, "dtype"):  # jax.ShapeDtypeStruct
        return {"shape": [int(d) for d in x.shape], "dtype": np.dtype(x.dtype).name}
    if x is None or isinstance(x, bool | int | float | str):
        return x
    raise ValueError(f"metadata {where} is not JSON-serialisable: {type(x).__name__}")


def _check_int(name: str, value: Any, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name} must be an int, got {value!r}")
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def normalize_metadata(metadata: Mapping[str, Any]) -> dict[str, Any]:
    """Validates dataset metadata and returns it as plain JSON values.

    `format_version` defaults to `FORMAT_VERSION`; `config`, `extra` and `notes` to `{}`.
    `config` may be a (frozen) dataclass; `obs` values may be `{"shape", "dtype"}` dicts or
    anything with `.shape` and `.dtype` (e.g. `env.observation_spec()`'s ShapeDtypeStructs).

    Raises:
      ValueError: naming the missing, unknown or malformed field.
    """
    if not isinstance(metadata, Mapping):
        raise ValueError(f"metadata must be a dict, got {type(metadata).__name__}")
    md = _jsonable(dict(metadata), "metadata")
    md = json.loads(json.dumps(md, allow_nan=False))  # canonical form: tuples -> lists, ...
    for field in REQUIRED_FIELDS:
        if field not in md:
            raise ValueError(f"metadata is missing required field {field!r}")
    unknown = sorted(set(md) - set(REQUIRED_FIELDS) - set(_OPTIONAL_FIELDS))
    if unknown:
        raise ValueError(
            f"unknown metadata field {unknown[0]!r}; put free-form data in 'extra' (compared "
            "on resume) or 'notes' (not compared)"
        )
    md.setdefault("format_version", FORMAT_VERSION)
    md.setdefault("config", {})
    md.setdefault("extra", {})
    md.setdefault("notes", {})
    if md["format_version"] != FORMAT_VERSION:
        raise ValueError(
            f"metadata format_version is {md['format_version']!r}; this wmplan reads and "
            f"writes format_version {FORMAT_VERSION}"
        )
    if not isinstance(md["task"], str) or not md["task"]:
        raise ValueError(f"metadata task must be a non-empty str, got {md['task']!r}")
    src = md["source"]
    if not isinstance(src, str) or not (src == "collect" or re.fullmatch(r"import:\w+", src)):
        raise ValueError(f"metadata source must be 'collect' or 'import:<name>', got {src!r}")
    if isinstance(md["dt"], bool) or not isinstance(md["dt"], int | float) or not md["dt"] > 0:
        raise ValueError(f"metadata dt must be a number > 0 (seconds per step), got {md['dt']!r}")
    md["dt"] = float(md["dt"])
    low, high, names = md["action_low"], md["action_high"], md["action_names"]
    for field, v in (("action_low", low), ("action_high", high)):
        if (
            not isinstance(v, list)
            or not v
            or not all(
                isinstance(a, int | float) and not isinstance(a, bool) and math.isfinite(a)
                for a in v
            )
        ):
            raise ValueError(f"metadata {field} must be a non-empty list of numbers, got {v!r}")
    md["action_low"], md["action_high"] = [float(a) for a in low], [float(a) for a in high]
    if len(high) != len(low) or any(a > b for a, b in zip(low, high, strict=True)):
        raise ValueError(
            f"metadata action_high must have len {len(low)} and be >= action_low, got {high!r}"
        )
    if (
        not isinstance(names, list)
        or len(names) != len(low)
        or not all(isinstance(n, str) for n in names)
    ):
        raise ValueError(f"metadata action_names must be {len(low)} strs, got {names!r}")
    if not isinstance(md["obs"], dict) or not md["obs"]:
        raise ValueError(f"metadata obs must be a non-empty dict, got {md['obs']!r}")
    for key, spec in md["obs"].items():
        where = f"metadata obs[{key!r}]"
        if not key or "/" in key:
            raise ValueError(f"{where}: observation keys must be non-empty and contain no '/'")
        if not isinstance(spec, dict) or set(spec) != {"shape", "dtype"}:
            raise ValueError(f"{where} must be {{'shape': [...], 'dtype': str}}, got {spec!r}")
        shape = spec["shape"]
        if not isinstance(shape, list) or not all(
            isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape
        ):
            raise ValueError(f"{where}.shape must be a list of ints >= 0, got {shape!r}")
        try:
            dtype = np.dtype(spec["dtype"])
        except TypeError as e:
            raise ValueError(f"{where}.dtype {spec['dtype']!r} is not a numpy dtype") from e
        if dtype.kind not in "biuf":
            raise ValueError(f"{where}.dtype must be a bool/int/float dtype, got {dtype.name}")
        spec["dtype"] = dtype.name
    _check_int("metadata seed", md["seed"])
    _check_int("metadata episodes_per_shard", md["episodes_per_shard"], 1)
    _check_int("metadata num_episodes", md["num_episodes"], 0)
    for field in ("config", "extra", "notes"):
        if not isinstance(md[field], dict):
            raise ValueError(f"metadata {field} must be a dict, got {md[field]!r}")
    return md


def _first_difference(a: Any, b: Any, where: str) -> str | None:
    """Dotted path of the first place where two JSON values differ, or None."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                return f"{where}.{k}"
            found = _first_difference(a[k], b[k], f"{where}.{k}")
            if found:
                return found
        return None
    return None if a == b else where


def _short(x: Any, limit: int = 200) -> str:
    s = json.dumps(x, sort_keys=True)
    return s if len(s) <= limit else s[: limit - 3] + "..."


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """Reads and validates `<path>/metadata.json`.

    Raises:
      FileNotFoundError: if the directory or its metadata.json is missing.
      ValueError: if metadata.json is not valid JSON, has another format_version or bad fields.
    """
    root = pathlib.Path(path)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset directory {str(root)!r} does not exist")
    file = root / METADATA_FILE
    if not file.is_file():
        raise FileNotFoundError(f"{str(root)!r} is not a wmplan dataset: {METADATA_FILE} missing")
    try:
        md = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"corrupt dataset metadata {str(file)!r}: {e}") from e
    if not isinstance(md, dict) or "format_version" not in md:
        raise ValueError(f"corrupt dataset metadata {str(file)!r}: no format_version")
    if md["format_version"] != FORMAT_VERSION:
        raise ValueError(
            f"{str(file)!r} has format_version {md['format_version']!r}; this wmplan reads "
            f"format_version {FORMAT_VERSION}"
        )
    try:
        return normalize_metadata(md)
    except ValueError as e:
        raise ValueError(f"corrupt dataset metadata {str(file)!r}: {e}") from e


def create_dataset(path: str | os.PathLike, metadata: Mapping[str, Any]) -> dict[str, Any]:
    """Creates a dataset directory, or checks that an existing one is the same dataset.

    A fresh directory gets `metadata.json` (written atomically, with `created` set to the UTC
    time) and an empty `shards/`. If metadata.json already exists, every field except
    `VOLATILE_FIELDS` (`created`, `notes`) must equal the requested one; the caller then
    skips the shards that `complete_shards` lists, which is what makes a rerun resume.

    Args:
      path: dataset directory (created with parents if missing).
      metadata: fields as listed in `normalize_metadata` / docs/data_format.md.

    Returns:
      The metadata on disk (normalised JSON values).

    Raises:
      ValueError: for malformed metadata, or naming the first field (dotted path, e.g.
        ``config.arena_size``) where an existing dataset differs.
    """
    root = pathlib.Path(path)
    md = normalize_metadata(metadata)
    if (root / METADATA_FILE).exists():
        on_disk = read_metadata(root)
        for field in sorted((set(md) | set(on_disk)) - set(VOLATILE_FIELDS)):
            diff = _first_difference(on_disk.get(field), md.get(field), field)
            if diff is not None:
                raise ValueError(
                    f"dataset {str(root)!r} already exists with a different {diff!r}: on disk "
                    f"{field}={_short(on_disk.get(field))}, requested {_short(md.get(field))}; "
                    "rerun with the same settings to resume, or use a new directory"
                )
        (root / SHARD_DIR).mkdir(exist_ok=True)
        return on_disk
    root.mkdir(parents=True, exist_ok=True)
    (root / SHARD_DIR).mkdir(exist_ok=True)
    if "created" not in metadata:
        md["created"] = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    text = json.dumps(md, indent=2, sort_keys=True, allow_nan=False) + "\n"
    _atomic_write(root / METADATA_FILE, lambda f: f.write(text.encode()))
    return md


# -- atomic files --------------------------------------------------------------------------------


def _hostname() -> str:
    return re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname()) or "host"


def _fsync_dir(directory: pathlib.Path) -> None:
    with contextlib.suppress(OSError):  # not every filesystem lets a directory be fsynced
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _atomic_write(dest: pathlib.Path, write: Callable[[IO[bytes]], Any]) -> None:
    """Writes `dest` via a temp file in the same directory, fsync and `os.replace`.

    The temp name `<dest>.<host>.<pid>.<random>.tmp` lets `complete_shards` tell a crashed
    writer's leftovers from a live writer's file. On any error the temp file is removed.
    """
    tmp = dest.with_name(f"{dest.name}.{_hostname()}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # 0o666 & ~umask
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, dest)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(dest.parent)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _is_stale_temp(file: pathlib.Path, now: float) -> bool:
    m = _TEMP_RE.match(file.name)
    if m and m["host"] == _hostname() and not _pid_alive(int(m["pid"])):
        return True  # its writer on this host is gone
    try:
        return now - file.stat().st_mtime > STALE_TEMP_SECONDS
    except FileNotFoundError:
        return False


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


# -- read side -----------------------------------------------------------------------------------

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
