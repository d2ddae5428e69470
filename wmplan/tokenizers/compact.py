"""CompACT: a compact discrete tokenizer of 8-16 FSQ tokens per image (CompACT Sec. 3.2, Sec. E,
Tab. 3/4, supplementary Fig. 2).

  E_compact:  u8 [B, H, W, 3] -> ViT patch features [B, P, C_vit] (`backbones.ViT`; frozen
              DINOv3-B in the paper) -> latent resampler: N learnable queries, 5 DETR/Perceiver
              decoder blocks (self-attention among queries, cross-attention to the patch
              features, MLP), projection to D = len(levels) = 6 channels -> FSQ
              (8, 8, 8, 5, 5, 5) -> tokens i32 [B, N] (N = 8 or 16).
  D_compact:  a masked generative MM-DiT (Esser et al. 2024, SD3; `nn.MMDiTBlock`) with two
              streams: the compact tokens z (FSQ codes through a linear embedding + position
              embedding) and the masked target tokens z^psi (embedding over the target vocab
              plus one mask id, + position embedding). Each stream has its own adaLN/QKV/output
              projection/MLP weights; joint self-attention over the concatenated sequence fuses
              them. adaLN is conditioned on the embedded mask ratio (the fraction of mask ids in
              the target stream, so inference needs no extra input). Head: logits over the
              target vocabulary for the target stream.
  D_psi:      the target tokenizer's decoder (`target.TargetTokenizer`), frozen.

Training (Sec. E, "Masked generative modeling"; MaskGIT, Chang et al. 2022): mask ratio from
the cosine schedule, cross-entropy on masked target tokens, and condition dropout (the compact
stream replaced by a learned null embedding with probability `p_uncond`) for classifier-free
guidance. Inference: 16 MaskGIT steps from a fully masked target sequence
(`world_models.maskgit.decode`), optional guidance with the conditional and unconditional
passes batched together, then D_psi turns the target tokens into pixels.

Params are one tree ``{"compact": {"encoder": {"backbone", "resampler"}, "decoder"},
"target": <TargetTokenizer params>}``: a compact checkpoint is self-contained for decoding.
Only ``params["compact"]`` is trained; `trainable_mask` says which leaves the optimizer may
update (not the target, not a frozen backbone).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from wmplan.nn.layers import AdaLNModulation, CrossAttentionBlock, MMDiTBlock, TimestepEmbedder
from wmplan.tokenizers import target as target_lib
from wmplan.tokenizers.backbones import ViT, ViTConfig, load_pretrained_vit, vit_from_config
from wmplan.tokenizers.fsq import FSQ, codebook_usage
from wmplan.tokenizers.target import TargetConfig, TargetTokenizer
from wmplan.world_models import maskgit

PRESETS = ("tiny", "small", "paper")
_DTYPES = ("float32", "bfloat16")
_init = nn.initializers.normal(stddev=0.02)


@dataclasses.dataclass(frozen=True)
class CompactConfig:
    """CompACT hyperparameters (Tab. 4 for the `paper` preset).

    Attributes:
      target: config of the target tokenizer whose tokens D_compact generates; fixes the
        image size, the number of target tokens M and the target vocabulary V.
      encoder: ViT config (its image_size must equal target.image_size).
      backbone_path: optional local ``.npz``/``.msgpack`` ViT weights loaded by `init`.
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
    """

    target: TargetConfig = dataclasses.field(default_factory=TargetConfig)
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


# -- modules -----------------------------------------------------------------------------------


class LatentResampler(nn.Module):
    """N learnable queries cross-attending to patch features (DETR / Perceiver decoder).

    features [B, P, C_in] -> unbounded latents f32 [B, N, num_channels] (FSQ is applied by the
    caller, in float32).
    """

    num_tokens: int
    dim: int
    depth: int
    num_heads: int
    mlp_dim: int
    num_channels: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, features: jax.Array) -> jax.Array:
        memory = nn.Dense(self.dim, dtype=self.dtype, name="input_proj")(features)
        queries = self.param("queries", _init, (self.num_tokens, self.dim), jnp.float32)
        x = jnp.broadcast_to(queries.astype(self.dtype), (features.shape[0], *queries.shape))
        for i in range(self.depth):
            x = CrossAttentionBlock(
                self.num_heads, self.mlp_dim, dtype=self.dtype, name=f"block_{i}"
            )(x, memory)
        x = nn.LayerNorm(dtype=self.dtype, name="norm_out")(x)
        return nn.Dense(self.num_channels, dtype=jnp.float32, name="to_codes")(
            x.astype(jnp.float32)
        )


class CompactEncoder(nn.Module):
    """E_compact: images f32 [B, H, W, 3] in [0, 1] -> unbounded latents f32 [B, N, D]."""

    backbone: ViT
    resampler: LatentResampler

    def __call__(self, images01: jax.Array) -> jax.Array:
        return self.resampler(self.backbone(images01))


class CompactDecoder(nn.Module):
    """D_compact, the two-stream masked MM-DiT.

    (codes f32 [B, N, D], target_inputs i32 [B, M] with mask id V, drop bool [B]) -> target
    logits f32 [B, M, V]. `drop` replaces the compact stream by the learned null embedding.
    """

    num_tokens: int
    num_target_tokens: int
    target_vocab: int
    dim: int
    depth: int
    num_heads: int
    mlp_dim: int
    mask_ratio_cond: bool = True
    qk_norm: bool = True
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, codes: jax.Array, target_inputs: jax.Array, drop: jax.Array) -> jax.Array:
        n, m, dim = self.num_tokens, self.num_target_tokens, self.dim
        z = nn.Dense(dim, dtype=self.dtype, name="compact_embed")(codes.astype(self.dtype))
        z = z + self.param("compact_pos", _init, (n, dim), jnp.float32).astype(self.dtype)
        null = self.param("null_compact", _init, (n, dim), jnp.float32).astype(self.dtype)
        z = jnp.where(drop[:, None, None], null[None], z)  # [B, N, C]

        x = nn.Embed(
            self.target_vocab + 1, dim, embedding_init=_init, dtype=self.dtype, name="target_embed"
        )(target_inputs)
        x = x + self.param("target_pos", _init, (m, dim), jnp.float32).astype(self.dtype)

        if self.mask_ratio_cond:
            ratio = jnp.mean((target_inputs == self.target_vocab).astype(jnp.float32), axis=-1)
            cond = TimestepEmbedder(dim, dtype=self.dtype, name="ratio_embed")(ratio)
        else:
            cond = jnp.zeros((codes.shape[0], dim), self.dtype)
        for i in range(self.depth):
            z, x = MMDiTBlock(
                self.num_heads,
                self.mlp_dim,
                a_pre_only=i == self.depth - 1,
                qk_norm=self.qk_norm,
                dtype=self.dtype,
                name=f"block_{i}",
            )(z, x, cond)

        shift, scale = AdaLNModulation(2, dim, self.dtype, name="final_mod")(cond)
        x = nn.LayerNorm(use_scale=False, use_bias=False, dtype=self.dtype, name="norm_out")(x)
        x = x * (1.0 + scale) + shift
        logits = nn.Dense(
            self.target_vocab, dtype=self.dtype, kernel_init=nn.initializers.zeros, name="head"
        )(x)
        return logits.astype(jnp.float32)


# -- tokenizer ---------------------------------------------------------------------------------


class CompactTokenizer:
    """CompACT with the common tokenizer interface (see DESIGN.md and the module docstring).

    Usage::

        tok = make_tokenizer("compact", "small")
        params = tok.init(key, images, target_params=trained_target_params)
        tokens = jax.jit(tok.encode)(params, images)                       # i32 [B, N]
        decode = jax.jit(tok.decode, static_argnames=("steps",))
        recon = decode(params, tokens, key, steps=16, guidance=2.0)        # u8 [B, H, W, 3]

    `guidance` is traced (a sweep does not recompile); `guidance=None` (static) skips the
    unconditional pass. `steps` is static (the loop length).
    """

    def __init__(self, config: CompactConfig):
        self.config = config
        self.target = TargetTokenizer(config.target)
        self.fsq = FSQ(config.levels)
        dtype = jnp.dtype(config.dtype)
        self.encoder = CompactEncoder(
            backbone=vit_from_config(config.encoder),
            resampler=LatentResampler(
                num_tokens=config.num_tokens,
                dim=config.resampler_dim,
                depth=config.resampler_depth,
                num_heads=config.resampler_heads,
                mlp_dim=config.resampler_mlp_dim,
                num_channels=self.fsq.num_channels,
                dtype=dtype,
            ),
        )
        self.decoder = CompactDecoder(
            num_tokens=config.num_tokens,
            num_target_tokens=self.target.num_tokens,
            target_vocab=self.target.vocab_size,
            dim=config.decoder_dim,
            depth=config.decoder_depth,
            num_heads=config.decoder_heads,
            mlp_dim=config.decoder_mlp_dim,
            mask_ratio_cond=config.mask_ratio_cond,
            qk_norm=config.qk_norm,
            dtype=dtype,
        )

    # -- static facts --------------------------------------------------------------------
    @property
    def image_size(self) -> int:
        return self.config.image_size

    @property
    def num_tokens(self) -> int:
        """N compact tokens per image."""
        return self.config.num_tokens

    @property
    def vocab_size(self) -> int:
        """Compact vocabulary prod(levels) (64,000 for the paper's levels)."""
        return self.fsq.codebook_size

    @property
    def num_target_tokens(self) -> int:
        """M target tokens per image."""
        return self.target.num_tokens

    @property
    def mask_id(self) -> int:
        """Mask id of the target stream: the target vocab size V."""
        return self.target.vocab_size

    # -- params --------------------------------------------------------------------------
    def init(
        self,
        key: jax.Array,
        sample_images: jax.Array,
        *,
        target_params: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        """Params ``{"compact": ..., "target": ...}``.

        Args:
          key: PRNG key.
          sample_images: u8 [B, H, W, 3]; fixes only the shapes.
          target_params: the trained target tokenizer's params (frozen during compact
            training). None initialises them randomly, which is only useful for tests.

        If `config.backbone_path` is set, the ViT is loaded from it (`load_backbone`).
        """
        images = target_lib.validate_images(sample_images, self.image_size)[:1]
        k_enc, k_dec, k_tgt = jax.random.split(key, 3)
        enc = self.encoder.init(k_enc, images.astype(jnp.float32) / 255.0)["params"]
        codes = jnp.zeros((1, self.num_tokens, self.fsq.num_channels), jnp.float32)
        inputs = jnp.full((1, self.num_target_tokens), self.mask_id, jnp.int32)
        dec = self.decoder.init(k_dec, codes, inputs, jnp.zeros((1,), bool))["params"]
        if target_params is None:
            target_params = self.target.init(k_tgt, images)
        params = {"compact": {"encoder": enc, "decoder": dec}, "target": target_params}
        if self.config.backbone_path is not None:
            params = self.load_backbone(params, self.config.backbone_path)
        return params

    def load_backbone(self, params: dict[str, Any], path: str) -> dict[str, Any]:
        """Returns `params` with the ViT backbone loaded from `path` (final LN re-initialised;
        see `backbones.load_pretrained_vit` for the checks and errors)."""
        backbone = load_pretrained_vit(path, self.config.encoder)
        encoder = {**params["compact"]["encoder"], "backbone": backbone}
        return {**params, "compact": {**params["compact"], "encoder": encoder}}

    def trainable_mask(self, params: dict[str, Any]) -> Any:
        """Bool pytree like `params`: True where the optimizer may update.

        False for the whole target tokenizer and, with a frozen backbone, for every backbone
        leaf except its (re-initialised) final LayerNorm. Use it as
        ``optax.multi_transform({True: adamw, False: optax.set_to_zero()}, mask)`` or
        ``optax.masked``: stop_gradient alone would let AdamW's weight decay shrink frozen
        weights.
        """
        frozen = self.config.encoder.frozen

        def leaf(path, _):
            keys = [getattr(p, "key", None) for p in path]
            if keys[0] != "compact":
                return False
            if frozen and keys[1:3] == ["encoder", "backbone"]:
                return len(keys) > 3 and keys[3] == "final_norm"
            return True

        return jax.tree_util.tree_map_with_path(leaf, params)

    # -- encode --------------------------------------------------------------------------
    def encode_codes(self, params: dict[str, Any], images: jax.Array) -> jax.Array:
        """images u8 [B, H, W, 3] -> FSQ codes f32 [B, N, D] (straight-through gradient)."""
        images = target_lib.validate_images(images, self.image_size)
        latents = self.encoder.apply(
            {"params": params["compact"]["encoder"]}, images.astype(jnp.float32) / 255.0
        )
        return self.fsq.quantize(latents)

    def encode(self, params: dict[str, Any], images: jax.Array) -> jax.Array:
        """images u8 [B, H, W, 3] -> compact tokens i32 [B, N] in [0, vocab_size)."""
        return self.fsq.codes_to_indices(self.encode_codes(params, images))

    def codes(self, tokens: jax.Array) -> jax.Array:
        """FSQ^-1: tokens int [..., N] (e.g. [B, N]) -> codes f32 [..., N, D] in [-1, 1]."""
        tokens = target_lib.validate_tokens(tokens, self.num_tokens, batched=False)
        return self.fsq.indices_to_codes(tokens)

    def target_tokens(self, params: dict[str, Any], images: jax.Array) -> jax.Array:
        """The frozen target tokenizer's tokens of `images`: i32 [B, M] (training targets)."""
        return jax.lax.stop_gradient(self.target.encode(params["target"], images))

    # -- D_compact -----------------------------------------------------------------------
    def target_logits(
        self,
        params: dict[str, Any],
        codes: jax.Array,
        target_inputs: jax.Array,
        drop: jax.Array | None = None,
    ) -> jax.Array:
        """D_compact: codes f32 [B, N, D], target_inputs i32 [B, M] (mask id = `mask_id`),
        drop bool [B] (None = all False) -> target logits f32 [B, M, V]."""
        if drop is None:
            drop = jnp.zeros((codes.shape[0],), bool)
        return self.decoder.apply(
            {"params": params["compact"]["decoder"]}, codes, target_inputs, drop
        )

    def loss(
        self, params: dict[str, Any], batch: dict[str, jax.Array], key: jax.Array
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """MaskGIT loss of D_compact given E_compact's tokens (CompACT Sec. E).

        Args:
          params: ``{"compact", "target"}``; gradients flow only into ``params["compact"]``.
          batch: ``{"image": u8 [B, H, W, 3], "target_tokens": i32 [B, M]}``; if
            "target_tokens" is absent they are computed here with the frozen target encoder.
          key: PRNG key (mask ratios, masks, condition dropout).

        Returns:
          (loss f32 scalar = cross_entropy + usage_weight * (1 - level_usage), metrics of f32
          scalars: loss, cross_entropy, level_usage, accuracy (masked target tokens),
          mask_ratio, uncond_fraction, codebook_used_fraction, codebook_perplexity of the
          batch's compact tokens).
        """
        images = target_lib.validate_images(batch["image"], self.image_size)
        b = images.shape[0]
        if "target_tokens" in batch:
            targets = target_lib.validate_tokens(
                batch["target_tokens"], self.num_target_tokens, "batch['target_tokens']"
            )
            if targets.shape[0] != b:
                raise ValueError(
                    f"batch['target_tokens'] has batch size {targets.shape[0]}, images {b}"
                )
        else:
            targets = self.target_tokens(params, images)
        k_ratio, k_mask, k_drop = jax.random.split(key, 3)
        latents = self.encoder.apply(
            {"params": params["compact"]["encoder"]}, images.astype(jnp.float32) / 255.0
        )  # f32 [B, N, D]
        codes = self.fsq.quantize(latents)
        ratio = maskgit.sample_mask_ratio(k_ratio, (b,), self.config.mask_method)
        mask = maskgit.random_mask(k_mask, (b, self.num_target_tokens), ratio)
        inputs = maskgit.apply_mask(targets, mask, self.mask_id)
        drop = jax.random.bernoulli(k_drop, self.config.p_uncond, (b,))
        logits = self.target_logits(params, codes, inputs, drop)
        ce, accuracy = maskgit.masked_cross_entropy(logits, targets, mask)
        level_usage = self.fsq.usage_entropy(latents)
        loss = ce + self.config.usage_weight * (1.0 - level_usage)
        usage = codebook_usage(self.fsq.codes_to_indices(codes), self.vocab_size)
        metrics = {
            "loss": loss,
            "cross_entropy": ce,
            "level_usage": level_usage,
            "accuracy": accuracy,
            "mask_ratio": jnp.mean(mask.astype(jnp.float32)),
            "uncond_fraction": jnp.mean(drop.astype(jnp.float32)),
            "codebook_used_fraction": usage["used_fraction"],
            "codebook_perplexity": usage["effective_count"],
        }
        return loss, metrics

    # -- decode --------------------------------------------------------------------------
    def decode_target_tokens(
        self,
        params: dict[str, Any],
        tokens: jax.Array,
        key: jax.Array,
        *,
        steps: int | None = None,
        guidance: float | jax.Array | None = None,
        temperature: float | jax.Array | None = None,
    ) -> jax.Array:
        """Compact tokens int [B, N] -> target tokens i32 [B, M] in [0, V) by MaskGIT decoding.

        Args:
          params: ``{"compact", "target"}`` (only "compact" is read).
          tokens: compact tokens.
          key: PRNG key of the sampler.
          steps: decoding steps (static; default `config.decode_steps`, paper 16).
          guidance: classifier-free guidance scale (traced), ``uncond + s (cond - uncond)``;
            None (default `config.guidance`) = conditional pass only.
          temperature: sampling temperature (traced; default `config.temperature`).
        """
        cfg = self.config
        steps = cfg.decode_steps if steps is None else steps
        guidance = cfg.guidance if guidance is None else guidance
        temperature = cfg.temperature if temperature is None else temperature
        codes = self.codes(target_lib.validate_tokens(tokens, self.num_tokens))
        b = codes.shape[0]
        if guidance is None:
            drop = jnp.zeros((b,), bool)

            def tokens_to_logits(t):
                return self.target_logits(params, codes, t, drop)
        else:
            codes2 = jnp.concatenate([codes, codes])
            drop2 = jnp.concatenate([jnp.zeros((b,), bool), jnp.ones((b,), bool)])

            def tokens_to_logits(t):
                logits = self.target_logits(params, codes2, jnp.concatenate([t, t]), drop2)
                return maskgit.cfg_logits(logits[:b], logits[b:], guidance)

        init = jnp.full((b, self.num_target_tokens), self.mask_id, jnp.int32)
        return maskgit.decode(
            key,
            tokens_to_logits,
            init,
            mask_id=self.mask_id,
            num_steps=steps,
            temperature=temperature,
            method=cfg.mask_method,
            choice_temperature=cfg.choice_temperature,
        )

    def decode_float(
        self,
        params: dict[str, Any],
        tokens: jax.Array,
        key: jax.Array,
        *,
        steps: int | None = None,
        guidance: float | jax.Array | None = None,
        temperature: float | jax.Array | None = None,
    ) -> jax.Array:
        """Compact tokens int [B, N] -> images f32 [B, H, W, 3] in [0, 1] (D_psi o D_compact).

        `steps`, `guidance`, `temperature` as in `decode_target_tokens`.
        """
        target_tokens = self.decode_target_tokens(
            params, tokens, key, steps=steps, guidance=guidance, temperature=temperature
        )
        return self.target.decode_float(params["target"], target_tokens)

    def decode(
        self,
        params: dict[str, Any],
        tokens: jax.Array,
        key: jax.Array,
        *,
        steps: int | None = None,
        guidance: float | jax.Array | None = None,
        temperature: float | jax.Array | None = None,
    ) -> jax.Array:
        """Compact tokens int [B, N] -> images u8 [B, H, W, 3]; arguments as `decode_float`."""
        images01 = self.decode_float(
            params, tokens, key, steps=steps, guidance=guidance, temperature=temperature
        )
        return target_lib.to_uint8(images01)
