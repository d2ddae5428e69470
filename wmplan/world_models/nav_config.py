"""Configuration of the navigation world model: `NavConfig` (hyperparameters and their
validation), `preset` (the tiny / small / paper sizes) and the preset, head and dtype names.

The model and its architecture are documented in wmplan/world_models/nav.py, which
re-exports these names (`from wmplan.world_models.nav import NavConfig, preset` still works).
"""

from __future__ import annotations

import dataclasses
import numbers
from typing import Any

from wmplan.nn.layers import check_attention
from wmplan.nn.token_embed import check_token_embed
from wmplan.world_models import fsq_head, maskgit
from wmplan.world_models.action_scale import check_action_scale
from wmplan.world_models.fsq_head import HEADS as HEADS

PRESETS = ("tiny", "small", "paper")
_DTYPES = ("float32", "bfloat16")


@dataclasses.dataclass(frozen=True)
class NavConfig:
    """Hyperparameters of the navigation world model (defaults: the `small` sizes).

    Attributes:
      num_tokens: N tokens per frame (CompACT: 8 or 16).
      vocab_size: V token ids; the mask id is V.
      levels: FSQ levels of the tokens (prod = V for the factorised head).
      context: tau history frames (paper: 4).
      action_dim: A (nav: 3 = dx, dy, dyaw).
      depth, dim, mlp_dim, heads: transformer sizes (paper, Tab. 6: 12 / 768 / 3072 / 12).
      head: "full" (V-way softmax) or "factorized" (one softmax per FSQ channel).
      history_mask_prob: training: probability that an example's history is masked at all.
      history_mask_max_ratio: training: per-frame mask ratios are drawn from U[0, this).
      history_mask_infer: inference: probability of masking each history token (paper 0.2).
      mask_method: MaskGIT schedule of training ratios and decoding.
      decode_steps: unmasking steps; None = N // 2 (the paper's 8 for 16 tokens, 4 for 8),
        see `num_decode_steps`.
      temperature, choice_temperature: decoding defaults (see `maskgit.decode`).
      dtype: compute dtype "float32" | "bfloat16" (parameters and logits stay float32).
      attention: "xla" (every backend) or "cudnn" (cuDNN fused attention on NVIDIA GPUs, for
        the self- and cross-attention; needs dtype "bfloat16"). Same parameters either way.
        On an H100 "cudnn" made plans 12-25 % slower (docs/world_models.md).
      last_frame_hint: add to each future token's input a projection (zero-initialised) of
        the embedding of the same position's token in the last history frame (as masked),
        so that "this token stays as it was" is a direct path instead of one learned through
        cross-attention. Not in the paper (docs/world_models.md says why and what it does).
      token_embed: input embedding of the token ids, "table" (one row per id) or "digits"
        (the sum of one row per FSQ channel level; prod(levels) = V; wmplan/nn/token_embed.py).
      action_scale: A positive floats the action is divided by before its embedding, so the
        network sees each channel in about [-1, 1] whatever its units; None: the raw action.
        `train_world_model` sets it from the dataset's action bounds unless the run's
        overrides give one (wmplan/world_models/action_scale.py).
    """

    num_tokens: int = 16
    vocab_size: int = 64_000
    levels: tuple[int, ...] = (8, 8, 8, 5, 5, 5)
    context: int = 4
    action_dim: int = 3
    depth: int = 6
    dim: int = 384
    mlp_dim: int = 1536
    heads: int = 6
    head: str = "full"
    history_mask_prob: float = 1.0
    history_mask_max_ratio: float = 0.5
    history_mask_infer: float = 0.2
    mask_method: str = "cosine"
    decode_steps: int | None = None
    temperature: float = 1.0
    choice_temperature: float = 4.5
    dtype: str = "float32"
    attention: str = "xla"
    last_frame_hint: bool = False
    token_embed: str = "table"
    action_scale: tuple[float, ...] | None = None

    def __post_init__(self):
        ints = ("num_tokens", "vocab_size", "context", "action_dim", "depth", "dim", "mlp_dim")
        for name in (*ints, "heads"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise ValueError(f"NavConfig.{name} must be a positive int; got {value!r}")
        if self.vocab_size < 2:
            raise ValueError(f"NavConfig.vocab_size must be >= 2; got {self.vocab_size}")
        if self.dim % self.heads:
            raise ValueError(
                f"NavConfig.dim={self.dim} must be divisible by NavConfig.heads={self.heads}"
            )
        levels = fsq_head.check_config("NavConfig", self.head, self.levels, self.vocab_size)
        object.__setattr__(self, "levels", levels)
        check_token_embed("NavConfig", self.token_embed, self.levels, self.vocab_size)
        for name, hi_closed in (
            ("history_mask_prob", True),
            ("history_mask_max_ratio", True),
            ("history_mask_infer", False),
        ):
            value = getattr(self, name)
            ok = isinstance(value, numbers.Real) and (
                0.0 <= value <= 1.0 if hi_closed else 0.0 <= value < 1.0
            )
            if not ok:
                bounds = "[0, 1]" if hi_closed else "[0, 1)"
                raise ValueError(f"NavConfig.{name} must be a float in {bounds}; got {value!r}")
        try:
            maskgit.mask_schedule(0.0, self.mask_method)
        except ValueError as e:
            raise ValueError(f"NavConfig.mask_method: {e}") from None
        steps = self.decode_steps
        if steps is not None and (
            isinstance(steps, bool) or not isinstance(steps, numbers.Integral) or steps < 1
        ):
            raise ValueError(f"NavConfig.decode_steps must be None or an int >= 1; got {steps!r}")
        for name in ("temperature", "choice_temperature"):
            value = getattr(self, name)
            if not isinstance(value, numbers.Real) or value < 0:
                raise ValueError(f"NavConfig.{name} must be a float >= 0; got {value!r}")
        if self.dtype not in _DTYPES:
            raise ValueError(f"NavConfig.dtype must be one of {_DTYPES}; got {self.dtype!r}")
        check_attention("NavConfig", self.attention, self.dtype)
        if not isinstance(self.last_frame_hint, bool):
            raise ValueError(
                f"NavConfig.last_frame_hint must be a bool; got {self.last_frame_hint!r}"
            )

        scale = check_action_scale("NavConfig", self.action_scale, self.action_dim)
        object.__setattr__(self, "action_scale", scale)

    @property
    def num_decode_steps(self) -> int:
        """`decode_steps`, or N // 2 (>= 1) when None: CompACT uses 8 for 16 tokens, 4 for 8."""
        return self.decode_steps if self.decode_steps is not None else max(1, self.num_tokens // 2)


def preset(name: str, **overrides: Any) -> NavConfig:
    """`tiny` (CPU tests: depth 2, width 32, N = 8), `small` (one GPU, minutes: depth 6,
    width 384, N = 16), `paper` (Tab. 6: depth 12, width 768, MLP 3072, 12 heads, N = 16).
    All use V = 64,000 (FSQ (8, 8, 8, 5, 5, 5)) unless `overrides` (NavConfig fields) say
    otherwise, e.g. ``preset("tiny", levels=(4, 4), vocab_size=16)``."""
    sizes = {
        "tiny": dict(num_tokens=8, depth=2, dim=32, mlp_dim=64, heads=2),
        "small": dict(num_tokens=16, depth=6, dim=384, mlp_dim=1536, heads=6),
        "paper": dict(num_tokens=16, depth=12, dim=768, mlp_dim=3072, heads=12),
    }
    if name not in sizes:
        raise ValueError(f"unknown nav world model preset {name!r}; expected one of {PRESETS}")
    return NavConfig(**{**sizes[name], **overrides})
