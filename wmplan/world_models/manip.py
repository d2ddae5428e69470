"""Manipulation world model: block-causal parallel prediction of future token frames
(CompACT Sec. G.2, Fig. 5, Tab. 6).

One transformer runs over the interleaved sequence

    [z_{t-tau+1}, ..., z_t, a_t, M(z_{t+1}), a_{t+1}, M(z_{t+2}), ..., a_{t+H-1}, M(z_{t+H})]

of L = tau N + H (N + 1) tokens: tau = 2 context frames of N tokens, then per future frame one
action token (the action through a linear layer) followed by the frame's N tokens, masked
(id V) where unknown. Every token gets a token embedding (V + 1 ids, shared by context and
future frames) or the action embedding, plus learned embeddings of its frame index (an action
token takes the index of the frame it predicts), of its token index within the frame (actions
have their own slot N) and of its type (context / action / future).

Attention is block-causal (`block_causal_mask`): context tokens see the context; action
a_{t+i-1} sees everything before it and itself; the tokens of frame t+i see everything up to and
including their own frame (bidirectional within it) and a_{t+i-1}, nothing later. The output at
action token a_{t+i-1} conditions frame t+i's prediction head (adaLN shift/scale of the frame's
normalised token features, then a linear layer to V logits), so all H frames are predicted in
parallel, and the logits of frame t+i depend only on the context, a_t..a_{t+i-1} and frames
t+1..t+i.

Output head (`ManipConfig.head`, as for the nav world model; `fsq_head.OutputHead`): "full"
(default, the paper's) is the linear layer to V logits; "factorized" is a linear layer to
sum(levels) logits, one softmax per FSQ channel, log p(token) = sum_d log p_d(digit_d) (39
outputs instead of 64,000 for CompACT's (8, 8, 8, 5, 5, 5): the 64,000-way head dominates the
compute of the compact sizes on a CPU). Training, decoding and the block-causal structure are
the same for both; only the head's layer, loss and sampler differ.

Because the layout puts everything a frame may see before the next action token, the sequence
for horizon h is a prefix of the one for horizon H (and the mask for h the top-left block of
the mask for H): the model runs at any 1 <= h <= `horizon` with the same weights and gives, for
the first h frames, the logits it gives at the full horizon. Beyond `horizon` `predict` slides
a window (see there).

Training (Sec. G.2, "Training and inference"; MaskGIT): a mask ratio from the cosine schedule,
cross-entropy on the masked future tokens; the context is never masked. Inference: MaskGIT's
confidence-based unmasking over all H N future tokens at once (`maskgit.decode`; the paper uses
100 steps for 14 frames of 16 tokens).

Tab. 6 (manipulation): depth 16, width 1024, MLP 4096, 16 heads, "270M" parameters; with
V = 64,000 our untied input embedding and output head add 2 x 65.5M to the 201M of the blocks
(the paper's count suggests it ties or omits one of them; not stated).
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import jax
import jax.numpy as jnp

from wmplan.nn.layers import cast_dense_weights
from wmplan.world_models import maskgit
from wmplan.world_models.fsq_head import OutputHead

# The config and the network live in manip_config.py and manip_net.py; their names are
# re-exported here so `from wmplan.world_models.manip import ...` and `manip.X` keep working.
from wmplan.world_models.manip_config import _DTYPES as _DTYPES
from wmplan.world_models.manip_config import HEADS as HEADS
from wmplan.world_models.manip_config import PRESETS as PRESETS
from wmplan.world_models.manip_config import ManipConfig
from wmplan.world_models.manip_config import preset as preset
from wmplan.world_models.manip_net import ACTION as ACTION
from wmplan.world_models.manip_net import CONTEXT as CONTEXT
from wmplan.world_models.manip_net import FUTURE as FUTURE
from wmplan.world_models.manip_net import BlockCausalTransformer
from wmplan.world_models.manip_net import _init as _init
from wmplan.world_models.manip_net import _levels as _levels
from wmplan.world_models.manip_net import _position_ids as _position_ids
from wmplan.world_models.manip_net import block_causal_mask as block_causal_mask
from wmplan.world_models.manip_net import sequence_length as sequence_length

# -- validation --------------------------------------------------------------------------------


def _tokens(name: str, x: Any, num_tokens: int, high: int) -> jax.Array:
    """int [B, T, N] -> int32, validated (rank, N, dtype, id range)."""
    x = jnp.asarray(x)
    if x.ndim != 3 or x.shape[-1] != num_tokens or not jnp.issubdtype(x.dtype, jnp.integer):
        raise ValueError(
            f"{name} must be an integer array [B, T, N={num_tokens}]; got {x.dtype} {x.shape}"
        )
    maskgit.check_token_ids(name, x, high)
    return x.astype(jnp.int32)


class ManipWorldModel:
    """Block-causal manipulation world model with the common world-model interface.

    Usage::

        wm = ManipWorldModel(preset("small"))
        params = wm.init(key)
        loss, metrics = wm.loss(params, batch, key)                          # under jax.jit
        predict = jax.jit(wm.predict, static_argnames=("steps",))
        future = predict(params, context, actions, key)                       # i32 [B, H, N]

    Shapes: B batch, tau = `context`, N = `num_tokens`, H future frames, A = `action_dim`,
    V = `vocab_size`, D = len(levels), Lmax = max(levels). No method jits; callers do.

    `logits` returns f32 [B, H, N, V] for the "full" head; for the "factorized" head, the
    per-channel logits f32 [B, H, N, D, Lmax] (channel d's levels in [..., d, :L_d], padding
    at -1e9); `log_probs` turns either into joint log-probabilities f32 [..., V] and
    `token_log_prob` gives the log-probability of given tokens without materialising V.
    """

    def __init__(self, config: ManipConfig):
        self.config = config
        # The head-dependent pieces (tables, log-probs, loss, sampler): fsq_head.OutputHead.
        self.output_head = OutputHead(config.head, config.levels, config.vocab_size)
        self.net = BlockCausalTransformer(
            num_tokens=config.num_tokens,
            vocab_size=config.vocab_size,
            context=config.context,
            max_horizon=config.horizon,
            dim=config.dim,
            depth=config.depth,
            num_heads=config.heads,
            mlp_dim=config.mlp_dim,
            dtype=jnp.dtype(config.dtype),
            out_dim=self.output_head.out_dim,
            token_embed=config.token_embed,
            levels=config.levels,
            action_scale=config.action_scale,
        )

    # -- static facts --------------------------------------------------------------------
    @property
    def num_tokens(self) -> int:
        """N tokens per frame."""
        return self.config.num_tokens

    @property
    def vocab_size(self) -> int:
        """V token ids per position."""
        return self.config.vocab_size

    @property
    def mask_id(self) -> int:
        """Id of a masked (unknown) future token: V."""
        return self.config.vocab_size

    @property
    def context(self) -> int:
        """tau context frames."""
        return self.config.context

    @property
    def horizon(self) -> int:
        """Most future frames per transformer pass (the trained maximum)."""
        return self.config.horizon

    @property
    def action_dim(self) -> int:
        """A action channels."""
        return self.config.action_dim

    @property
    def factorized(self) -> bool:
        """Whether the output head is the factorised per-FSQ-channel one."""
        return self.output_head.factorized

    # -- validation ------------------------------------------------------------------------
    def _context(self, name: str, x: Any) -> jax.Array:
        """int [B, T >= tau, N] -> the last tau frames, int32 [B, tau, N]."""
        x = _tokens(name, x, self.num_tokens, self.vocab_size)
        if x.shape[1] < self.context:
            raise ValueError(
                f"{name} must hold at least tau={self.context} frames [B, T>={self.context}, "
                f"N={self.num_tokens}]; got {x.shape}"
            )
        return x[:, -self.context :]

    def _actions(self, name: str, x: Any, batch: int, max_horizon: int | None) -> jax.Array:
        """float [B, H, A] -> f32, validated (rank, batch, A, 1 <= H <= max_horizon)."""
        x = jnp.asarray(x)
        if x.ndim != 3 or x.shape[0] != batch or x.shape[-1] != self.action_dim or not x.shape[1]:
            raise ValueError(
                f"{name} must have shape [B={batch}, H>=1, A={self.action_dim}]; got {x.shape}"
            )
        if max_horizon is not None and x.shape[1] > max_horizon:
            raise ValueError(
                f"{name} has H={x.shape[1]} frames; one pass takes at most horizon="
                f"{max_horizon} (use predict for longer rollouts)"
            )
        return x.astype(jnp.float32)

    def _future(self, name: str, x: Any, actions: jax.Array, high: int) -> jax.Array:
        x = _tokens(name, x, self.num_tokens, high)
        if x.shape[:2] != actions.shape[:2]:
            raise ValueError(
                f"{name} must have shape [B, H, N] = {(*actions.shape[:2], self.num_tokens)} "
                f"matching the actions; got {x.shape}"
            )
        return x

    # -- params --------------------------------------------------------------------------
    def init(self, key: jax.Array) -> dict[str, Any]:
        """Params of the transformer (shapes do not depend on the batch or horizon used)."""
        n = self.num_tokens
        context = jnp.zeros((1, self.context, n), jnp.int32)
        actions = jnp.zeros((1, 1, self.action_dim), jnp.float32)
        future = jnp.full((1, 1, n), self.mask_id, jnp.int32)
        return self.net.init(key, context, actions, future)["params"]

    # -- model ---------------------------------------------------------------------------
    def logits(
        self,
        params: dict[str, Any],
        context: jax.Array,
        actions: jax.Array,
        future_tokens: jax.Array,
    ) -> jax.Array:
        """One block-causal pass.

        Args:
          params: from `init`.
          context: int [B, T >= tau, N] known frames z_{..t}; the last tau are used.
          actions: f32 [B, H, A] a_t..a_{t+H-1}, 1 <= H <= `horizon`.
          future_tokens: int [B, H, N] z_{t+1..t+H}, `mask_id` where unknown.

        Returns:
          "full" head: f32 [B, H, N, V]; "factorized": per-channel f32 [B, H, N, D, Lmax].
          Frame i's logits depend only on the context, actions[:, :i+1] and
          future_tokens[:, :i+1].
        """
        context = self._context("context", context)
        actions = self._actions("actions", actions, context.shape[0], self.horizon)
        future = self._future("future_tokens", future_tokens, actions, self.vocab_size + 1)
        return self.output_head.logits(self.net.apply({"params": params}, context, actions, future))

    def context_kv(
        self, params: dict[str, Any], context: jax.Array
    ) -> tuple[tuple[jax.Array, jax.Array], ...]:
        """The keys and values of the context's positions in every layer: `depth` pairs
        [B, tau N, heads, dim / heads] (compute dtype).

        The context's positions attend only to the context, so these do not depend on the
        actions or the future tokens: `predict` computes them once a window and runs each
        unmasking iteration on the future's positions alone (`BlockCausalTransformer`).
        """
        return self.net.apply({"params": params}, self._context("context", context))

    def log_probs(self, logits: jax.Array) -> jax.Array:
        """Joint log-probabilities f32 [..., V] from `logits` of either head (materialises V
        per token: for small V, tests and analysis)."""
        return self.output_head.log_probs(logits)

    def token_log_prob(self, logits: jax.Array, tokens: jax.Array) -> jax.Array:
        """log p(tokens) f32 [...] from `logits` of either head and tokens int [...] in [0, V)."""
        return self.output_head.token_log_prob(logits, tokens)

    def loss(
        self, params: dict[str, Any], batch: dict[str, jax.Array], key: jax.Array
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """MaskGIT loss on the future frames (CompACT Sec. G.2, "Training and inference").

        With `config.mask_per_frame` (default) each future frame of each example draws its own
        ratio from the schedule (and masks at least one token); otherwise one ratio per example
        is applied to all H N future tokens. Per frame is the default because inference
        unmasks the most confident tokens first, and the block-causal model is most confident
        about the earliest frames, so decoding passes through states where early frames are
        nearly clean and later ones mostly masked; independent per-frame ratios train on such
        states (the "diffusion forcing" reading of Sec. G.2: frames with fewer masked tokens
        act as cleaner conditioning), while a single ratio gives every frame about the same
        masked fraction. The context is never masked.

        Args:
          params: from `init`.
          batch: ``{"context": int [B, tau, N], "actions": f32 [B, H, A], "future": int
            [B, H, N]}`` with ids in [0, V) and 1 <= H <= `horizon`.
          key: PRNG key (ratios and masks).

        Returns:
          (loss f32 [], metrics {"loss" (nats per masked future token), "accuracy" (masked
          future tokens whose argmax is right; all channels right for the factorised head),
          "mask_ratio"}).
        """
        for field in ("context", "actions", "future"):
            if field not in batch:
                raise ValueError(
                    f"batch must have keys 'context', 'actions', 'future'; no {field!r}"
                )
        context = self._context("batch['context']", batch["context"])
        actions = self._actions(
            "batch['actions']", batch["actions"], context.shape[0], self.horizon
        )
        future = self._future("batch['future']", batch["future"], actions, self.vocab_size)
        b, h, n = future.shape
        k_ratio, k_mask = jax.random.split(key)
        method = self.config.mask_method
        if self.config.mask_per_frame:
            ratio = maskgit.sample_mask_ratio(k_ratio, (b, h), method)  # f32 [B, H]
            mask = maskgit.random_mask(k_mask, (b, h, n), ratio)  # bool [B, H, N]
        else:
            ratio = maskgit.sample_mask_ratio(k_ratio, (b,), method)  # f32 [B]
            mask = maskgit.random_mask(k_mask, (b, h * n), ratio).reshape(b, h, n)
        inputs = maskgit.apply_mask(future, mask, self.mask_id)
        logits = self.output_head.logits(
            self.net.apply({"params": params}, context, actions, inputs)
        )
        loss, accuracy = self.output_head.cross_entropy(logits, future, mask)
        metrics = {
            "loss": loss,
            "accuracy": accuracy,
            "mask_ratio": jnp.mean(mask.astype(jnp.float32)),
        }
        return loss, metrics

    # -- inference -----------------------------------------------------------------------
    def _decode_window(self, params, context, actions, key, steps, temperature):
        """MaskGIT decoding of h <= horizon frames at once: i32 [B, h, N]."""
        b, h, _ = actions.shape
        n, head = self.num_tokens, self.output_head
        context_kv = self.context_kv(params, context)  # once a window, not every iteration

        def tokens_to_logits(tokens):  # i32 [B, h N] -> f32 [B, h N, V] | [B, h N, D, Lmax]
            future = tokens.reshape(b, h, n)
            out = self.net.apply(
                {"params": params}, context, actions, future, context_kv=context_kv
            )
            return head.logits(out.reshape(b, h * n, head.out_dim))

        init = jnp.full((b, h * n), self.mask_id, jnp.int32)
        tokens = maskgit.decode(
            key,
            tokens_to_logits,
            init,
            mask_id=self.mask_id,
            num_steps=steps,
            temperature=temperature,
            method=self.config.mask_method,
            choice_temperature=self.config.choice_temperature,
            sample_fn=head.sample_fn,
        )
        return tokens.reshape(b, h, n)

    def predict(
        self,
        params: dict[str, Any],
        context: jax.Array,
        actions: jax.Array,
        key: jax.Array,
        *,
        steps: int | None = None,
        temperature: float | jax.Array | None = None,
    ) -> jax.Array:
        """Future tokens z_{t+1..t+H} given the context and H actions, for any H >= 1.

        H <= `horizon`: one window: all H N future tokens start masked and are unmasked
        together by `maskgit.decode` (`steps` iterations, `key`).

        H > `horizon` (sliding window): H = K horizon + R. Window k = 0..K-1 predicts frames
        k horizon + 1 .. (k + 1) horizon from actions[:, k horizon : (k + 1) horizon] with
        the last tau frames of [context, frames predicted so far] as its context (frame
        indices restart at 0 for each window), decoded with `steps` iterations and key
        ``split(key, K + (R > 0))[k]``; the K full windows run under one `lax.scan`, and a
        final window of R frames (same rule, the last key) follows when R > 0. So
        ``predict(..., H=2 horizon)`` equals chaining two calls by hand with those keys.

        Args:
          params: from `init`.
          context: int [B, T >= tau, N]; the last tau frames are used.
          actions: f32 [B, H, A].
          key: PRNG key.
          steps: MaskGIT steps per window (static; default `config.decode_steps`).
          temperature: sampling temperature, scalar or [B] (traced; 0 = greedy; default
            `config.temperature`).

        Returns:
          i32 [B, H, N] in [0, V).
        """
        return self._predict(params, context, actions, key, steps, temperature, "context")

    def _predict(self, params, context, actions, key, steps, temperature, context_name):
        """`predict`, with the name the context argument has in the caller's signature."""
        steps = self.config.decode_steps if steps is None else steps
        if isinstance(steps, bool) or not isinstance(steps, numbers.Integral) or steps < 1:
            raise ValueError(f"steps must be a static int >= 1; got {steps!r}")
        temperature = self.config.temperature if temperature is None else temperature
        context = self._context(context_name, context)
        actions = self._actions("actions", actions, context.shape[0], None)
        params = cast_dense_weights(params, self.config.dtype)  # once, not every iteration
        b, h, a = actions.shape
        w, tau = self.horizon, self.context
        if h <= w:
            return self._decode_window(params, context, actions, key, steps, temperature)

        full, rest = divmod(h, w)
        keys = jax.random.split(key, full + (rest > 0))

        def window(ctx, inputs):  # ctx i32 [B, tau, N]; actions f32 [B, w, A]
            acts, k = inputs
            frames = self._decode_window(params, ctx, acts, k, steps, temperature)
            ctx = jnp.concatenate([ctx, frames], axis=1)[:, -tau:]
            return ctx, frames

        chunks = jnp.moveaxis(actions[:, : full * w].reshape(b, full, w, a), 1, 0)
        ctx, frames = jax.lax.scan(window, context, (chunks, keys[:full]))  # [K, B, w, N]
        out = jnp.moveaxis(frames, 0, 1).reshape(b, full * w, self.num_tokens)
        if rest:
            _, last = window(ctx, (actions[:, full * w :], keys[full]))
            out = jnp.concatenate([out, last], axis=1)
        return out

    def rollout(
        self,
        params: dict[str, Any],
        history: jax.Array,
        actions: jax.Array,
        key: jax.Array,
        *,
        steps: int | None = None,
        temperature: float | jax.Array | None = None,
    ) -> jax.Array:
        """`predict` under the world-model interface name: history int [B, T >= tau, N],
        actions f32 [B, H, A] -> i32 [B, H, N] (the planner's rollout_fn, as for nav)."""
        return self._predict(params, history, actions, key, steps, temperature, "history")

    def step(
        self,
        params: dict[str, Any],
        history: jax.Array,
        action: jax.Array,
        key: jax.Array,
        *,
        steps: int | None = None,
        temperature: float | jax.Array | None = None,
    ) -> jax.Array:
        """One frame: history int [B, T >= tau, N], action f32 [B, A] -> i32 [B, N]
        (= `rollout` with H = 1 and the same key)."""
        action = jnp.asarray(action)
        if action.ndim != 2 or action.shape[-1] != self.action_dim:
            raise ValueError(f"action must have shape [B, A={self.action_dim}]; got {action.shape}")
        out = self._predict(params, history, action[:, None], key, steps, temperature, "history")
        return out[:, 0]


def num_params(params: Any) -> int:
    """Number of scalars in a params tree."""
    return sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(params))
