"""Inverse dynamics model (IDM): the action between two consecutive frames' tokens, sampled
by a DDPM (CompACT Sec. F, Fig. 3, Tab. 5).

  tokens i32 [B, 2, N] -> embed (`token_embed`: a table over V ids, or one row per FSQ
      channel level) + (frame, token) position embedding (`pos_embed`: learned, or a fixed
      sine-cosine of the token's place + a learned row per frame) = f32 [B, 2, N, C]
      -> [B, 2N, C] (`frame_fusion="sequence"`) or Dense([B, N, 2C]) = [B, N, C] ("channels")
      -> depth x pre-LN TransformerBlock -> LayerNorm -> mean over the tokens
      = obs f32 [B, C]                                             (the "frame encoder")
  cond = [obs | MLP(sincos(t))]  f32 [B, 2C]       (t: the DDPM timestep, 0 .. T-1)
  eps_hat = Dense -> FiLM -> SiLU -> Dense -> FiLM -> SiLU -> ... -> Dense(A)
      (`denoiser_layers` linear layers of width `denoiser_hidden`; FiLM between consecutive
       layers: h * (1 + scale) + shift, (scale, shift) = Dense(2 hidden)(SiLU(cond)))
                                                                   (the "action denoiser")

Training (`loss`): the DDPM epsilon loss (`ddpm.loss`) on the action, with the squared-cosine
schedule of `diffusion_steps` steps. Inference (`predict`): the frame encoder runs once, then
`ddpm.sample` runs the denoiser `steps` times (default `sample_steps`, None = all T: the
paper samples with 1000 steps; fewer use the respaced schedule).

Action normalisation: if the config has `action_low` / `action_high` (A floats each), actions
are mapped to [-1, 1] per dimension before noising (``2 (a - low) / (high - low) - 1``),
sampled x0 estimates are clipped to [-1, 1] (as Diffusion Policy does) and predictions are
mapped back; without bounds the model works on raw actions and nothing is clipped.

Parameter counts at the paper preset (N = 16, V = 64,000, A = 5): the encoder's 4 blocks
hold 12.6M parameters, which with Tab. 5's 13.5M leaves ~0.9M for the embeddings; a lookup
table over CompACT's 64,000 FSQ codes alone is 32.8M, so the paper likely embeds tokens
differently (e.g. from their FSQ code vectors); here the token embedding is the plain table
the issue specifies. The denoiser (cond width 1024, three FiLM projections) holds ~4.1M
(Tab. 5: 3.6M; without the timestep MLP it is 3.7M).

Usage::

    idm = InverseDynamics(preset("small", num_tokens=16, vocab_size=64_000, action_dim=2))
    params = jax.jit(idm.init)(key)
    loss, metrics = idm.loss(params, {"tokens": tokens, "action": action}, key)
    action = jax.jit(idm.predict, static_argnames="steps")(params, tokens, key, steps=50)
"""

from __future__ import annotations

import dataclasses
import numbers
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from wmplan.nn.layers import (
    TransformerBlock,
    sincos_1d_pos_embed,
    sincos_2d_pos_embed,
    timestep_embedding,
)
from wmplan.nn.token_embed import check_token_embed, token_embedding
from wmplan.policies import ddpm
from wmplan.tokenizers.fsq import FSQ

PRESETS = ("tiny", "small", "paper")
POS_EMBEDS = ("learned", "sincos")
FRAME_FUSIONS = ("sequence", "channels")
_INIT_STD = 0.02
_init = nn.initializers.normal(stddev=_INIT_STD)
_TIME_FEATURES = 256


