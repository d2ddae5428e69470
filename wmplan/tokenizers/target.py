"""Target tokenizer: a convolutional FSQ autoencoder with a 2-D grid of tokens.

This plays the role of CompACT's target tokenizer (E_psi, D_psi), a MaskGIT-VQGAN (Chang et
al. 2022; CompACT Sec. 3.2 and Sec. E): D_compact learns to generate this tokenizer's tokens,
and D_psi turns them into pixels. Architecture (taming/MaskGIT VQGAN style, no attention):

  u8 [B, H, W, 3] -> [-1, 1] -> conv3x3 -> per level: `num_res_blocks` ResBlocks (GroupNorm,
  SiLU, conv3x3) and a stride-2 conv (all but the last level) -> mid ResBlock -> GroupNorm,
  SiLU, conv1x1 to D = len(levels) channels -> FSQ -> codes f32 [B, g, g, D] -> mirror-image
  decoder with nearest x2 upsampling -> f32 [B, H, W, 3] in about [-1, 1].

The number of levels is log2(image_size / grid) + 1, so 64x64 images give an 8x8 grid (64
tokens, 3 downsamples) or a 16x16 grid (256 tokens, 2 downsamples, the default: the 256-token
target of CompACT's experiments). Tokens are the FSQ indices of the grid, flattened row-major.

FSQ levels. The default target levels are (8, 5, 5, 5) = 1,000 codes, not the compact
tokenizer's (8, 8, 8, 5, 5, 5) = 64,000: the MaskGIT-VQGAN it stands in for has a 1,024-entry
codebook (FSQ's recommended levels for ~2^10 are (8, 5, 5, 5)), and D_compact embeds and
predicts a softmax over this vocabulary at every one of the 256 target positions. With 64,000
classes its input embedding and output head would each hold 65M parameters at the paper's
width 1024 (CompACT's reported 775M total only adds up with a ~1k target vocabulary), and the
masked-token objective would be far harder to fit. `levels` is configurable.

Loss: L1 + L2 reconstruction plus a multi-scale Sobel-gradient L1 term (at 1, 1/2, 1/4
resolution). Pixel losses alone are minimised by blurry reconstructions; matching image
gradients penalises blur and misplaced edges directly (the gradient-difference loss of Mathieu
et al. 2016) and needs no downloaded weights, unlike LPIPS. There is no GAN term. Metrics report
PSNR on [0, 1] images and FSQ codebook usage of the batch.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from wmplan.tokenizers.fsq import FSQ, codebook_usage

_DTYPES = ("float32", "bfloat16")
PRESETS = ("tiny", "small", "paper")


# -- boundary checks and pixel conversions ----------------------------------------------------


def validate_images(images: Any, image_size: int) -> jax.Array:
    """Checks that `images` is u8 [B, image_size, image_size, 3]; returns it as a jax array.

    Raises:
      ValueError: naming `images`, the expected shape/dtype and what was passed.
    """
    expected = f"uint8 [B, {image_size}, {image_size}, 3]"
    dtype = getattr(images, "dtype", None)
    shape = getattr(images, "shape", None)
    if dtype is None or shape is None:
        raise ValueError(f"images must be an array {expected}; got {type(images).__name__}")
    if dtype != jnp.uint8:
        raise ValueError(f"images must be {expected}; got dtype {dtype} (convert to uint8)")
    if len(shape) != 4 or tuple(shape[1:]) != (image_size, image_size, 3):
        raise ValueError(f"images must be {expected}; got shape {tuple(shape)}")
    return jnp.asarray(images)


def validate_tokens(
    tokens: Any, num_tokens: int, name: str = "tokens", *, batched: bool = True
) -> jax.Array:
    """Checks that `tokens` is an integer array [B, num_tokens] (or [..., num_tokens] when not
    `batched`); returns it as i32.

    Raises:
      ValueError: naming `name`, the expected shape and what was passed.
    """
    expected = f"int32 [B, {num_tokens}]" if batched else f"int32 [..., {num_tokens}]"
    shape = getattr(tokens, "shape", None)
    dtype = getattr(tokens, "dtype", None)
    ndim_ok = shape is not None and (len(shape) == 2 if batched else len(shape) >= 1)
    if not ndim_ok or shape[-1] != num_tokens:
        raise ValueError(f"{name} must be {expected}; got shape {shape}")
    if not jnp.issubdtype(dtype, jnp.integer):
        raise ValueError(f"{name} must be {expected}; got dtype {dtype}")
    return jnp.asarray(tokens).astype(jnp.int32)


def to_signed(images: jax.Array) -> jax.Array:
    """u8 [..., 3] -> f32 in [-1, 1]."""
    return images.astype(jnp.float32) / 127.5 - 1.0


def to_uint8(images01: jax.Array) -> jax.Array:
    """f32 in [0, 1] -> u8 (rounded, clipped)."""
    return jnp.round(jnp.clip(images01, 0.0, 1.0) * 255.0).astype(jnp.uint8)


def psnr(a: jax.Array, b: jax.Array) -> jax.Array:
    """PSNR in dB of images in [0, 1]: f32 [B, H, W, C] x2 -> f32 [B] (MSE floored at 1e-10)."""
    mse = jnp.mean(jnp.square(a.astype(jnp.float32) - b.astype(jnp.float32)), axis=(1, 2, 3))
    return -10.0 * jnp.log10(jnp.maximum(mse, 1e-10))


def sobel(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Sobel slopes (per pixel) of f32 [B, H, W, C] with edge padding -> (gx, gy) same shape."""
    p = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")
    dx = p[:, :, 2:] - p[:, :, :-2]  # [B, H+2, W, C]
    dy = p[:, 2:] - p[:, :-2]  # [B, H, W+2, C]
    gx = (dx[:, :-2] + 2.0 * dx[:, 1:-1] + dx[:, 2:]) / 8.0
    gy = (dy[:, :, :-2] + 2.0 * dy[:, :, 1:-1] + dy[:, :, 2:]) / 8.0
    return gx, gy


