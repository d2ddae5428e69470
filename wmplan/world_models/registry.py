"""Registry of wmplan world models: a sorted dict of name -> (class, preset function).

`make_world_model(kind, preset, **overrides)` builds one ("nav": the autoregressive CDiT of
CompACT Sec. G.1; "manip": the block-causal parallel predictor of Sec. G.2); `ALL_WORLD_MODELS`
lists the names and `PRESETS` the preset names (`tiny`: CPU tests, `small`: one GPU, `paper`:
CompACT Tab. 6 sizes). Overrides replace config fields, with names and types checked.

`for_tokenizer(kind, preset, tokenizer, action_dim, **overrides)` matches a world model to a
trained tokenizer (token count, vocabulary, FSQ levels) and to a dataset's action size, and
refuses overrides that contradict them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from wmplan.config import apply_overrides
from wmplan.world_models import manip, nav

WORLD_MODELS: dict[str, tuple[type, Callable[[str], Any]]] = dict(
    sorted(
        {
            "manip": (manip.ManipWorldModel, manip.preset),
            "nav": (nav.NavWorldModel, nav.preset),
        }.items()
    )
)

ALL_WORLD_MODELS: tuple[str, ...] = tuple(WORLD_MODELS)
PRESETS: tuple[str, ...] = ("tiny", "small", "paper")

WorldModel = nav.NavWorldModel | manip.ManipWorldModel


def make_config(kind: str, preset: str = "small", **overrides: Any) -> Any:
    """The config of world model `kind` at `preset` with `overrides` applied."""
    if kind not in WORLD_MODELS:
        raise ValueError(f"unknown world model {kind!r}; expected one of {list(ALL_WORLD_MODELS)}")
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {list(PRESETS)}")
    _, preset_fn = WORLD_MODELS[kind]
    return apply_overrides(preset_fn(preset), overrides)


def make_world_model(kind: str, preset: str = "small", **overrides: Any) -> WorldModel:
    """Builds world model `kind` ("manip" | "nav") from `preset` with `overrides`.

    Raises:
      ValueError: unknown kind, preset or field; a value of the wrong type; an invalid config.
    """
    config = make_config(kind, preset, **overrides)
    return WORLD_MODELS[kind][0](config)


def tokenizer_fields(kind: str, tokenizer: Any, action_dim: int) -> dict[str, Any]:
    """The config fields a world model of `kind` takes from a tokenizer and the action size."""
    fields = {
        "num_tokens": int(tokenizer.num_tokens),
        "vocab_size": int(tokenizer.vocab_size),
        "action_dim": int(action_dim),
    }
    names = {f.name for f in dataclasses.fields(make_config(kind, "tiny"))}
    if "levels" in names:
        fields["levels"] = tuple(int(v) for v in tokenizer.fsq.levels)
    return fields


def for_tokenizer(
    kind: str, preset: str, tokenizer: Any, action_dim: int, /, **overrides: Any
) -> WorldModel:
    """A world model whose token count, vocabulary (and FSQ levels) match `tokenizer`.

    Raises:
      ValueError: an override of num_tokens / vocab_size / levels / action_dim that disagrees
        with the tokenizer or the data (e.g. a 16-token model over an 8-token tokenizer).
    """
    fields = tokenizer_fields(kind, tokenizer, action_dim)
    for name, value in fields.items():
        if name in overrides:
            given = overrides[name]
            given = tuple(given) if isinstance(given, list | tuple) else given
            if given != value:
                raise ValueError(
                    f"{name}={given!r} disagrees with the tokenizer/data ({name}={value!r}); "
                    f"drop the override"
                )
    return make_world_model(kind, preset, **{**overrides, **fields})