@dataclasses.dataclass(frozen=True)
class IDMConfig:
    """Hyperparameters of the inverse dynamics model (defaults: the paper's, Tab. 5).

    Attributes:
      num_tokens: N tokens per frame.
      vocab_size: V token ids.
      action_dim: A (RoboNet: 5; the push env: 2 = end-effector dx, dy).
      depth, dim, mlp_dim, heads: the frame encoder's transformer (Tab. 5: 4 / 512 / 2048 / 8).
      denoiser_hidden: width of the denoiser MLP (Tab. 5: 512).
      denoiser_layers: linear layers of the denoiser MLP (Tab. 5: 4; >= 2).
      diffusion_steps: T, the DDPM's training steps (Tab. 5: 1000).
      sample_steps: default sampling steps of `predict`; None = T (the paper samples with
        all 1000). Fewer (e.g. 50) are ~T/S times faster and use the respaced schedule.
      action_low, action_high: optional per-dimension bounds (A floats each, low < high);
        given both, actions are normalised to [-1, 1] internally (module docstring).
      levels: FSQ levels of the tokens (prod = V); needed for token_embed "digits" only
        (`train_idm` takes them from the tokenizer).
      token_embed: input embedding of the token ids: "table" (one row per id, the default) or
        "digits" (the sum of one row per FSQ channel level; wmplan/nn/token_embed.py).
      pos_embed: "learned" (one free row per (frame, token), the default) or "sincos" (a fixed
        sine-cosine embedding of the token's place at the learned rows' scale, 2-D over the
        grid when N is a square, so that the geometry of the grid is given rather than
        learned, plus a learned row per frame).
      frame_fusion: how the two frames meet: "sequence" (2N tokens side by side, the default)
        or "channels" (the two embeddings of each token position concatenated and projected,
        N tokens: a token sees its own change from the first layer on).
    """

    num_tokens: int = 16
    vocab_size: int = 64_000
    action_dim: int = 5
    depth: int = 4
    dim: int = 512
    mlp_dim: int = 2048
    heads: int = 8
    denoiser_hidden: int = 512
    denoiser_layers: int = 4
    diffusion_steps: int = 1000
    sample_steps: int | None = None
    action_low: tuple[float, ...] | None = None
    action_high: tuple[float, ...] | None = None
    levels: tuple[int, ...] | None = None
    token_embed: str = "table"
    pos_embed: str = "learned"
    frame_fusion: str = "sequence"

    def __post_init__(self):
        names = (
            "num_tokens",
            "vocab_size",
            "action_dim",
            "depth",
            "dim",
            "mlp_dim",
            "heads",
            "denoiser_hidden",
            "denoiser_layers",
            "diffusion_steps",
        )
        for name in names:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise ValueError(f"IDMConfig.{name} must be a positive int; got {value!r}")
        if self.dim % self.heads:
            raise ValueError(
                f"IDMConfig.dim={self.dim} must be divisible by IDMConfig.heads={self.heads}"
            )
        if self.denoiser_layers < 2:
            raise ValueError(
                f"IDMConfig.denoiser_layers must be >= 2 (FiLM sits between layers); got "
                f"{self.denoiser_layers}"
            )
        steps = self.sample_steps
        if steps is not None and (
            isinstance(steps, bool)
            or not isinstance(steps, numbers.Integral)
            or not 1 <= steps <= self.diffusion_steps
        ):
            raise ValueError(
                f"IDMConfig.sample_steps must be None or an int in [1, diffusion_steps="
                f"{self.diffusion_steps}]; got {steps!r}"
            )
        if self.levels is not None:
            try:
                object.__setattr__(self, "levels", FSQ(tuple(self.levels)).levels)
            except (TypeError, ValueError) as e:
                raise ValueError(f"IDMConfig.levels: {e}") from None
        check_token_embed("IDMConfig", self.token_embed, self.levels, self.vocab_size)
        for name, allowed in (("pos_embed", POS_EMBEDS), ("frame_fusion", FRAME_FUSIONS)):
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"IDMConfig.{name} must be one of {allowed}; got {getattr(self, name)!r}"
                )
        if self.pos_embed == "sincos" and self.dim % 2:
            raise ValueError(f"IDMConfig.dim must be even for pos_embed='sincos'; got {self.dim}")
        if (self.action_low is None) != (self.action_high is None):
            raise ValueError("IDMConfig.action_low and action_high must be given together")
        if self.action_low is not None:
            for name in ("action_low", "action_high"):
                value = getattr(self, name)
                try:
                    value = tuple(float(v) for v in value)
                except (TypeError, ValueError):
                    raise ValueError(
                        f"IDMConfig.{name} must be a tuple of {self.action_dim} floats; got "
                        f"{value!r}"
                    ) from None
                if len(value) != self.action_dim or not all(np.isfinite(value)):
                    raise ValueError(
                        f"IDMConfig.{name} must be a tuple of action_dim={self.action_dim} "
                        f"finite floats; got {value!r}"
                    )
                object.__setattr__(self, name, value)
            if not all(lo < hi for lo, hi in zip(self.action_low, self.action_high, strict=True)):
                raise ValueError(
                    f"IDMConfig.action_low must be < action_high in every dimension; got "
                    f"{self.action_low} and {self.action_high}"
                )

    @property
    def num_sample_steps(self) -> int:
        """`sample_steps`, or `diffusion_steps` when None."""
        return self.sample_steps if self.sample_steps is not None else self.diffusion_steps


