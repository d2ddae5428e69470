"""Dataset metadata: the fields of `<root>/metadata.json`, their validation, and creating or
resuming a dataset directory.

`create_dataset` writes metadata.json atomically (wmplan/data/atomic.py) and makes the empty
`shards/` directory; the shards themselves are written by wmplan/data/shards.py. The full
specification is docs/data_format.md.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import pathlib
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from wmplan.data.atomic import _atomic_write

FORMAT_VERSION = 1
METADATA_FILE = "metadata.json"
SHARD_DIR = "shards"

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
