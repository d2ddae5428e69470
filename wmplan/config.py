"""Config overrides shared by every registry (tasks, tokenizers, world models).

`apply_overrides(config, overrides)` replaces fields of a frozen dataclass config by name,
refusing unknown names and values of the wrong type with an error that names the field;
`parse_key_values` reads them from command-line ``KEY=VALUE`` items.
"""

from __future__ import annotations

import ast
import dataclasses
from collections.abc import Mapping
from typing import Any


def parse_key_values(items: list[str], flag: str = "--set") -> dict[str, Any]:
    """["features=target", "usage_weight=0.2"] -> {"features": "target", "usage_weight": 0.2}:
    a value is the Python literal it spells (true / false in any case: bools), else a string.

    Raises:
      ValueError: an item without "=" or without a key, naming `flag`.
    """
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"{flag} expects KEY=VALUE items; got {item!r}")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = {"true": True, "false": False}.get(text.lower(), text)
        out[key.strip()] = value
    return out


def _check_type(owner: str, key: str, current: Any, value: Any) -> Any:
    if current is None or value is None:
        return value
    if isinstance(current, bool):
        ok = isinstance(value, bool)
    elif isinstance(current, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(current, float):
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif isinstance(current, tuple):
        ok = isinstance(value, tuple | list)
        value = tuple(value) if ok else value
    else:
        ok = isinstance(value, type(current))
    if not ok:
        raise ValueError(f"{owner}.{key} expects {type(current).__name__}; got {value!r}")
    return value


def apply_overrides(config: Any, overrides: Mapping[str, Any]) -> Any:
    """`config` (a frozen dataclass) with `overrides` applied, checking names and types.

    A dataclass-valued field takes a dataclass of the same type or a dict of overrides of it.

    The config's own checks run on the result: `__post_init__` through `dataclasses.replace`,
    and a `validate()` method if it has one.

    Raises:
      ValueError: naming an unknown field or one whose value has the wrong type (or any error
        of the config's own validation).
    """
    owner = type(config).__name__
    fields = {f.name for f in dataclasses.fields(config)}
    changes = {}
    for key, value in overrides.items():
        if key not in fields:
            raise ValueError(
                f"unknown config field {key!r} of {owner}; expected one of {sorted(fields)}"
            )
        current = getattr(config, key)
        if dataclasses.is_dataclass(current) and isinstance(value, Mapping):
            value = apply_overrides(current, value)
        else:
            value = _check_type(owner, key, current, value)
        changes[key] = value
    config = dataclasses.replace(config, **changes)
    validate = getattr(config, "validate", None)  # configs that check themselves on request
    if callable(validate):
        validate()
    return config
