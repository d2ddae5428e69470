"""Metric logs of a training run: `metrics.jsonl` (always) and TensorBoard (when importable).

`metrics.jsonl` holds one JSON object per logged step, with an int `step` that strictly
increases down the file. A resumed run reopens the file with the step it restored and drops
every record past that step (they describe updates that the resumed run will redo), rewriting
the kept prefix atomically; a line cut short by a crash is dropped too. Non-finite numbers are
written as JSON's non-standard `NaN`/`Infinity` tokens, which Python's `json` and pandas read.

TensorBoard goes through `tensorboardX` if it is installed (no TensorFlow needed); its
`purge_step` hides the events a resumed run redoes.

On several hosts only process 0 writes (`fit` opens the others' logs with `write=False`: they
read the earlier records but keep new ones in memory only).
"""

from __future__ import annotations

import json
import os
import pathlib
from collections.abc import Mapping
from typing import Any

__all__ = ["MetricsLog", "read_metrics", "tensorboard_writer"]


def read_metrics(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The records of a `metrics.jsonl` (lines that do not parse as an object with a step are
    skipped, e.g. a half-written last line).

    Args:
        path: the JSONL file; a missing file reads as no records.

    Returns:
        The records in file order.
    """
    path = pathlib.Path(path)
    if not path.exists():
        return []
    records = []
    with open(path) as f:
        for line in f:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(rec, dict) and isinstance(rec.get("step"), int):
                records.append(rec)
    return records


class MetricsLog:
    """Appends metric records to a JSONL file, resumably.

    Args:
        path: the JSONL file (its directory must exist).
        resume_step: keep only the existing records with `step <= resume_step` (0 for a fresh
            run: an existing file is emptied).
        write: False: never touch the file (a non-primary process of a multi-host run): the
            kept records are read, new ones only kept in `records`.
    """

    def __init__(self, path: str | os.PathLike, *, resume_step: int, write: bool = True):
        self.path = pathlib.Path(path)
        self.writes = bool(write)
        kept = [r for r in read_metrics(self.path) if r["step"] <= resume_step]
        kept.sort(key=lambda r: r["step"])
        unique: list[dict[str, Any]] = []
        for rec in kept:
            if unique and unique[-1]["step"] == rec["step"]:
                unique[-1] = rec  # a step logged twice (older writer): the later line wins
            else:
                unique.append(rec)
        self.records = unique
        self._file = None
        if not self.writes:
            return
        tmp = self.path.with_name(f".{self.path.name}.tmp-{os.getpid()}")
        with open(tmp, "w") as f:
            for rec in unique:
                f.write(json.dumps(rec) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        self._file = open(self.path, "a")  # noqa: SIM115 (closed in close())

    @property
    def last_step(self) -> int | None:
        """The step of the newest record, or None."""
        return self.records[-1]["step"] if self.records else None

    def write(self, record: Mapping[str, Any]) -> None:
        """Appends one record and flushes it.

        Args:
            record: JSON-serialisable values, with an int `step` greater than `last_step`.

        Raises:
            ValueError: a missing or non-increasing `step`.
        """
        step = record.get("step")
        if not isinstance(step, int) or (self.last_step is not None and step <= self.last_step):
            raise ValueError(f"record: step must be an int > {self.last_step}, got {step!r}")
        rec = dict(record)
        if self._file is not None:
            self._file.write(json.dumps(rec) + "\n")
            self._file.flush()
        self.records.append(rec)

    def close(self) -> None:
        """Closes the file."""
        if self._file is not None:
            self._file.close()


def tensorboard_writer(logdir: str | os.PathLike, *, resume_step: int = 0) -> Any | None:
    """A `tensorboardX.SummaryWriter` for `logdir`, or None when tensorboardX is missing.

    Args:
        logdir: the event directory.
        resume_step: events of earlier runs at steps > resume_step are purged on display.

    Returns:
        The writer (use `add_scalar(tag, value, step)`, `close()`), or None.
    """
    try:
        from tensorboardX import SummaryWriter
    except Exception:  # ImportError, or a broken protobuf install: TensorBoard is optional
        return None
    purge = resume_step + 1 if resume_step > 0 else None
    return SummaryWriter(logdir=str(logdir), purge_step=purge)
