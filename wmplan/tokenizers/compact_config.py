"""Configuration of the CompACT tokenizer: `CompactConfig` (hyperparameters and their
validation), `preset` (the tiny / small / paper sizes) and the preset and dtype names.

The tokenizer and its architecture are documented in wmplan/tokenizers/compact.py, which
re-exports these names (`from wmplan.tokenizers.compact import CompactConfig, preset` works).
"""

from __future__ import annotations

import dataclasses

from wmplan.nn.layers import check_attention
from wmplan.tokenizers import target as target_lib
from wmplan.tokenizers.backbones import ViTConfig
from wmplan.tokenizers.fsq import FSQ
from wmplan.tokenizers.target import TargetConfig
from wmplan.world_models import maskgit

PRESETS = ("tiny", "small", "paper")
_DTYPES = ("float32", "bfloat16")
FEATURES = ("vit", "target")  # what E_compact's resampler reads (CompactConfig.features)


@dataclasses.dataclass(frozen=True)
class CompactConfig:
    """CompACT hyperparameters (Tab. 4 for the `paper` preset).

    Attributes:
      target: config of the target tokenizer whose tokens D_compact generates; fixes the
        image size, the number of target tokens M and the target vocabulary V.
      features: what the resampler reads. "vit": patch features of the ViT `encoder` (the
        paper's, with a frozen pretrained DINOv3 there). "target": the frozen target
        tokenizer's FSQ codes f32 [M, D_t] (its whole code grid, row-major, + a learned
        position embedding) in place of a ViT: the stage-1 tokenizer stands in for the
        pretrained backbone that cannot be downloaded here, and its codes hold what D_psi
        reconstructs from (docs/tokenizers.md).
      encoder: ViT config (its image_size must equal target.image_size; unused with
        features "target").
      backbone_path: optional local ``.npz``/``.msgpack`` ViT weights loaded by `init`
        (features "vit" only).
      num_tokens: N compact tokens per image (learnable queries of the resampler).
      levels: FSQ levels of the compact tokens (paper: (8, 8, 8, 5, 5, 5)).
      resampler_*: latent resampler depth / width / MLP width / heads (paper 5/768/3072/8).
      decoder_*: D_compact depth / width / MLP width / heads (paper 16/1024/4096/8).
      mask_ratio_cond: condition adaLN on the mask ratio (else a constant vector).
      qk_norm: RMS q/k norm in the MM-DiT attention (SD3).
      p_uncond: condition-dropout probability in training (classifier-free guidance).
      usage_weight: weight of the anti-collapse term ``1 - FSQ.usage_entropy(latents)``
        added to the loss. Not in the paper, whose resampler reads frozen DINOv3 features:
        with a ViT trained from scratch the encoder collapses to (nearly) constant tokens
        early in training unless every token position is pushed to spread the batch over
        the FSQ levels (docs/tokenizers.md). 0 disables it (the `paper` preset).
      mask_method: MaskGIT schedule for training ratios and decoding.
      decode_steps, temperature, choice_temperature, guidance: inference defaults (paper: 16
        steps; guidance None = conditional pass only, equivalent to scale 1).
      dtype: compute dtype of resampler and D_compact ("float32" | "bfloat16"); FSQ is f32.
      attention: "xla" (every backend) or "cudnn" (cuDNN fused attention on NVIDIA GPUs, for
        the resampler's and D_compact's attention; needs dtype "bfloat16"). Same parameters
        either way. D_compact attends over N + M tokens (272 at `small`), where a fused
        kernel avoids writing the [B, heads, N + M, N + M] scores (benchmarks/RESULTS.md).
    """

    target: TargetConfig = dataclasses.field(default_factory=TargetConfig)
    features: str = "vit"
    encoder: ViTConfig = dataclasses.field(default_factory=ViTConfig)
    backbone_path: str | None = None
    num_tokens: int = 16
    levels: tuple[int, ...] = (8, 8, 8, 5, 5, 5)
    resampler_depth: int = 5
    resampler_dim: int = 256
    resampler_mlp_dim: int = 1024
    resampler_heads: int = 8
    decoder_depth: int = 8
    decoder_dim: int = 384
    decoder_mlp_dim: int = 1536
    decoder_heads: int = 8
    mask_ratio_cond: bool = True
    qk_norm: bool = True
    p_uncond: float = 0.1
    usage_weight: float = 0.1
    mask_method: str = "cosine"
    decode_steps: int = 16
    temperature: float = 1.0
    choice_temperature: float = 4.5
    guidance: float | None = None
    dtype: str = "float32"
    attention: str = "xla"

    def __post_init__(self):
        ints = (
            "num_tokens",
            "resampler_depth",
            "resampler_dim",
            "resampler_mlp_dim",
            "resampler_heads",
            "decoder_depth",
            "decoder_dim",
            "decoder_mlp_dim",
            "decoder_heads",
            "decode_steps",
        )
        for name in ints:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"CompactConfig.{name} must be a positive int; got {value!r}")
        if self.encoder.image_size != self.target.image_size:
            raise ValueError(
                f"CompactConfig.encoder.image_size={self.encoder.image_size} must equal "
                f"target.image_size={self.target.image_size}"
            )
        if self.features not in FEATURES:
            raise ValueError(
                f"CompactConfig.features must be one of {FEATURES}; got {self.features!r}"
            )
        if self.features != "vit" and self.backbone_path is not None:
            raise ValueError(
                "CompactConfig.backbone_path loads ViT weights and needs features='vit'; "
                f"got features={self.features!r}"
            )
        for prefix in ("resampler", "decoder"):
            dim, heads = getattr(self, f"{prefix}_dim"), getattr(self, f"{prefix}_heads")
            if dim % heads:
                raise ValueError(f"CompactConfig.{prefix}_dim={dim} must be divisible by {heads}")
        if not self.usage_weight >= 0.0:
            raise ValueError(f"CompactConfig.usage_weight must be >= 0; got {self.usage_weight}")
        if not 0.0 <= self.p_uncond <= 1.0:
            raise ValueError(f"CompactConfig.p_uncond must be in [0, 1]; got {self.p_uncond}")
        maskgit.mask_schedule(0.0, self.mask_method)  # validates the name
        if self.dtype not in _DTYPES:
            raise ValueError(f"CompactConfig.dtype must be one of {_DTYPES}; got {self.dtype!r}")
        check_attention("CompactConfig", self.attention, self.dtype)
        FSQ(self.levels)

    @property
    def image_size(self) -> int:
        return self.target.image_size


