"""Checkpoints: orbax-saved train states with the run's config beside them.

Layout of a checkpoint directory (the orbax `CheckpointManager` one, plus `config.json`)::

    <dir>/config.json          the config of the latest save, for humans and launchers
    <dir>/<step>/state/        the train state (orbax StandardSave: OCDBT/zarr per array)
    <dir>/<step>/config/       the run's full config at that step (orbax JsonSave)
    <dir>/<step>/extra/        optional JSON the caller attaches (e.g. data-pipeline position)

Atomicity: orbax writes each step into `<dir>/<step>.orbax-checkpoint-tmp` and renames it to
`<dir>/<step>` only once every item is written (`AtomicRenameTemporaryPath`, orbax's default
for local filesystems, which this module selects explicitly; on GCS orbax would use a commit
file instead). A crash mid-save leaves only the temporary directory, which `latest_step` never
reports and the next manager cleans up. The config travels inside the step directory, so a
step's state and config are committed together; `<dir>/config.json` is additionally written
to a temporary file, fsynced and `os.replace`d.

Several processes (multi-host): every process constructs the manager and calls `save` and
`restore` (they are collective: each process writes and reads its own array shards, orbax
commits the step from process 0 once all are written); `<dir>/config.json` is written by
process 0 only. The directory must be on a filesystem every host sees.

Restoring goes into an abstract tree (`jax.eval_shape` of the state's construction, with
shardings where they matter), and first compares the saved config with the current one:
a field that differs, and is not in `allow_diff`, raises `ValueError` naming the field,
since most config fields change shapes or the meaning of the saved numbers.
"""

from __future__ import annotations

import json
import os
import pathlib
from collections.abc import Iterable, Mapping
from typing import Any

import jax
import orbax.checkpoint as ocp
from orbax.checkpoint.path import atomicity

__all__ = ["CheckpointManager", "config_diff", "normalize_config"]

CONFIG_FILE = "config.json"


def normalize_config(config: Mapping[str, Any], *, name: str = "config") -> dict[str, Any]:
    """The JSON round-trip of `config` (tuples become lists), so saved and current compare equal.

    Args:
        config: a mapping of JSON-serialisable values (str keys; no NaN/inf).
        name: the argument name to use in error messages.

    Returns:
        A plain dict.

    Raises:
        ValueError: `config` is not a mapping or is not JSON-serialisable.
    """
    if not isinstance(config, Mapping):
        raise ValueError(f"{name}: expected a dict, got {type(config).__name__}")
    try:
        return json.loads(json.dumps(config, allow_nan=False, sort_keys=True))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: must be JSON-serialisable (numbers, str, lists): {e}") from e


def config_diff(saved: Any, current: Any, prefix: str = "") -> list[str]:
    """Dotted paths of the fields where two JSON configs differ.

    Nested dicts are compared key by key (a key present in only one side is a difference);
    any other value (numbers, strings, lists) is compared as a whole.

    Args:
        saved, current: JSON values (normally dicts from `normalize_config`).
        prefix: the path of `saved`/`current` themselves.

    Returns:
        Sorted dotted paths, e.g. `["model.width", "optim.lr"]`; empty when equal.
    """
    if isinstance(saved, dict) and isinstance(current, dict):
        out = []
        for key in sorted(set(saved) | set(current)):
            path = f"{prefix}.{key}" if prefix else str(key)
            if key not in saved or key not in current:
                out.append(path)
            else:
                out.extend(config_diff(saved[key], current[key], path))
        return out
    same = type(saved) is type(current) and saved == current
    # 1 and 1.0 compare equal after JSON; NaN is excluded by normalize_config.
    if not same and isinstance(saved, int | float) and isinstance(current, int | float):
        same = not isinstance(saved, bool) and not isinstance(current, bool) and saved == current
    return [] if same else [prefix or "<root>"]


def _allowed(path: str, allow: Iterable[str]) -> bool:
    return any(path == a or path.startswith(a + ".") for a in allow)


