"""Registry of wmplan image tokenizers: a sorted dict of name -> (class, preset function).

`make_tokenizer(kind, preset, **overrides)` builds one; `ALL_TOKENIZERS` lists the names
(sorted) and `PRESETS` the preset names (`tiny`: CPU tests, `small`: one GPU, `paper`: the
CompACT Tab. 4 sizes). Overrides replace config fields; a nested config (compact's `target`
and `encoder`) takes a config object or a dict of its own overrides. For the compact
tokenizer, `image_size` sets both the target tokenizer's and the ViT's image size, and
`dtype` both the compact modules' and the ViT's compute dtype, so a launcher can match the
dataset with one override.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from wmplan.config import apply_overrides
from wmplan.tokenizers import compact, target

# name -> (tokenizer class, preset(name) -> config)
TOKENIZERS: dict[str, tuple[type, Callable[[str], Any]]] = dict(
    sorted(
        {
            "compact": (compact.CompactTokenizer, compact.preset),
            "target": (target.TargetTokenizer, target.preset),
        }.items()
    )
)

ALL_TOKENIZERS: tuple[str, ...] = tuple(TOKENIZERS)
PRESETS: tuple[str, ...] = ("tiny", "small", "paper")

Tokenizer = compact.CompactTokenizer | target.TargetTokenizer


def make_config(kind: str, preset: str = "small", **overrides: Any) -> Any:
    """The config of tokenizer `kind` at `preset` with `overrides` applied (see module doc)."""
    if kind not in TOKENIZERS:
        raise ValueError(f"unknown tokenizer {kind!r}; expected one of {list(ALL_TOKENIZERS)}")
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {list(PRESETS)}")
    _, preset_fn = TOKENIZERS[kind]
    config = preset_fn(preset)
    if kind == "compact":
        overrides = dict(overrides)
        for key, nested in (("image_size", ("target", "encoder")), ("dtype", ("encoder",))):
            if key in overrides:
                for name in nested:
                    sub = overrides.get(name, {})
                    if dataclasses.is_dataclass(sub):
                        continue  # an explicit config object wins
                    overrides[name] = {key: overrides[key], **sub}
                if key == "image_size":
                    del overrides[key]
    return apply_overrides(config, overrides)


def make_tokenizer(kind: str, preset: str = "small", **overrides: Any) -> Tokenizer:
    """Builds tokenizer `kind` ("compact" | "target") from `preset` with `overrides`.

    Examples::

        make_tokenizer("target", "small", grid=8)
        make_tokenizer("compact", "tiny", image_size=16, target={"grid": 4})

    Raises:
      ValueError: unknown kind, preset or field; a value of the wrong type; an invalid config.
    """
    cls, _ = TOKENIZERS.get(kind, (None, None))
    config = make_config(kind, preset, **overrides)
    return cls(config)
