"""What the experiment pipelines share: evaluation results cached on disk by their settings.

A pipeline's training stages resume from checkpoints; its evaluation stages are cached here,
so a rerun with the same settings (after an interruption or a `--deadline`) goes straight to
the first stage that has not finished.
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Callable
from typing import Any


def cached(path: pathlib.Path, settings: dict[str, Any], fn: Callable[[], Any]) -> Any:
    """``fn()``'s JSON-able result, reused from `path` when it was made with the same
    `settings` (compared after a JSON round trip); written atomically otherwise."""
    settings = json.loads(json.dumps(settings))
    if path.is_file():
        record = json.loads(path.read_text())
        if record.get("settings") == settings:
            return record["result"]
    result = fn()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"settings": settings, "result": result}, indent=1))
    tmp.replace(path)
    return result