def preset(name: str, **overrides: Any) -> IDMConfig:
    """`tiny` (CPU tests: depth 1, width 32, denoiser 64, T = 100), `small` (one GPU: depth 4,
    width 256, denoiser 256, T = 1000), `paper` (Tab. 5: depth 4, width 512, MLP 2048, 8 heads,
    denoiser 4 x 512, T = 1000). `overrides` are IDMConfig fields (num_tokens, vocab_size and
    action_dim usually come from the tokenizer and the data)."""
    sizes = {
        "tiny": dict(depth=1, dim=32, mlp_dim=64, heads=2, denoiser_hidden=64, diffusion_steps=100),
        "small": dict(depth=4, dim=256, mlp_dim=1024, heads=4, denoiser_hidden=256),
        "paper": dict(depth=4, dim=512, mlp_dim=2048, heads=8, denoiser_hidden=512),
    }
    if name not in sizes:
        raise ValueError(f"name: unknown IDM preset {name!r}; expected one of {PRESETS}")
    return IDMConfig(**{**sizes[name], **overrides})


def token_place_embed(dim: int, num_tokens: int) -> np.ndarray:
    """The fixed place embedding of `pos_embed="sincos"`: f32 [N, dim], 2-D sine-cosine over a
    sqrt(N) x sqrt(N) row-major grid when N is a square and dim % 4 == 0 (the target
    tokenizer's patch grid), else 1-D over the token index; scaled to RMS 0.02, the learned
    rows' init (a raw sine-cosine's RMS, 1/sqrt(2), is 35 times theirs and buried what a
    token is under where it is)."""
    side = int(round(np.sqrt(num_tokens)))
    if side * side == num_tokens and dim % 4 == 0:
        raw = sincos_2d_pos_embed(dim, side, side)
    else:
        raw = sincos_1d_pos_embed(dim, np.arange(num_tokens))
    return (raw * (_INIT_STD * np.sqrt(2.0))).astype(np.float32)


# -- modules -----------------------------------------------------------------------------------


class FrameEncoder(nn.Module):
    """Tokens of two frames i32 [B, 2, N] -> one conditioning vector f32 [B, dim]."""

    num_tokens: int
    vocab_size: int
    dim: int
    depth: int
    heads: int
    mlp_dim: int
    token_embed: str = "table"
    levels: tuple[int, ...] | None = None
    pos_embed: str = "learned"
    frame_fusion: str = "sequence"

    @nn.compact
    def __call__(self, tokens: jax.Array) -> jax.Array:
        b, n, c = tokens.shape[0], self.num_tokens, self.dim
        embed = token_embedding(
            self.token_embed, self.vocab_size, c, levels=self.levels, name="embed"
        )
        x = embed(tokens)  # f32 [B, 2, N, C]
        if self.pos_embed == "learned":
            pos = self.param("pos_embed", _init, (2, n, c))  # (frame, token)
        else:  # fixed place of each token + a learned row per frame
            place = jnp.asarray(token_place_embed(c, n))  # f32 [N, C]
            pos = place[None] + self.param("frame_embed", _init, (2, 1, c))  # [2, N, C]
        x = x + pos[None]  # f32 [B, 2, N, C]
        if self.frame_fusion == "sequence":
            x = x.reshape(b, 2 * n, c)  # f32 [B, 2N, C]
        else:
            x = jnp.concatenate([x[:, 0], x[:, 1]], axis=-1)  # f32 [B, N, 2C]
            x = nn.Dense(c, name="fuse")(x)  # f32 [B, N, C]
        for i in range(self.depth):
            x = TransformerBlock(self.heads, self.mlp_dim, name=f"block{i}")(x)
        x = nn.LayerNorm(name="norm")(x)
        return jnp.mean(x, axis=1)


class FiLM(nn.Module):
    """Feature-wise linear modulation (Perez et al. 2018): h * (1 + scale) + shift, with
    (scale, shift) = Dense(2 C)(SiLU(cond)); h [B, C], cond [B, Cc]. With the projection at
    zero it is the identity."""

    @nn.compact
    def __call__(self, h: jax.Array, cond: jax.Array) -> jax.Array:
        scale, shift = jnp.split(nn.Dense(2 * h.shape[-1], name="proj")(nn.silu(cond)), 2, -1)
        return h * (1.0 + scale) + shift