def _show(config: Any, path: str, limit: int = 120) -> str:
    """The value at dotted `path` as short JSON, or `<missing>`."""
    for part in path.split("."):
        if not isinstance(config, dict) or part not in config:
            return "<missing>"
        config = config[part]
    s = json.dumps(config)
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _atomic_write_text(dest: pathlib.Path, text: str) -> None:
    tmp = dest.with_name(f".{dest.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, dest)
    finally:
        if tmp.exists():
            tmp.unlink()


def _is_key(x: Any) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _default_device(abstract_state: Any) -> Any:
    """Leaves without a sharding get this process's first device. Left unset, orbax would use
    the sharding saved in the checkpoint, which fails ("topology mismatch") for a state saved
    on other devices (e.g. trained on 8 GPUs, loaded on one)."""
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

    def fill(leaf):
        if isinstance(leaf, jax.ShapeDtypeStruct) and leaf.sharding is None:
            return jax.ShapeDtypeStruct(leaf.shape, leaf.dtype, sharding=device)
        return leaf

    return jax.tree.map(fill, abstract_state)


class CheckpointManager:
    """Saves and restores train states (any pytree of arrays) with their config.

    A thin wrapper over `orbax.checkpoint.CheckpointManager` that fixes the item layout
    (`state`, `config`, `extra`), the atomicity mode and synchronous saving by default, and
    adds the config check on restore.

    Args:
        directory: the checkpoint directory.
        max_to_keep: how many of the most recent steps to keep (older ones are deleted after
            each save); `None` keeps all.
        async_save: write arrays in a background thread after copying them to host (the copy
            happens before `save` returns, so the caller may donate the state right after).
            Off by default so that a returned `save` means the step is on disk.
        create: create `directory` if missing; with False a missing directory raises
            FileNotFoundError.

    Raises:
        FileNotFoundError: `directory` is missing and `create` is False.
        ValueError: bad `max_to_keep`, or `directory` is a file.
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        *,
        max_to_keep: int | None = 3,
        async_save: bool = False,
        create: bool = True,
    ):
        path = pathlib.Path(directory).expanduser().absolute()
        if max_to_keep is not None and (not isinstance(max_to_keep, int) or max_to_keep < 1):
            raise ValueError(f"max_to_keep: expected None or an int >= 1, got {max_to_keep!r}")
        if path.exists() and not path.is_dir():
            raise ValueError(f"directory: {path} exists and is not a directory")
        if not path.exists():
            if not create:
                raise FileNotFoundError(
                    f"directory: checkpoint directory {path} does not exist (pass create=True "
                    "to start a new one)"
                )
            path.mkdir(parents=True, exist_ok=True)
        self.directory = path
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep,
            create=False,
            enable_async_checkpointing=async_save,
            temporary_path_class=atomicity.AtomicRenameTemporaryPath,
            cleanup_tmp_directories=True,
        )
        self._mngr = ocp.CheckpointManager(
            path,
            options=options,
            item_names=("state", "config", "extra"),
            item_handlers={
                "state": ocp.StandardCheckpointHandler(),
                "config": ocp.JsonCheckpointHandler(),
                "extra": ocp.JsonCheckpointHandler(),
            },
        )

    # -- queries -------------------------------------------------------------------------------

    def all_steps(self) -> list[int]:
        """Sorted steps of the complete checkpoints in the directory."""
        return sorted(int(s) for s in self._mngr.all_steps())

    def latest_step(self) -> int | None:
        """The newest complete checkpoint's step, or None when there is none."""
        steps = self.all_steps()
        return steps[-1] if steps else None

    def _resolve(self, step: int | None) -> int:
        steps = self.all_steps()
        if step is None:
            if not steps:
                raise FileNotFoundError(f"no checkpoint in {self.directory}")
            return steps[-1]
        if step not in steps:
            raise FileNotFoundError(
                f"step: no checkpoint for step {step} in {self.directory} (have {steps})"
            )
        return step

    def config(self, step: int | None = None) -> dict[str, Any]:
        """The config saved with `step` (latest by default)."""
        step = self._resolve(step)
        return self._mngr.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))[
            "config"
        ]

    def extra(self, step: int | None = None) -> dict[str, Any] | None:
        """The `extra` JSON saved with `step` (latest by default), or None if none was."""
        step = self._resolve(step)
        if not (self.directory / str(step) / "extra").exists():
            return None
        return self._mngr.restore(step, args=ocp.args.Composite(extra=ocp.args.JsonRestore()))[
            "extra"
        ]

    # -- save / restore ------------------------------------------------------------------------

    def save(
        self,
        step: int,
        state: Any,
        *,
        config: Mapping[str, Any],
        extra: Mapping[str, Any] | None = None,
    ) -> pathlib.Path:
        """Saves `state` as checkpoint `step`, with `config` (and `extra`) beside it.

        Args:
            step: the step number (normally `int(state.step)`); must not exist yet.
            state: a pytree of jax arrays (e.g. a `TrainState`).
            config: the run's full config, JSON-serialisable.
            extra: optional JSON-serialisable metadata.

        Returns:
            The step directory (complete on return unless `async_save`; then after
            `wait_until_finished`).

        Raises:
            ValueError: bad `step`, a step that already exists, or non-JSON `config`/`extra`.
        """
        if not isinstance(step, int) or isinstance(step, bool) or step < 0:
            raise ValueError(f"step: expected an int >= 0, got {step!r}")
        cfg = normalize_config(config, name="config")
        items = {"state": ocp.args.StandardSave(state), "config": ocp.args.JsonSave(cfg)}
        if extra is not None:
            items["extra"] = ocp.args.JsonSave(normalize_config(extra, name="extra"))
        if step in self.all_steps():
            raise ValueError(f"step: a checkpoint for step {step} exists in {self.directory}")
        saved = self._mngr.save(step, args=ocp.args.Composite(**items), force=True)
        if not saved:  # orbax skips silently (e.g. a step older than the latest one)
            raise ValueError(
                f"step: orbax refused to save step {step} in {self.directory} "
                f"(existing steps {self.all_steps()})"
            )
        if jax.process_index() == 0:  # orbax writes the step itself from every process
            _atomic_write_text(self.directory / CONFIG_FILE, json.dumps(cfg, indent=2) + "\n")
        return self.directory / str(step)

    def check_config(
        self,
        config: Mapping[str, Any],
        step: int | None = None,
        allow_diff: Iterable[str] = (),
    ) -> None:
        """Raises ValueError if `config` differs from the one saved with `step`.

        Args:
            config: the current run's config.
            step: checkpoint step (latest by default).
            allow_diff: dotted field paths that may differ (a path also allows everything
                under it), e.g. `{"fit.log_every", "optim.total_steps"}`.

        Raises:
            ValueError: naming the first differing field that is not allowed, with both values.
        """
        saved = self.config(step)
        current = normalize_config(config, name="config")
        allow = tuple(allow_diff)
        bad = [p for p in config_diff(saved, current) if not _allowed(p, allow)]
        if bad:
            more = f" (and {len(bad) - 1} more: {bad[1:6]})" if len(bad) > 1 else ""
            raise ValueError(
                f"config: field {bad[0]!r} differs from the checkpoint in {self.directory}: "
                f"saved {_show(saved, bad[0])}, current {_show(current, bad[0])}{more}. Start a "
                "new run directory, or allow the field to differ if it does not change shapes "
                "or the saved numbers."
            )

    def restore(
        self,
        abstract_state: Any,
        step: int | None = None,
        *,
        config: Mapping[str, Any] | None = None,
        allow_diff: Iterable[str] = (),
    ) -> Any:
        """Restores a checkpoint into the structure, shapes, dtypes and shardings of a template.

        Args:
            abstract_state: `jax.eval_shape` of the state's construction (a pytree of
                `jax.ShapeDtypeStruct`, with `sharding` set where it matters; unset means the
                default device). Concrete arrays work too.
            step: which checkpoint (latest by default).
            config: when given, first `check_config(config, step, allow_diff)`.
            allow_diff: see `check_config`.

        Returns:
            A pytree like `abstract_state` holding the saved arrays.

        Raises:
            FileNotFoundError: no checkpoint (for `step`) in the directory.
            ValueError: config mismatch; a leaf whose saved shape or dtype differs from
                `abstract_state`'s (named by its path); a different tree structure.
        """
        step = self._resolve(step)
        if config is not None:
            self.check_config(config, step, allow_diff)
        self._check_leaves(abstract_state, step)
        abstract_state = _default_device(abstract_state)
        try:
            out = self._mngr.restore(
                step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state))
            )
        except ValueError as e:
            raise ValueError(f"abstract_state: does not match checkpoint {step}: {e}") from e
        return out["state"]

    def _check_leaves(self, abstract_state: Any, step: int) -> None:
        # orbax silently casts to the requested dtype; a resumed run must not.
        try:
            tree = self._mngr.item_metadata(step)["state"].tree
        except (AttributeError, KeyError, TypeError):
            return
        saved = {
            getattr(m, "name", None): m
            for m in jax.tree.leaves(tree)
            if hasattr(m, "shape") and hasattr(m, "dtype")
        }
        for path, leaf in jax.tree_util.tree_flatten_with_path(abstract_state)[0]:
            name = jax.tree_util.keystr(path, simple=True, separator=".")
            meta = saved.get(name)
            if meta is None or _is_key(leaf):
                continue
            shape, dtype = tuple(meta.shape), jax.numpy.dtype(meta.dtype)
            if tuple(leaf.shape) != shape or jax.numpy.dtype(leaf.dtype) != dtype:
                raise ValueError(
                    f"abstract_state: leaf {name!r} is {leaf.dtype}{list(leaf.shape)} but "
                    f"checkpoint {step} holds {dtype}{list(shape)}"
                )

    def wait_until_finished(self) -> None:
        """Blocks until a pending async save is on disk (no-op when saving synchronously)."""
        self._mngr.wait_until_finished()

    def close(self) -> None:
        """Waits for pending saves and releases orbax's resources."""
        self._mngr.close()

    def __enter__(self) -> CheckpointManager:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
