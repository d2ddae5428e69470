"""FLOPs counted from the models' shapes: the compute floor of a plan.

Only matrix products are counted (2 FLOPs per multiply-add: a [m, k] x [k, n] product is
2 m k n): the dense layers, convolutions and attention score / value products that a
matmul ceiling measures. Elementwise work (LayerNorm, GELU, softmax, adaLN modulate, residual
adds, biases, the MaskGIT sampler) is not counted; XLA's cost analysis counts it at ~1 FLOP
per element, which is why its count sits a few per cent above this one at small widths (the
gap shrinks as width grows: matmuls are O(C^2) a token, elementwise work O(C)). Memory-bound
work is not in the floor either: the full head's softmax and sampling over 64,000 logits a
token costs time the matmul count does not see, so expect a higher "time over floor" there.

Nav CDiT (`wmplan.world_models.nav`), one unmasking iteration, per row, with N future tokens,
S = tau * N history tokens, width C, MLP width F, depth L, head width V_out (V for the full
head, sum(levels) for the factorised one), action size A:

  cond        2 (A C + C^2) + 2 (256 C + C^2)          action MLP + relative-time MLP
  modulation  L * 2 C (9 C) + 2 C (2 C)                adaLN-Zero of every block + final
  self_proj   L * N * 4 * 2 C^2                        QKV + output of self-attention
  self_attn   L * 2 * 2 N N C                          scores q k^T and the value product
  cross_proj  L * N * 2 * 2 C^2                        cross-attention query + output
  cross_attn  L * 2 * 2 N S C                          over the tau * N history tokens
  mlp         L * N * 2 * 2 C F
  head        N * 2 C V_out

and the history keys/values, once per predicted frame: L * S * 2 C (2 C).
A plan is I CEM iterations x (P * M rows x H frames x (history + steps x iteration)), plus
encoding the observation and, for the pixel cost, decoding the final frames.

The tokenizers (`wmplan.tokenizers`) are counted the same way: the target tokenizer's conv
encoder / decoder (2 C_in C_out per kernel tap that reads a real pixel; taps on the
"SAME" zero padding are not counted, as in XLA's count), CompACT's ViT + latent resampler
(encode) and its MM-DiT decoder (x decode steps, one pass each) followed by the target
decoder (decode).

XLA's own count, to check this one against, is in `wmplan.bench.xla`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

TIME_FEATURES = 256  # nav.py's relative-time sinusoid width (`_TIME_FEATURES`)


def _dense(tokens: float, c_in: int, c_out: int) -> float:
    return 2.0 * tokens * c_in * c_out


def _attention(queries: float, keys: float, dim: int) -> float:
    """Scores and value product of multi-head attention (all heads): 2 * 2 T S C."""
    return 4.0 * queries * keys * dim


def _taps(size: int, k: int, stride: int = 1) -> int:
    """Kernel taps that read a real input along one axis of a "SAME"-padded conv (XLA's and
    flax's padding: ceil(size / stride) outputs, the padding split low = total // 2)."""
    out = -(-size // stride)
    low = max((out - 1) * stride + k - size, 0) // 2
    return sum(1 for o in range(out) for j in range(k) if 0 <= o * stride + j - low < size)


def _conv(size: int, k: int, c_in: int, c_out: int, stride: int = 1) -> float:
    """A square "SAME" conv over a size x size input: 2 C_in C_out per real tap (taps that
    fall on the zero padding are not counted; XLA does not count them either)."""
    return 2.0 * _taps(size, k, stride) ** 2 * c_in * c_out


# -- nav world model --------------------------------------------------------------------------


def nav_iteration(cfg: Any, batch: int = 1) -> dict[str, float]:
    """FLOPs of one unmasking iteration (`conditioned_logits`) at `batch` rows, by part.

    `cfg` is a `NavConfig`; the history K/V (`nav_history`) and the adaLN conditioning
    (`nav_condition`), computed once a frame, are not included.
    """
    n, c, f, depth = cfg.num_tokens, cfg.dim, cfg.mlp_dim, cfg.depth
    s = cfg.context * n
    v_out = cfg.vocab_size if cfg.head == "full" else int(sum(cfg.levels))
    parts = {
        "self_proj": depth * 4 * _dense(n, c, c),
        "self_attn": depth * _attention(n, n, c),
        "cross_proj": depth * 2 * _dense(n, c, c),
        "cross_attn": depth * _attention(n, s, c),
        "mlp": depth * 2 * _dense(n, c, f),
        "head": _dense(n, c, v_out),
    }
    return {k: batch * v for k, v in parts.items()}


def nav_condition(cfg: Any, batch: int = 1) -> dict[str, float]:
    """FLOPs of a frame's adaLN conditioning (`condition`: the action and time MLPs, every
    block's and the final modulation) at `batch` rows, by part; once a frame."""
    c = cfg.dim
    parts = {
        "cond": _dense(1, cfg.action_dim, c)
        + _dense(1, c, c)
        + _dense(1, TIME_FEATURES, c)
        + _dense(1, c, c),
        "modulation": cfg.depth * _dense(1, c, 9 * c) + _dense(1, c, 2 * c),
    }
    return {k: batch * v for k, v in parts.items()}


def nav_history(cfg: Any, batch: int = 1) -> float:
    """FLOPs of the history keys/values (`history_cache`) of `batch` windows (and of the
    last frame's hint projection with `last_frame_hint`)."""
    s = cfg.context * cfg.num_tokens
    hint = _dense(cfg.num_tokens, cfg.dim, cfg.dim) if cfg.last_frame_hint else 0.0
    return batch * (cfg.depth * _dense(s, cfg.dim, 2 * cfg.dim) + hint)


def nav_frame(cfg: Any, batch: int = 1) -> float:
    """FLOPs of a frame's work before its unmasking iterations: the history K/V and the
    conditioning of `batch` rows (`xla.check_nav`'s "history" piece)."""
    return nav_history(cfg, batch) + sum(nav_condition(cfg, batch).values())


def nav_rollout(cfg: Any, batch: int, horizon: int, steps: int | None = None) -> dict[str, float]:
    """FLOPs of `rollout` of `batch` rows over `horizon` frames with `steps` unmasking
    iterations a frame (None: the config's default): {"history", "iterations", "total"};
    "history" is the per-frame work (`nav_frame`: the history K/V and the conditioning)."""
    steps = cfg.num_decode_steps if steps is None else steps
    history = horizon * nav_frame(cfg, batch)
    iterations = horizon * steps * sum(nav_iteration(cfg, batch).values())
    return {"history": history, "iterations": iterations, "total": history + iterations}


# -- tokenizers -------------------------------------------------------------------------------


def _res_block(size: int, c_in: int, c_out: int) -> float:
    skip = _conv(size, 1, c_in, c_out) if c_in != c_out else 0.0
    return _conv(size, 3, c_in, c_out) + _conv(size, 3, c_out, c_out) + skip


def target_encode(cfg: Any, batch: int = 1) -> float:
    """The target tokenizer's conv encoder (`TargetConfig`), `batch` images."""
    ch, r = cfg.channels, cfg.image_size
    total = _conv(r, 3, 3, ch[0])
    c_prev = ch[0]
    for i, c in enumerate(ch):
        for _ in range(cfg.num_res_blocks):
            total += _res_block(r, c_prev, c)
            c_prev = c
        if i < len(ch) - 1:
            total += _conv(r, 3, c, c, stride=2)
            r //= 2
    total += _res_block(r, ch[-1], ch[-1]) + _conv(r, 1, ch[-1], len(cfg.levels))
    return batch * total


def target_decode(cfg: Any, batch: int = 1) -> float:
    """The target tokenizer's conv decoder, `batch` images (nearest upsampling is free)."""
    ch, r = cfg.channels, cfg.grid
    total = _conv(r, 3, len(cfg.levels), ch[-1]) + _res_block(r, ch[-1], ch[-1])
    for i in reversed(range(len(ch))):
        total += cfg.num_res_blocks * _res_block(r, ch[i], ch[i])
        if i > 0:
            r *= 2
            total += _conv(r, 3, ch[i], ch[i - 1])
    return batch * (total + _conv(r, 3, ch[0], 3))


def _transformer(tokens: int, dim: int, mlp: int) -> float:
    """Pre-LN self-attention block over `tokens` tokens (QKV, out, scores, MLP)."""
    return (
        4 * _dense(tokens, dim, dim)
        + _attention(tokens, tokens, dim)
        + 2 * _dense(tokens, dim, mlp)
    )


def vit(cfg: Any, batch: int = 1) -> float:
    """The ViT backbone (`ViTConfig`): patch embedding + blocks, `batch` images."""
    p, c = cfg.num_patches, cfg.dim
    return batch * (
        _dense(p, cfg.patch_size**2 * 3, c) + cfg.depth * _transformer(p, c, cfg.mlp_dim)
    )


def compact_encode(cfg: Any, batch: int = 1) -> float:
    """CompACT's encoder (`CompactConfig`): ViT + latent resampler, `batch` images (with
    features "target": the resampler over the target code grid, no ViT; the target encoder
    that produced the codes is not counted)."""
    if cfg.features == "vit":
        n, p, c = cfg.num_tokens, cfg.encoder.num_patches, cfg.encoder.dim
        total = vit(cfg.encoder)
    else:
        n, p, c = cfg.num_tokens, cfg.target.grid**2, len(cfg.target.levels)
        total = 0.0
    cr, fr = cfg.resampler_dim, cfg.resampler_mlp_dim
    total += _dense(p, c, cr)  # input projection of the patch features
    block = _transformer(n, cr, fr)  # self-attention among the queries + MLP
    block += 2 * _dense(n, cr, cr) + 2 * _dense(p, cr, cr) + _attention(n, p, cr)  # cross
    total += cfg.resampler_depth * block + _dense(n, cr, len(cfg.levels))
    return batch * total


def compact_decoder_pass(cfg: Any, batch: int = 1) -> float:
    """One pass of D_compact (the two-stream MM-DiT), `batch` images (guidance: 2 passes)."""
    n, m = cfg.num_tokens, cfg.target.grid**2
    c, f, v = cfg.decoder_dim, cfg.decoder_mlp_dim, 1
    for level in cfg.target.levels:
        v *= level
    total = _dense(n, len(cfg.levels), c)
    if cfg.mask_ratio_cond:
        total += _dense(1, TIME_FEATURES, c) + _dense(1, c, c)
    for i in range(cfg.decoder_depth):
        last = i == cfg.decoder_depth - 1
        total += _dense(1, c, (2 if last else 6) * c) + _dense(1, c, 6 * c)  # adaLN a, b
        total += 3 * _dense(n + m, c, c)  # QKV of both streams
        total += _attention(m if last else n + m, n + m, c)
        total += _dense(m, c, c) + 2 * _dense(m, c, f)  # stream b: out + MLP
        if not last:
            total += _dense(n, c, c) + 2 * _dense(n, c, f)
    total += _dense(1, c, 2 * c) + _dense(m, c, v)
    return batch * total * (1 if cfg.guidance is None else 2)


def compact_decode(cfg: Any, batch: int = 1, steps: int | None = None) -> float:
    """CompACT decoding: `steps` passes of D_compact, then the target decoder."""
    steps = cfg.decode_steps if steps is None else steps
    return steps * compact_decoder_pass(cfg, batch) + target_decode(cfg.target, batch)


def encode(tok: Any, batch: int = 1) -> float:
    """Encoding FLOPs of either tokenizer object (`kind` read from its config)."""
    cfg = tok.config
    return compact_encode(cfg, batch) if hasattr(cfg, "encoder") else target_encode(cfg, batch)


def decode(tok: Any, batch: int = 1, steps: int | None = None) -> float:
    """Decoding FLOPs of either tokenizer object."""
    cfg = tok.config
    if hasattr(cfg, "encoder"):
        return compact_decode(cfg, batch, steps)
    return target_decode(cfg, batch)


# -- a plan -----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PlanFlops:
    """FLOPs of one `Agent.act` by part (see the module docstring); `total` sums them."""

    encode: float  # the observation, batch 1
    history: float  # world-model per-frame work: history K/V + conditioning, all rows etc.
    iterations: float  # world-model unmasking iterations, all rows, frames, CEM iterations
    decode: float  # pixel cost: the final frames of all rows (0 for the latent cost)

    @property
    def rollout(self) -> float:
        return self.history + self.iterations

    @property
    def total(self) -> float:
        return self.encode + self.rollout + self.decode

    def as_dict(self) -> dict[str, float]:
        return {**dataclasses.asdict(self), "rollout": self.rollout, "total": self.total}


def plan(tok: Any, wm: Any, agent_config: Any, *, agents: int = 1) -> PlanFlops:
    """FLOPs of one `act` of `agents` agents (vmapped) with `agent_config` (`AgentConfig`)."""
    cfg = agent_config
    rows = agents * cfg.population * cfg.rollouts
    roll = nav_rollout(wm.config, rows, cfg.horizon)
    frames = 1 if cfg.final_only else cfg.horizon
    dec = 0.0
    if cfg.cost == "pixel":
        dec = cfg.iterations * decode(tok, rows * frames, cfg.decode_steps)
    return PlanFlops(
        encode=encode(tok, agents),
        history=cfg.iterations * roll["history"],
        iterations=cfg.iterations * roll["iterations"],
        decode=dec,
    )
