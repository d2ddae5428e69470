"""Configuration of the manipulation world model: `ManipConfig` (hyperparameters and their
validation), `preset` (the tiny / small / paper sizes) and the preset, head and dtype names.

The model and its architecture are documented in wmplan/world_models/manip.py (including the
parameter count of the `paper` preset against Tab. 6), which re-exports these names
(`from wmplan.world_models.manip import ManipConfig, preset` still works).
"""

from __future__ import annotations

import dataclasses
import numbers

from wmplan.nn.token_embed import check_token_embed
from wmplan.world_models import fsq_head, maskgit
from wmplan.world_models.action_scale import check_action_scale
from wmplan.world_models.fsq_head import HEADS as HEADS

PRESETS = ("tiny", "small", "paper")
_DTYPES = ("float32", "bfloat16")


@dataclasses.dataclass(frozen=True)
class ManipConfig:
    """Hyperparameters of the block-causal manipulation world model (Tab. 6 for `paper`).

    Attributes:
      num_tokens: N tokens per frame (CompACT: 8 or 16).
      vocab_size: V token ids per position (CompACT's FSQ (8, 8, 8, 5, 5, 5): 64,000); the
        mask id is V.
      levels: FSQ levels of the tokens (prod = V for the factorised head; the registry's
        `for_tokenizer` takes them from the tokenizer).
      context: tau context frames (paper 2).
      horizon: H, the most future frames predicted in one pass; the trained maximum (paper 14).
      action_dim: A (the `push` env: 2; `manipulator`: 5; RoboNet: 5).
      depth, dim, mlp_dim, heads: transformer blocks, width, MLP width, attention heads.
      head: output head, "full" (one V-way softmax, the paper's) or "factorized" (one
        softmax per FSQ channel, sum(levels) logits; see wmplan/world_models/fsq_head.py).
      decode_steps: MaskGIT steps of `predict` per window of up to H frames (paper 100).
      mask_method: MaskGIT schedule for training ratios and decoding.
      mask_per_frame: draw one training mask ratio per future frame (True) rather than one per
        example over all H N future tokens (see `ManipWorldModel.loss`).
      temperature, choice_temperature: sampling defaults of `predict` (traced).
      dtype: compute dtype of the transformer ("float32" | "bfloat16"); logits are float32.
      token_embed: input embedding of the token ids, "table" (one row per id) or "digits"
        (the sum of one row per FSQ channel level; prod(levels) = V; wmplan/nn/token_embed.py).
      action_scale: A positive floats the actions are divided by before their embedding (about
        [-1, 1] whatever the units); None: raw. `train_world_model` sets it from the dataset's
        action bounds unless the run's overrides give one (wmplan/world_models/action_scale.py).
    """

    num_tokens: int = 16
    vocab_size: int = 64_000
    levels: tuple[int, ...] = (8, 8, 8, 5, 5, 5)
    context: int = 2
    horizon: int = 14
    action_dim: int = 2
    depth: int = 6
    dim: int = 384
    mlp_dim: int = 1536
    heads: int = 6
    head: str = "full"
    decode_steps: int = 32
    mask_method: str = "cosine"
    mask_per_frame: bool = True
    temperature: float = 1.0
    choice_temperature: float = 4.5
    dtype: str = "float32"
    token_embed: str = "table"
    action_scale: tuple[float, ...] | None = None

    def __post_init__(self):
        ints = (
            "num_tokens", "vocab_size", "context", "horizon", "action_dim", "depth", "dim",
            "mlp_dim", "heads", "decode_steps",
        )  # fmt: skip
        for name in ints:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise ValueError(f"ManipConfig.{name} must be a positive int; got {value!r}")
        if self.dim % self.heads:
            raise ValueError(
                f"ManipConfig.dim={self.dim} must be divisible by ManipConfig.heads={self.heads}"
            )
        levels = fsq_head.check_config("ManipConfig", self.head, self.levels, self.vocab_size)
        object.__setattr__(self, "levels", levels)
        check_token_embed("ManipConfig", self.token_embed, self.levels, self.vocab_size)
        if self.mask_method not in maskgit.SCHEDULES:
            raise ValueError(
                f"ManipConfig.mask_method must be one of {maskgit.SCHEDULES}; "
                f"got {self.mask_method!r}"
            )
        if not isinstance(self.mask_per_frame, bool):
            raise ValueError(
                f"ManipConfig.mask_per_frame must be a bool; got {self.mask_per_frame!r}"
            )
        for name in ("temperature", "choice_temperature"):
            value = getattr(self, name)
            if not isinstance(value, numbers.Real) or not value >= 0:
                raise ValueError(f"ManipConfig.{name} must be a real >= 0; got {value!r}")
        if self.dtype not in _DTYPES:
            raise ValueError(f"ManipConfig.dtype must be one of {_DTYPES}; got {self.dtype!r}")
        scale = check_action_scale("ManipConfig", self.action_scale, self.action_dim)
        object.__setattr__(self, "action_scale", scale)


def preset(name: str) -> ManipConfig:
    """`tiny` (CPU tests: depth 2, width 64, H 4, N 8 like the tiny CompACT), `small` (one GPU,
    minutes: depth 6, width 384, H 14, N 16), `paper` (Tab. 6: depth 16, width 1024, MLP 4096,
    16 heads, H 14, 100 decoding steps). All use V = 64,000 (FSQ (8, 8, 8, 5, 5, 5)), the
    full head and A = 2 (`push`); match them to the tokenizer and env with
    `dataclasses.replace` (e.g. ``levels=(4, 4), vocab_size=16, head="factorized"``)."""
    if name == "tiny":
        return ManipConfig(
            num_tokens=8, horizon=4, depth=2, dim=64, mlp_dim=128, heads=4, decode_steps=4
        )
    if name == "small":
        return ManipConfig(depth=6, dim=384, mlp_dim=1536, heads=6, decode_steps=32)
    if name == "paper":
        return ManipConfig(depth=16, dim=1024, mlp_dim=4096, heads=16, decode_steps=100)
    raise ValueError(f"unknown manipulation world model preset {name!r}; expected one of {PRESETS}")