class ActionDenoiser(nn.Module):
    """The FiLM-conditioned MLP noise predictor: (x f32 [B, A], t i32 [B], obs f32 [B, Co])
    -> eps f32 [B, A]. Layers are named `fc0 .. fc{L-1}`, FiLMs `film0 .. film{L-2}`."""

    action_dim: int
    hidden: int
    layers: int
    time_dim: int

    @nn.compact
    def __call__(self, x: jax.Array, t: jax.Array, obs: jax.Array) -> jax.Array:
        temb = timestep_embedding(t.astype(jnp.float32), _TIME_FEATURES)
        temb = nn.Dense(self.time_dim, name="time_fc1")(temb)
        temb = nn.Dense(self.time_dim, name="time_fc2")(nn.silu(temb))
        cond = jnp.concatenate([obs, temb], axis=-1)  # f32 [B, Co + Ct]
        h = x
        for i in range(self.layers - 1):
            h = nn.Dense(self.hidden, name=f"fc{i}")(h)
            h = nn.silu(FiLM(name=f"film{i}")(h, cond))
        return nn.Dense(self.action_dim, name=f"fc{self.layers - 1}")(h)


class IDMNet(nn.Module):
    """Frame encoder + action denoiser; `encode` and `denoise` are the two halves."""

    config: Any  # IDMConfig (a hashable frozen dataclass)

    def setup(self):
        c = self.config
        fields = ("num_tokens", "vocab_size", "dim", "depth", "heads", "mlp_dim", "token_embed",
                  "levels", "pos_embed", "frame_fusion")  # fmt: skip
        self.encoder = FrameEncoder(**{name: getattr(c, name) for name in fields})
        self.denoiser = ActionDenoiser(c.action_dim, c.denoiser_hidden, c.denoiser_layers, c.dim)

    def encode(self, tokens: jax.Array) -> jax.Array:
        return self.encoder(tokens)

    def denoise(self, x: jax.Array, t: jax.Array, obs: jax.Array) -> jax.Array:
        return self.denoiser(x, t, obs)

    def __call__(self, tokens: jax.Array, x: jax.Array, t: jax.Array) -> jax.Array:
        return self.denoise(x, t, self.encode(tokens))


# -- validation ----------------------------------------------------------------------------------


def _check_tokens(name: str, tokens: Any, n: int, vocab: int) -> jax.Array:
    shape, dtype = getattr(tokens, "shape", None), getattr(tokens, "dtype", None)
    expected = f"int [B, 2, N={n}] (two consecutive frames of {n} tokens)"
    if shape is None or len(shape) != 3 or tuple(shape[1:]) != (2, n) or shape[0] < 1:
        raise ValueError(f"{name} must be {expected}; got shape {shape}")
    if not jnp.issubdtype(dtype, jnp.integer):
        raise ValueError(f"{name} must be {expected}; got dtype {dtype}")
    if not isinstance(tokens, jax.core.Tracer):  # concrete: check ids (no host sync in jit)
        values = np.asarray(tokens)
        if values.min() < 0 or values.max() >= vocab:
            raise ValueError(
                f"{name} must hold token ids in [0, {vocab}); got values in "
                f"[{values.min()}, {values.max()}]"
            )
    return jnp.asarray(tokens).astype(jnp.int32)


# -- the model ---------------------------------------------------------------------------------


