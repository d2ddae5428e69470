"""Registry of wmplan tasks: a sorted dict of name -> (env class, default_config).

`make(name, **overrides)` builds a task; `ALL_TASKS` lists the names (sorted). Tests are
parameterised over the registry, so every task registered here is jitted, stepped and
checked for NaNs in CI.
"""

from __future__ import annotations

import importlib
from typing import Any

from wmplan.config import apply_overrides
from wmplan.envs.base import MjxEnv

# name -> "module:Class"; modules are imported on first use so `import wmplan.envs.registry`
# stays cheap.
_TASKS: dict[str, str] = dict(
    sorted(
        {
            "manipulator": "wmplan.envs.manipulator:ManipulatorEnv",
            "nav": "wmplan.envs.nav:NavEnv",
            "push": "wmplan.envs.push:PushEnv",
        }.items()
    )
)

ALL_TASKS: tuple[str, ...] = tuple(_TASKS)


def _env_class(name: str) -> type[MjxEnv]:
    if not isinstance(name, str) or name not in _TASKS:
        raise ValueError(f"unknown task {name!r}; expected one of {list(ALL_TASKS)}")
    module, cls = _TASKS[name].split(":")
    return getattr(importlib.import_module(module), cls)


def default_config(name: str) -> Any:
    """The task's default config (a frozen dataclass)."""
    return _env_class(name).default_config()


def make(name: str, **overrides: Any) -> MjxEnv:
    """Builds task `name` with its default config, fields replaced by `overrides`.

    Raises:
      ValueError: for an unknown task, an unknown config field or a value of the wrong type.
    """
    cls = _env_class(name)
    config = apply_overrides(cls.default_config(), overrides)
    return cls(config)
