"""CompACT: a compact discrete tokenizer of 8-16 FSQ tokens per image (CompACT Sec. 3.2, Sec. E,
Tab. 3/4, supplementary Fig. 2).

  E_compact:  u8 [B, H, W, 3] -> ViT patch features [B, P, C_vit] (`backbones.ViT`; frozen
              DINOv3-B in the paper) -> latent resampler: N learnable queries, 5 DETR/Perceiver
              decoder blocks (self-attention among queries, cross-attention to the patch
              features, MLP), projection to D = len(levels) = 6 channels -> FSQ
              (8, 8, 8, 5, 5, 5) -> tokens i32 [B, N] (N = 8 or 16).
              With ``features="target"`` the resampler reads the frozen target tokenizer's
              code grid f32 [B, M, D_t] (+ a learned position embedding) instead of a ViT.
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

The config (`CompactConfig`, `preset`) lives in compact_config.py and the Flax modules
(`LatentResampler`, `CompactEncoder`, `CompactDecoder`) in compact_net.py; both are
re-exported here.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from wmplan.tokenizers import target as target_lib
from wmplan.tokenizers.backbones import load_pretrained_vit, vit_from_config

# The config and the network live in compact_config.py and compact_net.py; their names are
# re-exported here so `from wmplan.tokenizers.compact import ...` and `compact.X` keep working.
from wmplan.tokenizers.compact_config import _DTYPES as _DTYPES
from wmplan.tokenizers.compact_config import PRESETS as PRESETS
from wmplan.tokenizers.compact_config import CompactConfig
from wmplan.tokenizers.compact_config import _sizes as _sizes
from wmplan.tokenizers.compact_config import preset as preset
from wmplan.tokenizers.compact_net import CompactDecoder, CompactEncoder, LatentResampler
from wmplan.tokenizers.compact_net import _init as _init
from wmplan.tokenizers.fsq import FSQ, codebook_usage
from wmplan.tokenizers.target import TargetTokenizer
from wmplan.world_models import maskgit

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
        on_codes = config.features == "target"
        self.encoder = CompactEncoder(
            backbone=None if on_codes else vit_from_config(config.encoder),
            resampler=LatentResampler(
                num_tokens=config.num_tokens,
                dim=config.resampler_dim,
                depth=config.resampler_depth,
                num_heads=config.resampler_heads,
                mlp_dim=config.resampler_mlp_dim,
                num_channels=self.fsq.num_channels,
                dtype=dtype,
                attention=config.attention,
                num_positions=self.target.num_tokens if on_codes else 0,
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
            attention=config.attention,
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
        some_targets = jnp.zeros((1, self.num_target_tokens), jnp.int32)  # shapes only
        enc_input = self._encoder_input(None, images, some_targets)
        enc = self.encoder.init(k_enc, enc_input)["params"]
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
        frozen = self.config.features == "vit" and self.config.encoder.frozen

        def leaf(path, _):
            keys = [getattr(p, "key", None) for p in path]
            if keys[0] != "compact":
                return False
            if frozen and keys[1:3] == ["encoder", "backbone"]:
                return len(keys) > 3 and keys[3] == "final_norm"
            return True

        return jax.tree_util.tree_map_with_path(leaf, params)

    # -- encode --------------------------------------------------------------------------
    def _encoder_input(
        self, params: dict[str, Any] | None, images: jax.Array, targets: jax.Array | None
    ) -> jax.Array:
        """What E_compact reads: images f32 [B, H, W, 3] in [0, 1] (features "vit"), or the
        target tokenizer's codes f32 [B, M, D_t] of `targets` i32 [B, M] (features "target";
        None: encoded here from `images` with ``params["target"]``)."""
        if self.config.features == "vit":
            return images.astype(jnp.float32) / 255.0
        if targets is not None:
            return self.target.codes(targets)
        codes = self.target.encode_codes(params["target"], images)  # f32 [B, g, g, D_t]
        return jax.lax.stop_gradient(codes.reshape(codes.shape[0], -1, codes.shape[-1]))

    def encode_codes(self, params: dict[str, Any], images: jax.Array) -> jax.Array:
        """images u8 [B, H, W, 3] -> FSQ codes f32 [B, N, D] (straight-through gradient)."""
        images = target_lib.validate_images(images, self.image_size)
        latents = self.encoder.apply(
            {"params": params["compact"]["encoder"]}, self._encoder_input(params, images, None)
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
            {"params": params["compact"]["encoder"]}, self._encoder_input(params, images, targets)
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