class InverseDynamics:
    """The CompACT IDM (see the module docstring). Methods are pure and jittable (`steps` is
    static). Shapes: B batch, N = `config.num_tokens`, A = `config.action_dim`."""

    def __init__(self, config: IDMConfig):
        if not isinstance(config, IDMConfig):
            raise ValueError(f"config must be an IDMConfig; got {type(config).__name__}")
        self.config = config
        self.net = IDMNet(config)
        self.schedule = ddpm.cosine_schedule(config.diffusion_steps)
        if config.action_low is not None:
            self._low = np.asarray(config.action_low, np.float32)
            self._high = np.asarray(config.action_high, np.float32)
        else:
            self._low = self._high = None

    @property
    def action_dim(self) -> int:
        return self.config.action_dim

    # -- normalisation -------------------------------------------------------------------------
    def normalize(self, action: jax.Array) -> jax.Array:
        """Action f32 [..., A] -> [-1, 1] per dimension (identity without bounds)."""
        if self._low is None:
            return action
        return 2.0 * (action - self._low) / (self._high - self._low) - 1.0

    def denormalize(self, x: jax.Array) -> jax.Array:
        """Inverse of `normalize`."""
        if self._low is None:
            return x
        return (x + 1.0) * 0.5 * (self._high - self._low) + self._low

    # -- network -------------------------------------------------------------------------------
    def init(self, key: jax.Array) -> dict[str, Any]:
        """Parameters (the flax "params" collection) from a PRNG key."""
        c = self.config
        tokens = jnp.zeros((1, 2, c.num_tokens), jnp.int32)
        x = jnp.zeros((1, c.action_dim), jnp.float32)
        return dict(self.net.init(key, tokens, x, jnp.zeros((1,), jnp.int32))["params"])

    def encode(self, params: dict[str, Any], tokens: jax.Array) -> jax.Array:
        """Tokens i32 [B, 2, N] -> the conditioning vector f32 [B, dim]."""
        tokens = _check_tokens("tokens", tokens, self.config.num_tokens, self.config.vocab_size)
        return self.net.apply({"params": params}, tokens, method=IDMNet.encode)

    def denoise(
        self, params: dict[str, Any], x: jax.Array, t: jax.Array, obs: jax.Array
    ) -> jax.Array:
        """The noise predictor: x f32 [B, A] (normalised action space), t i32 [B], obs f32
        [B, dim] (from `encode`) -> eps f32 [B, A]."""
        return self.net.apply({"params": params}, x, t, obs, method=IDMNet.denoise)

    def loss(
        self, params: dict[str, Any], batch: dict[str, jax.Array], key: jax.Array
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """The DDPM epsilon loss on the action between the two frames.

        Args:
          params: from `init`.
          batch: {"tokens": i32 [B, 2, N], "action": f32 [B, A]} (the action from frame 0 to
            frame 1; other keys are ignored).
          key: PRNG key (timesteps and noise).

        Returns:
          `(loss f32 [], {"eps_mse": f32 []})`.
        """
        for name in ("tokens", "action"):
            if name not in batch:
                raise ValueError(f"batch must have the key {name!r}; got {sorted(batch)}")
        tokens = _check_tokens(
            'batch["tokens"]', batch["tokens"], self.config.num_tokens, self.config.vocab_size
        )
        action = batch["action"]
        a, b = self.action_dim, tokens.shape[0]
        if getattr(action, "shape", None) != (b, a):
            raise ValueError(
                f'batch["action"] must be f32 [B={b}, A={a}] (action_dim {a}); got shape '
                f"{getattr(action, 'shape', None)}"
            )
        x0 = self.normalize(jnp.asarray(action, jnp.float32))
        obs = self.net.apply({"params": params}, tokens, method=IDMNet.encode)
        value = ddpm.loss(self.schedule, lambda x, t: self.denoise(params, x, t, obs), key, x0)
        return value, {"eps_mse": value}

    def predict(
        self,
        params: dict[str, Any],
        tokens: jax.Array,
        key: jax.Array,
        *,
        steps: int | None = None,
    ) -> jax.Array:
        """Samples the action between two frames.

        Args:
          params: from `init`.
          tokens: i32 [B, 2, N], frames t and t + 1.
          key: PRNG key of the sampler.
          steps: DDPM sampling steps (static) in [1, diffusion_steps]; None =
            `config.num_sample_steps`. Fewer than `diffusion_steps` use the respaced schedule.

        Returns:
          f32 [B, A] actions (in the data's units when the config has bounds).
        """
        steps = self.config.num_sample_steps if steps is None else steps
        t = self.config.diffusion_steps
        if (
            isinstance(steps, bool)
            or not isinstance(steps, numbers.Integral)
            or not 1 <= steps <= t
        ):
            raise ValueError(
                f"steps must be None or an int in [1, diffusion_steps={t}]; got {steps!r}"
            )
        obs = self.encode(params, tokens)
        clip = 1.0 if self._low is not None else None
        x0 = ddpm.sample(
            self.schedule,
            lambda x, t: self.denoise(params, x, t, obs),
            key,
            (obs.shape[0], self.action_dim),
            steps=steps,
            clip=clip,
        )
        return self.denormalize(x0)
