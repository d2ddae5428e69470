"""`once`: an expensive fixture's work done once per test session, even under pytest-xdist.

A module-scoped fixture runs in every xdist worker that receives one of the module's tests
(tests are spread one by one), so a fixture that starts subprocesses for half a minute would
run once per worker. `once` does its work in a folder shared by the workers (the parent of
each worker's base temp folder), under an exclusive file lock: the first caller produces it,
the others wait and reuse it.
"""

import fcntl
import os
import pathlib
import shutil
from collections.abc import Callable


def once(tmp_path_factory, name: str, produce: Callable[[pathlib.Path], None]) -> pathlib.Path:
    """Calls `produce(folder)` unless this session already did; returns the folder."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # shared by the workers of this session
    folder, done = root / name, root / name / ".done"
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if not done.exists():
                shutil.rmtree(folder, ignore_errors=True)  # a failed earlier attempt
                folder.mkdir(parents=True)
                produce(folder)
                done.touch()
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return folder
