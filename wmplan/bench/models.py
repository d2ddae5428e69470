"""The models the latency suite times: tokenizers and nav world models with random weights.

World-model sizes are the registry's presets plus `scaled`, the 750M-class model of CompACT
Sec. K (depth 24, width 1024; 16 heads of 64 and MLP 4096 as in the other presets), built
with registry overrides of the `paper` preset; its tokenizers are the paper's (256x256).

Tokenizers for a token count (`tokenizer_spec`): 8 / 16 tokens use the CompACT tokenizer
(`num_tokens` override; FSQ 8,8,8,5,5,5 = 64,000 ids); 64 / 256 the target tokenizer (FSQ
8,5,5,5 = 1,000 ids) with `grid` = sqrt(tokens): at the `small` preset's 64x64 images grid 8
for 64 tokens (one more downsampling level than the preset's grid 16) and the preset's own
grid 16 for 256. Where a preset fixes `channel_mult` (`paper`: 5 levels for 256 -> 16), a
grid needing more levels repeats the last multiplier (grid 8 at 256x256: (1, 1, 2, 2, 4, 4)).

Weights are N(0, 0.02^2) drawn on the host (`random_params`): no init program compiles
(seconds even at the paper sizes), and the world model's adaLN-Zero gates and zero-initialised
head are non-zero, so every layer does real work. Speed does not depend on the values.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wmplan.tokenizers import registry as tok_registry
from wmplan.world_models import registry as wm_registry

COMPACT_MAX_TOKENS = 16  # 8 / 16: CompACT tokens; more: a target tokenizer's grid
ACTION_DIM = 3  # nav: (dx, dy, dyaw)

# world-model size -> (registry preset, NavConfig overrides, default tokenizer preset)
WM_SIZES: dict[str, tuple[str, dict[str, Any], str]] = {
    "tiny": ("tiny", {}, "tiny"),
    "small": ("small", {}, "small"),
    "paper": ("paper", {}, "paper"),
    "scaled": ("paper", {"depth": 24, "dim": 1024, "heads": 16, "mlp_dim": 4096}, "paper"),
}


def tokenizer_spec(preset: str, tokens: int, dtype: str) -> tuple[str, dict]:
    """(kind, overrides) of the tokenizer with `tokens` tokens per image at `preset`."""
    if tokens <= COMPACT_MAX_TOKENS:
        return "compact", {"num_tokens": tokens, "dtype": dtype}
    grid = math.isqrt(tokens)
    if grid * grid != tokens:
        raise ValueError(f"tokens {tokens}: target tokens must be a square grid (64, 256)")
    base = tok_registry.make_config("target", preset)
    overrides: dict[str, Any] = {"grid": grid, "dtype": dtype}
    factor = base.image_size // grid
    if base.channel_mult is not None and factor >= 1 and factor & (factor - 1) == 0:
        levels = factor.bit_length()  # log2(image_size / grid) + 1
        mult = tuple(base.channel_mult[:levels])
        overrides["channel_mult"] = mult + (mult[-1],) * (levels - len(mult))
    return "target", overrides


def n_params(tree: Any) -> int:
    return int(sum(math.prod(x.shape) for x in jax.tree.leaves(tree)))


def random_params(init, seed: int, *args, scale: float = 0.02):
    """N(0, scale^2) arrays of the shapes `init(*args)` returns, drawn on the host."""
    rng = np.random.default_rng(seed)

    def leaf(s):
        if not jnp.issubdtype(s.dtype, jnp.floating):
            return jnp.zeros(s.shape, s.dtype)
        return jnp.asarray((scale * rng.standard_normal(s.shape, np.float32)).astype(s.dtype))

    return jax.tree.map(leaf, jax.eval_shape(init, *args))


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """What to build: world-model size, tokens per frame, head, compute dtype, unmasking
    steps (None: N // 2, capped at `steps_cap`) and the tokenizer preset (None: the size's)."""

    size: str = "small"
    tokens: int = 16
    head: str = "full"
    dtype: str = "float32"
    wm_steps: int | None = None
    steps_cap: int | None = 16
    tokenizer_preset: str | None = None
    attention: str = "xla"  # the world model's NavConfig.attention ("xla" | "cudnn")

    def __post_init__(self):
        if self.size not in WM_SIZES:
            raise ValueError(f"size must be one of {list(WM_SIZES)}; got {self.size!r}")

    @property
    def tok_preset(self) -> str:
        return self.tokenizer_preset or WM_SIZES[self.size][2]

    def world_model_overrides(self) -> dict[str, Any]:
        """NavConfig overrides: the size's, head, dtype, attention and the unmasking steps."""
        overrides = {**WM_SIZES[self.size][1], "head": self.head, "dtype": self.dtype}
        overrides["attention"] = self.attention
        if self.wm_steps is not None:
            overrides["decode_steps"] = self.wm_steps
        elif self.steps_cap is not None and self.tokens // 2 > self.steps_cap:
            overrides["decode_steps"] = self.steps_cap  # as NavExperiment.max_wm_decode_steps
        return overrides


@dataclasses.dataclass
class Models:
    """A built tokenizer and world model (random weights) of a `ModelSpec`."""

    spec: ModelSpec
    kind: str  # tokenizer kind: "compact" | "target"
    tok: Any
    tok_params: Any
    wm: Any
    wm_params: Any
    label: str | None = None  # e.g. a trained run's directory (else the size names it)

    def facts(self) -> dict[str, Any]:
        """JSON facts of the models (sizes, vocabulary, steps, parameter counts)."""
        wm_cfg = self.wm.config
        return {
            "size": self.label or self.spec.size,
            "wm_preset": WM_SIZES[self.spec.size][0],
            "tokenizer_preset": self.spec.tok_preset,
            "tokenizer": self.kind,
            "tokens": self.spec.tokens,
            "vocab_size": int(self.tok.vocab_size),
            "image_size": int(self.tok.image_size),
            "head": wm_cfg.head,
            "dtype": wm_cfg.dtype,
            "attention": wm_cfg.attention,
            "depth": wm_cfg.depth,
            "dim": wm_cfg.dim,
            "heads": wm_cfg.heads,
            "mlp_dim": wm_cfg.mlp_dim,
            "wm_decode_steps": int(wm_cfg.num_decode_steps),
            "tok_decode_steps": getattr(self.tok.config, "decode_steps", None),  # None: 1 pass
            "wm_params": n_params(self.wm_params),
            "tok_params": n_params(self.tok_params),
        }


def build_tokenizer(spec: ModelSpec):
    """(kind, tokenizer object) of `spec` (no parameters)."""
    kind, overrides = tokenizer_spec(spec.tok_preset, spec.tokens, spec.dtype)
    return kind, tok_registry.make_tokenizer(kind, spec.tok_preset, **overrides)


def build_world_model(spec: ModelSpec, tok: Any):
    """The nav world model of `spec` matched to `tok` (no parameters)."""
    preset = WM_SIZES[spec.size][0]
    return wm_registry.for_tokenizer("nav", preset, tok, ACTION_DIM, **spec.world_model_overrides())


def build(spec: ModelSpec, seed: int = 0, like: Models | None = None) -> Models:
    """Tokenizer and world model of `spec` with random weights (module docstring); with
    `like` (models of the same shapes, e.g. another compute dtype) its weights are reused."""
    kind, tok = build_tokenizer(spec)
    wm = build_world_model(spec, tok)
    if like is not None:
        return Models(spec, kind, tok, like.tok_params, wm, like.wm_params)
    images = jax.ShapeDtypeStruct((1, tok.image_size, tok.image_size, 3), jnp.uint8)
    tok_params = random_params(tok.init, seed, jax.random.key(seed), images)
    wm_params = random_params(wm.init, seed + 1, jax.random.key(seed))
    return Models(spec, kind, tok, tok_params, wm, wm_params)