def multiscale_edge_loss(pred: jax.Array, target: jax.Array, num_scales: int = 3) -> jax.Array:
    """Mean over scales of L1 between Sobel gradients; f32 [B, H, W, C] x2 -> f32 scalar.

    Scale s uses 2^s x 2^s average-pooled images (scales whose size would drop below 2 pixels
    are skipped).
    """
    total, count = 0.0, 0
    for _ in range(num_scales):  # static and small
        gp, gt = sobel(pred), sobel(target)
        total = total + jnp.mean(jnp.abs(gp[0] - gt[0])) + jnp.mean(jnp.abs(gp[1] - gt[1]))
        count += 1
        if pred.shape[1] < 4 or pred.shape[2] < 4:
            break
        pred = nn.avg_pool(pred, (2, 2), strides=(2, 2))
        target = nn.avg_pool(target, (2, 2), strides=(2, 2))
    return total / count


# -- config -------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TargetConfig:
    """Target tokenizer hyperparameters.

    Attributes:
      image_size: H = W of the images (must be grid * 2^k).
      grid: g; the tokenizer emits g * g tokens per image.
      levels: FSQ levels; vocab = prod(levels) (see module docstring for the default).
      base_channels: width of the first (full-resolution) level.
      channel_mult: per-level width multipliers, one per level (log2(image_size/grid) + 1 of
        them); None = (1, 2, 4, 4, ...).
      num_res_blocks: ResBlocks per level (encoder and decoder).
      l1_weight, l2_weight, edge_weight: loss weights; edge_scales: scales of the edge term.
      dtype: compute dtype of the convolutions, "float32" or "bfloat16" (FSQ is always f32).
    """

    image_size: int = 64
    grid: int = 16
    levels: tuple[int, ...] = (8, 5, 5, 5)
    base_channels: int = 64
    channel_mult: tuple[int, ...] | None = None
    num_res_blocks: int = 2
    l1_weight: float = 1.0
    l2_weight: float = 1.0
    edge_weight: float = 1.0
    edge_scales: int = 3
    dtype: str = "float32"

    def __post_init__(self):
        for name in ("image_size", "grid", "base_channels", "num_res_blocks", "edge_scales"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"TargetConfig.{name} must be a positive int; got {value!r}")
        factor = self.image_size // self.grid
        if self.image_size % self.grid or factor & (factor - 1):
            raise ValueError(
                f"TargetConfig.image_size={self.image_size} must be grid={self.grid} times a "
                f"power of two"
            )
        if self.channel_mult is not None and len(self.channel_mult) != self.num_downsamples + 1:
            raise ValueError(
                f"TargetConfig.channel_mult needs {self.num_downsamples + 1} entries (one per "
                f"level for {self.image_size} -> {self.grid}); got {self.channel_mult}"
            )
        if self.dtype not in _DTYPES:
            raise ValueError(f"TargetConfig.dtype must be one of {_DTYPES}; got {self.dtype!r}")
        FSQ(self.levels)  # validates levels

    @property
    def num_downsamples(self) -> int:
        return int(math.log2(self.image_size // self.grid))

    @property
    def channels(self) -> tuple[int, ...]:
        """Width of each level, full resolution first."""
        mult = self.channel_mult
        if mult is None:
            mult = tuple(min(2**i, 4) for i in range(self.num_downsamples + 1))
        return tuple(self.base_channels * m for m in mult)


def preset(name: str) -> TargetConfig:
    """`tiny` (CPU tests, 32x32 -> 8x8), `small` (one GPU, 64x64 -> 16x16), `paper` (256x256
    -> 16x16, MaskGIT-VQGAN widths: 128 x (1, 1, 2, 2, 4), 2 ResBlocks per level)."""
    if name == "tiny":
        return TargetConfig(image_size=32, grid=8, base_channels=16, num_res_blocks=1)
    if name == "small":
        return TargetConfig(image_size=64, grid=16, base_channels=64, num_res_blocks=2)
    if name == "paper":
        return TargetConfig(
            image_size=256,
            grid=16,
            base_channels=128,
            channel_mult=(1, 1, 2, 2, 4),
            num_res_blocks=2,
        )
    raise ValueError(f"unknown target tokenizer preset {name!r}; expected one of {PRESETS}")


# -- modules -----------------------------------------------------------------------------------


def _num_groups(channels: int) -> int:
    return max(g for g in range(1, 33) if channels % g == 0)


class ResBlock(nn.Module):
    """GroupNorm-SiLU-conv3x3 twice, plus a (1x1-projected) skip: [B, h, w, C] -> [B, h, w, out]."""

    channels: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        h = nn.GroupNorm(_num_groups(x.shape[-1]), dtype=self.dtype, name="norm1")(x)
        h = nn.Conv(self.channels, (3, 3), dtype=self.dtype, name="conv1")(nn.silu(h))
        h = nn.GroupNorm(_num_groups(self.channels), dtype=self.dtype, name="norm2")(h)
        h = nn.Conv(self.channels, (3, 3), dtype=self.dtype, name="conv2")(nn.silu(h))
        if x.shape[-1] != self.channels:
            x = nn.Conv(self.channels, (1, 1), dtype=self.dtype, name="skip")(x)
        return x + h


class ConvEncoder(nn.Module):
    """f32 [B, H, W, 3] in [-1, 1] -> unbounded latents f32 [B, H/2^k, W/2^k, out_channels]."""

    channels: tuple[int, ...]
    num_res_blocks: int
    out_channels: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = x.astype(self.dtype)
        x = nn.Conv(self.channels[0], (3, 3), dtype=self.dtype, name="conv_in")(x)
        for i, ch in enumerate(self.channels):
            for j in range(self.num_res_blocks):
                x = ResBlock(ch, self.dtype, name=f"level_{i}_res_{j}")(x)
            if i < len(self.channels) - 1:
                x = nn.Conv(ch, (3, 3), strides=(2, 2), dtype=self.dtype, name=f"down_{i}")(x)
        x = ResBlock(self.channels[-1], self.dtype, name="mid")(x)
        x = nn.GroupNorm(_num_groups(x.shape[-1]), dtype=self.dtype, name="norm_out")(x)
        return nn.Conv(self.out_channels, (1, 1), dtype=jnp.float32, name="conv_out")(nn.silu(x))


class ConvDecoder(nn.Module):
    """FSQ codes f32 [B, g, g, D] -> images f32 [B, g*2^k, g*2^k, 3] in about [-1, 1]."""

    channels: tuple[int, ...]
    num_res_blocks: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, codes: jax.Array) -> jax.Array:
        x = nn.Conv(self.channels[-1], (3, 3), dtype=self.dtype, name="conv_in")(
            codes.astype(self.dtype)
        )
        x = ResBlock(self.channels[-1], self.dtype, name="mid")(x)
        for i in reversed(range(len(self.channels))):
            for j in range(self.num_res_blocks):
                x = ResBlock(self.channels[i], self.dtype, name=f"level_{i}_res_{j}")(x)
            if i > 0:
                x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)  # nearest x2
                x = nn.Conv(self.channels[i - 1], (3, 3), dtype=self.dtype, name=f"up_{i}")(x)
        x = nn.GroupNorm(_num_groups(x.shape[-1]), dtype=self.dtype, name="norm_out")(x)
        return nn.Conv(3, (3, 3), dtype=jnp.float32, name="conv_out")(nn.silu(x)).astype(
            jnp.float32
        )


