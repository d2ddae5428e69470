"""Atomic file writes and the temp files they leave behind.

Every file of a dataset is written to a temporary name `<dest>.<host>.<pid>.<random>.tmp` in
its final directory, fsynced and renamed with `os.replace`, so a reader (or a resumed writer)
sees either a whole file or none. The temp name lets `complete_shards` tell a crashed writer's
leftovers (`_is_stale_temp`) from a live writer's file.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import re
import secrets
import socket
from collections.abc import Callable
from typing import IO, Any

# A temp file younger than this is assumed to belong to a live writer on another host.
STALE_TEMP_SECONDS = 3600.0

_TEMP_RE = re.compile(r"^(?P<dest>.+)\.(?P<host>[A-Za-z0-9_-]+)\.(?P<pid>\d+)\.[0-9a-f]+\.tmp$")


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