def _sizes(resampler: tuple[int, ...], decoder: tuple[int, ...]) -> dict[str, int]:
    """(depth, dim, mlp_dim, heads) of the resampler and of D_compact -> config fields."""
    names = ("depth", "dim", "mlp_dim", "heads")
    return {
        **{f"resampler_{n}": v for n, v in zip(names, resampler, strict=True)},
        **{f"decoder_{n}": v for n, v in zip(names, decoder, strict=True)},
    }


def preset(name: str) -> CompactConfig:
    """`tiny` (CPU tests: 32x32, 8 tokens), `small` (one GPU: 64x64 nav images, 16 tokens,
    ViT/8 -> 64 patches), `paper` (Tab. 4: 256x256, ViT-B/16 frozen, resampler 5/768,
    D_compact 16/1024)."""
    if name == "tiny":
        vit = ViTConfig(image_size=32, patch_size=8, dim=32, depth=1, num_heads=2, mlp_dim=64)
        return CompactConfig(
            target=target_lib.preset("tiny"), encoder=vit, num_tokens=8, decode_steps=4,
            **_sizes((2, 32, 64, 2), (2, 32, 64, 2)),
        )  # fmt: skip
    if name == "small":
        vit = ViTConfig(image_size=64, patch_size=8, dim=256, depth=6, num_heads=4, mlp_dim=1024)
        return CompactConfig(
            target=target_lib.preset("small"), encoder=vit, num_tokens=16,
            **_sizes((5, 256, 1024, 8), (8, 384, 1536, 8)),
        )  # fmt: skip
    if name == "paper":
        # DINOv3 ViT-B uses patch 16 (DINOv2's /14 does not divide 256): a 16x16 patch grid.
        # The backbone is frozen as in the paper, which only makes sense with `backbone_path`.
        vit = ViTConfig(
            image_size=256, patch_size=16, dim=768, depth=12, num_heads=12, mlp_dim=3072,
            frozen=True,
        )  # fmt: skip
        return CompactConfig(
            target=target_lib.preset("paper"), encoder=vit, num_tokens=16, usage_weight=0.0,
            **_sizes((5, 768, 3072, 8), (16, 1024, 4096, 8)),
        )  # fmt: skip
    raise ValueError(f"unknown compact tokenizer preset {name!r}; expected one of {PRESETS}")