# -- tokenizer ---------------------------------------------------------------------------------


class TargetTokenizer:
    """Conv FSQ autoencoder with the common tokenizer interface (see DESIGN.md).

    Params: ``{"encoder": ..., "decoder": ...}``. Every method is a pure function of its
    arguments (jit them directly, e.g. ``jax.jit(tok.encode)``); the object only holds the
    config and the Flax modules.
    """

    def __init__(self, config: TargetConfig):
        self.config = config
        self.fsq = FSQ(config.levels)
        dtype = jnp.dtype(config.dtype)
        self.encoder = ConvEncoder(
            config.channels, config.num_res_blocks, self.fsq.num_channels, dtype
        )
        self.decoder = ConvDecoder(config.channels, config.num_res_blocks, dtype)

    # -- static facts --------------------------------------------------------------------
    @property
    def image_size(self) -> int:
        return self.config.image_size

    @property
    def grid(self) -> int:
        return self.config.grid

    @property
    def num_tokens(self) -> int:
        """N = grid^2 tokens per image."""
        return self.config.grid**2

    @property
    def vocab_size(self) -> int:
        """prod(levels); token ids are in [0, vocab_size)."""
        return self.fsq.codebook_size

    # -- interface -----------------------------------------------------------------------
    def init(self, key: jax.Array, sample_images: jax.Array) -> dict[str, Any]:
        """Random params; `sample_images` u8 [B, H, W, 3] fixes only the shapes."""
        images = validate_images(sample_images, self.image_size)
        k_enc, k_dec = jax.random.split(key)
        x = to_signed(images[:1])
        enc = self.encoder.init(k_enc, x)["params"]
        g, d = self.grid, self.fsq.num_channels
        dec = self.decoder.init(k_dec, jnp.zeros((1, g, g, d), jnp.float32))["params"]
        return {"encoder": enc, "decoder": dec}

    def encode_codes(self, params: dict[str, Any], images: jax.Array) -> jax.Array:
        """images u8 [B, H, W, 3] -> FSQ codes f32 [B, g, g, D] (straight-through gradient)."""
        images = validate_images(images, self.image_size)
        z = self.encoder.apply({"params": params["encoder"]}, to_signed(images))
        return self.fsq.quantize(z)

    def encode(self, params: dict[str, Any], images: jax.Array) -> jax.Array:
        """images u8 [B, H, W, 3] -> tokens i32 [B, g*g] in [0, vocab_size), row-major."""
        codes = self.encode_codes(params, images)
        return self.fsq.codes_to_indices(codes).reshape(codes.shape[0], self.num_tokens)

    def codes(self, tokens: jax.Array) -> jax.Array:
        """FSQ^-1: tokens int [..., N] (e.g. [B, N]) -> codes f32 [..., N, D]."""
        tokens = validate_tokens(tokens, self.num_tokens, batched=False)
        return self.fsq.indices_to_codes(tokens)

    def decode_codes(self, params: dict[str, Any], codes: jax.Array) -> jax.Array:
        """codes f32 [B, g, g, D] -> images f32 [B, H, W, 3] in [0, 1] (clipped)."""
        x = self.decoder.apply({"params": params["decoder"]}, codes)
        return jnp.clip((x + 1.0) / 2.0, 0.0, 1.0)

    def decode_float(
        self, params: dict[str, Any], tokens: jax.Array, key: jax.Array | None = None
    ) -> jax.Array:
        """tokens int [B, N] -> images f32 [B, H, W, 3] in [0, 1]. Deterministic: `key` unused."""
        del key
        codes = self.codes(validate_tokens(tokens, self.num_tokens))
        g = self.grid
        return self.decode_codes(params, codes.reshape(codes.shape[0], g, g, -1))

    def decode(
        self, params: dict[str, Any], tokens: jax.Array, key: jax.Array | None = None
    ) -> jax.Array:
        """tokens int [B, N] -> images u8 [B, H, W, 3]. Deterministic: `key` is unused."""
        return to_uint8(self.decode_float(params, tokens, key))

    def reconstruct(self, params: dict[str, Any], images: jax.Array) -> jax.Array:
        """encode then decode without the index round trip: u8 -> f32 [B, H, W, 3] in [0, 1]."""
        return self.decode_codes(params, self.encode_codes(params, images))

    def loss(
        self, params: dict[str, Any], batch: dict[str, jax.Array], key: jax.Array | None = None
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """Reconstruction loss of ``batch["image"]`` u8 [B, H, W, 3] (deterministic; key unused).

        Returns:
          (loss f32 scalar, metrics dict of f32 scalars: loss, l1, l2, edge, psnr (dB, on
          [0, 1] images), codebook_used_fraction, codebook_perplexity (exp entropy of the
          batch's token histogram)).
        """
        del key
        cfg = self.config
        images = validate_images(batch["image"], self.image_size)
        target = to_signed(images)
        z = self.encoder.apply({"params": params["encoder"]}, target)
        codes = self.fsq.quantize(z)
        recon = self.decoder.apply({"params": params["decoder"]}, codes)
        l1 = jnp.mean(jnp.abs(recon - target))
        l2 = jnp.mean(jnp.square(recon - target))
        edge = multiscale_edge_loss(recon, target, cfg.edge_scales)
        loss = cfg.l1_weight * l1 + cfg.l2_weight * l2 + cfg.edge_weight * edge
        usage = codebook_usage(self.fsq.codes_to_indices(codes), self.vocab_size)
        recon01 = jnp.clip((recon + 1.0) / 2.0, 0.0, 1.0)
        metrics = {
            "loss": loss,
            "l1": l1,
            "l2": l2,
            "edge": edge,
            "psnr": jnp.mean(psnr(recon01, images.astype(jnp.float32) / 255.0)),
            "codebook_used_fraction": usage["used_fraction"],
            "codebook_perplexity": usage["effective_count"],
        }
        return loss, metrics
