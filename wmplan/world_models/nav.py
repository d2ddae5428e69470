"""Navigation world model: an action-conditioned masked-token CDiT over compact tokens
(CompACT Sec. G.1, Fig. 4, Tab. 6; architecture after NWM's CDiT, Bar et al. 2025).

Predicts the next frame's N tokens z_{t+1} from a history window z_{t-tau+1..t} (tau = 4
frames of N tokens) and the action a_t = (dx, dy, dyaw):

  history i32 [B, tau, N] --(history mask M: some tokens -> mask id V)--> embed over V + 1 ids
      + token position + frame position  ->  per layer: LN -> K, V   (the "history cache")
  future  i32 [B, N] (mask id V where unknown) -> embed + token position + future-frame position
  cond = MLP(action / action_scale) + MLP(sincos(rel_time))  (rel_time f32 [B], default 1 ahead)
  depth x CDiT block, each adaLN-Zero-modulated by cond:
      x += g1 * SelfAttn(mod(LN(x)))                    over the N future tokens
      x += g2 * CrossAttn(q = mod(LN(x)), K, V)         to the tau * N history tokens
      x += g3 * FFN(mod(LN(x)))
  final adaLN + head: "full" Dense to V logits (the exact 64,000-way softmax), or "factorized"
  one softmax per FSQ channel (sum(levels) logits; log p(token) = sum_d log p_d(digit_d));
  both heads' tables, log-probs, loss and sampler are `fsq_head.OutputHead`'s.

Deviation from NWM's CDiT: NWM also adaLN-modulates the context frames before its
cross-attention, which makes the history's keys/values depend on the action. Here they do
not, so they are computed once per history (`history_cache`) and reused by every MaskGIT
unmasking step and by every candidate action the CEM planner evaluates from that history
(a cache of batch Bh serves queries of batch Bh * M; row b * M + m reads cache row b).

Training (`loss`): MaskGIT on the future tokens (ratio from the cosine schedule, CE on the
masked positions), plus history masking after diffusion forcing (Sec. G.1): with probability
`history_mask_prob` an example's history is masked, each frame with its own ratio
r ~ U[0, history_mask_max_ratio), each token of the frame independently with probability r.
Inference (`step`, `rollout`): each history token is masked with probability
`history_mask_infer` (paper: 20%; 0 disables), drawn from the step's key; then
`maskgit.decode` unmasks the future from all-mask in `decode_steps` steps (paper: 8 for 16
tokens, 4 for 8).

Usage::

    wm = NavWorldModel(preset("small"))
    params = jax.jit(wm.init)(key)
    grads = jax.grad(lambda p: wm.loss(p, batch, key)[0])(params)
    step = jax.jit(wm.step, static_argnames=("steps",))
    next_tokens = step(params, history, action, key)                 # i32 [B, N]
    frames = jax.jit(wm.rollout)(params, history, actions, key)      # i32 [B, H, N]
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp

from wmplan.nn.layers import cast_dense_weights
from wmplan.world_models import maskgit
from wmplan.world_models.fsq_head import OutputHead

# The config and the network live in nav_config.py and nav_net.py; their names are
# re-exported here so `from wmplan.world_models.nav import ...` and `nav.X` keep working.
from wmplan.world_models.nav_config import _DTYPES as _DTYPES
from wmplan.world_models.nav_config import HEADS as HEADS
from wmplan.world_models.nav_config import PRESETS as PRESETS
from wmplan.world_models.nav_config import NavConfig
from wmplan.world_models.nav_config import preset as preset
from wmplan.world_models.nav_net import _TIME_FEATURES as _TIME_FEATURES
from wmplan.world_models.nav_net import CDiTBlock as CDiTBlock
from wmplan.world_models.nav_net import FrameCondition, HistoryCache, NavCDiT
from wmplan.world_models.nav_net import _cross_attention as _cross_attention
from wmplan.world_models.nav_net import _dense_init as _dense_init
from wmplan.world_models.nav_net import _init as _init

# -- validation ----------------------------------------------------------------------------------


def _int_array(name: str, x: Any, expected: str, shape_ok) -> jax.Array:
    shape, dtype = getattr(x, "shape", None), getattr(x, "dtype", None)
    if shape is None or not shape_ok(tuple(shape)):
        raise ValueError(f"{name} must be {expected}; got shape {shape}")
    if not jnp.issubdtype(dtype, jnp.integer):
        raise ValueError(f"{name} must be {expected}; got dtype {dtype}")
    return x


# -- the world model ---------------------------------------------------------------------------


class NavWorldModel:
    """The CompACT navigation world model (see the module docstring).

    All methods are pure functions of their arguments (jittable; `steps` is static). Shapes:
    B batch, tau = `context`, N = `num_tokens`, V = `vocab_size`, A = `action_dim`,
    D = len(levels), Lmax = max(levels).

    `logits` returns f32 [B, N, V] for the "full" head; for the "factorized" head, the
    per-channel logits f32 [B, N, D, Lmax] (channel d's levels in [..., d, :L_d], padding
    at -1e9); `log_probs` turns either into joint log-probabilities f32 [B, N, V] and
    `token_log_prob` gives the log-probability of given tokens without materialising V.
    """

    def __init__(self, config: NavConfig):
        self.config = config
        # The head-dependent pieces (tables, log-probs, loss, sampler): fsq_head.OutputHead.
        self.output_head = OutputHead(config.head, config.levels, config.vocab_size)
        self.fsq = self.output_head.fsq
        self.net = NavCDiT(
            num_tokens=config.num_tokens,
            context=config.context,
            vocab_size=config.vocab_size,
            out_dim=self.output_head.out_dim,
            dim=config.dim,
            depth=config.depth,
            num_heads=config.heads,
            mlp_dim=config.mlp_dim,
            dtype=jnp.dtype(config.dtype),
            attention=config.attention,
            last_frame_hint=config.last_frame_hint,
            token_embed_kind=config.token_embed,
            levels=config.levels,
            action_scale=config.action_scale,
        )

    # -- static facts ------------------------------------------------------------------------
    @property
    def num_tokens(self) -> int:
        return self.config.num_tokens

    @property
    def vocab_size(self) -> int:
        return self.config.vocab_size

    @property
    def mask_id(self) -> int:
        """The mask token id, V (outside the vocabulary)."""
        return self.config.vocab_size

    @property
    def context(self) -> int:
        return self.config.context

    @property
    def action_dim(self) -> int:
        return self.config.action_dim

    @property
    def factorized(self) -> bool:
        return self.config.head == "factorized"

    # -- boundary checks -----------------------------------------------------------------------
    def _history(self, history: Any, name: str = "history") -> jax.Array:
        tau, n = self.context, self.num_tokens
        _int_array(
            name,
            history,
            f"int [B, tau={tau}, N={n}] (the last {tau} frames of {n} tokens)",
            lambda s: len(s) == 3 and s[1:] == (tau, n),
        )
        maskgit.check_token_ids(name, history, self.vocab_size, "token ids")
        return jnp.asarray(history).astype(jnp.int32)

    def _tokens(self, tokens: Any, batch: int, name: str, *, allow_mask: bool) -> jax.Array:
        n = self.num_tokens
        _int_array(name, tokens, f"int [B={batch}, N={n}]", lambda s: s == (batch, n))
        hi = self.vocab_size + 1 if allow_mask else self.vocab_size
        maskgit.check_token_ids(
            name, tokens, hi, "token ids (mask id V allowed)" if allow_mask else "token ids"
        )
        return jnp.asarray(tokens).astype(jnp.int32)

    def _action(self, action: Any, history_batch: int, name: str = "action") -> jax.Array:
        """f32 [B, A] with B a multiple of the history batch."""
        shape = getattr(action, "shape", None)
        a = self.action_dim
        if shape is None or len(shape) != 2 or shape[1] != a:
            raise ValueError(f"{name} must be f32 [B, A={a}]; got shape {shape}")
        if shape[0] % history_batch:
            raise ValueError(
                f"{name} batch {shape[0]} must be a multiple of the history batch "
                f"{history_batch} (row b * M + m uses history row b)"
            )
        return jnp.asarray(action).astype(jnp.float32)

    def _rel_time(self, rel_time: Any, batch: int) -> jax.Array:
        if rel_time is None:
            return jnp.ones((batch,), jnp.float32)
        rel_time = jnp.asarray(rel_time, jnp.float32)
        if rel_time.ndim == 0:
            return jnp.broadcast_to(rel_time, (batch,))
        if rel_time.shape != (batch,):
            raise ValueError(f"rel_time must be a scalar or f32 [B={batch}]; got {rel_time.shape}")
        return rel_time

    def _history_mask(self, history_mask: Any, shape: tuple[int, ...]) -> jax.Array | None:
        if history_mask is None:
            return None
        if getattr(history_mask, "shape", None) != shape or history_mask.dtype != jnp.bool_:
            raise ValueError(
                f"history_mask must be bool {list(shape)} (True = masked); got "
                f"{getattr(history_mask, 'dtype', None)} {getattr(history_mask, 'shape', None)}"
            )
        return history_mask

    # -- network -------------------------------------------------------------------------------
    def init(self, key: jax.Array) -> dict[str, Any]:
        """Parameters (the flax "params" collection) from a PRNG key."""
        tau, n = self.context, self.num_tokens
        history = jnp.zeros((1, tau, n), jnp.int32)
        tokens = jnp.full((1, n), self.mask_id, jnp.int32)
        action = jnp.zeros((1, self.action_dim), jnp.float32)
        variables = self.net.init(key, history, tokens, action, jnp.ones((1,), jnp.float32))
        return dict(variables["params"])

    def history_cache(
        self, params: dict[str, Any], history: jax.Array, *, history_mask: jax.Array | None = None
    ) -> HistoryCache:
        """Per-layer keys/values of the history (computed once per history window).

        Args:
          params: from `init`.
          history: int [Bh, tau, N] token ids in [0, V).
          history_mask: optional bool [Bh, tau, N]; True positions are replaced by the mask id.

        Returns:
          `HistoryCache` with k, v: L arrays [Bh, H, tau * N, Dh]; it serves any query batch
          B = Bh * M (row b * M + m attends to history row b).
        """
        history = self._history(history)
        history_mask = self._history_mask(history_mask, history.shape)
        if history_mask is not None:
            history = maskgit.apply_mask(history, history_mask, self.mask_id)
        k, v, hint = self.net.apply({"params": params}, history, method=NavCDiT.history_kv)
        return HistoryCache(k=k, v=v, hint=hint)

    def logits_from_cache(
        self,
        params: dict[str, Any],
        cache: HistoryCache,
        action: jax.Array,
        tokens: jax.Array,
        *,
        rel_time: jax.Array | float | None = None,
    ) -> jax.Array:
        """Logits of the future tokens given a `history_cache` (see `logits` for shapes).

        action f32 [B, A] and tokens int [B, N] (mask id where unknown) with B a multiple of
        the cache's batch; rel_time f32 [] or [B] (default 1.0).
        """
        cond = self.condition(params, self._action(action, cache.batch), rel_time=rel_time)
        return self.logits_conditioned(params, cache, cond, tokens)

    def condition(
        self,
        params: dict[str, Any],
        action: jax.Array,
        *,
        rel_time: jax.Array | float | None = None,
    ) -> FrameCondition:
        """The adaLN modulations of one frame's prediction: action f32 [B, A], rel_time f32
        [] or [B] (default 1.0) -> `FrameCondition` of B rows. A frame's unmasking iterations
        share it: it depends on neither the history nor the future tokens."""
        action = self._action(action, 1)
        rel_time = self._rel_time(rel_time, action.shape[0])
        return self.net.apply({"params": params}, action, rel_time, method=NavCDiT.condition)

    def logits_conditioned(
        self,
        params: dict[str, Any],
        cache: HistoryCache,
        cond: FrameCondition,
        tokens: jax.Array,
    ) -> jax.Array:
        """One unmasking iteration: logits of tokens int [B, N] (mask id where unknown) from
        a `history_cache` and a `condition` of B rows (B a multiple of the cache's batch)."""
        b = cond.final[0].shape[0]
        if b % cache.batch:
            raise ValueError(
                f"cond has {b} rows, not a multiple of the cache's batch {cache.batch}"
            )
        tokens = self._tokens(tokens, b, "tokens", allow_mask=True)
        out = self.net.apply(
            {"params": params},
            tokens,
            cond,
            cache.k,
            cache.v,
            cache.hint,
            method=NavCDiT.conditioned_logits,
        )
        return self.output_head.logits(out)

    def inference_params(self, params: dict[str, Any]) -> dict[str, Any]:
        """`params` as the rollout uses them: dense and embedding weights in the compute
        dtype, cast once per rollout rather than in every unmasking iteration (114 convert
        kernels an iteration of the bfloat16 `paper` plan, compiled for an H100); the same
        logits (`wmplan.nn.layers.cast_dense_weights`). A no-op in float32."""
        return cast_dense_weights(params, self.config.dtype)

    def logits(
        self,
        params: dict[str, Any],
        history: jax.Array,
        action: jax.Array,
        tokens: jax.Array,
        *,
        rel_time: jax.Array | float | None = None,
        history_mask: jax.Array | None = None,
    ) -> jax.Array:
        """One forward pass.

        Args:
          params: from `init`.
          history: int [Bh, tau, N] token ids in [0, V).
          action: f32 [B, A], B a multiple of Bh (usually B = Bh).
          tokens: int [B, N] future tokens, the mask id V where unknown.
          rel_time: f32 [] or [B] time offset of the predicted frame (default 1.0).
          history_mask: optional bool [Bh, tau, N], True = history token masked.

        Returns:
          "full" head: f32 [B, N, V]; "factorized": per-channel f32 [B, N, D, Lmax].
        """
        history = self._history(history)
        b = self._action(action, history.shape[0]).shape[0]  # validate before any compute
        self._tokens(tokens, b, "tokens", allow_mask=True)
        self._rel_time(rel_time, b)
        cache = self.history_cache(params, history, history_mask=history_mask)
        return self.logits_from_cache(params, cache, action, tokens, rel_time=rel_time)

    def log_probs(self, logits: jax.Array) -> jax.Array:
        """Joint log-probabilities f32 [..., V] from `logits` of either head.

        For the factorised head, log p(token) = sum_d log_softmax(channel d)[digit_d].
        Materialises V per token: meant for small V, tests and analysis, not the planner.
        """
        return self.output_head.log_probs(logits)

    def token_log_prob(self, logits: jax.Array, tokens: jax.Array) -> jax.Array:
        """log p(tokens) f32 [...] from `logits` of either head and tokens int [...] in [0, V)."""
        return self.output_head.token_log_prob(logits, tokens)

    # -- training ------------------------------------------------------------------------------
    def train_history_mask(self, key: jax.Array, batch: int) -> jax.Array:
        """Diffusion-forcing history mask for training: bool [B, tau, N] (True = masked).

        An example is masked with probability `history_mask_prob`; each of its frames draws
        r ~ U[0, history_mask_max_ratio) and masks each token with probability r.
        """
        cfg, tau, n = self.config, self.context, self.num_tokens
        # One uniform draw sliced three ways: every random call site costs CPU compile time.
        u = jax.random.uniform(key, (batch * (1 + tau + tau * n),))
        apply = u[:batch] < cfg.history_mask_prob  # bool [B]
        ratio = u[batch : batch * (1 + tau)].reshape(batch, tau) * cfg.history_mask_max_ratio
        tokens_u = u[batch * (1 + tau) :].reshape(batch, tau, n)
        return (tokens_u < ratio[..., None]) & apply[:, None, None]

    def inference_history_mask(self, key: jax.Array, batch: int) -> jax.Array | None:
        """bool [B, tau, N], each token masked with probability `history_mask_infer`; None
        when that is 0. Deterministic given the key."""
        p = self.config.history_mask_infer
        if p == 0:
            return None
        shape = (batch, self.context, self.num_tokens)
        return (jax.random.uniform(key, (math.prod(shape),)) < p).reshape(shape)

    def loss(
        self, params: dict[str, Any], batch: dict[str, jax.Array], key: jax.Array
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """Masked generative loss on the next frame with a randomly masked history.

        Args:
          params: from `init`.
          batch: ``{"history": int [B, tau, N], "action": f32 [B, A], "next": int [B, N]}``
            and optionally ``"rel_time": f32 [B]`` (default 1.0); token ids in [0, V).
          key: PRNG key (future mask ratio and positions, history mask).

        Returns:
          (loss f32 [], metrics of f32 []: loss (nats per masked token), accuracy (masked
          tokens whose argmax is right; all channels right for the factorised head),
          mask_ratio (fraction of future tokens masked), history_mask_ratio).
        """
        for name in ("history", "action", "next"):
            if name not in batch:
                raise ValueError(f"batch must have keys history, action, next; missing {name!r}")
        history = self._history(batch["history"], "batch['history']")
        b = history.shape[0]
        action = self._action(batch["action"], b, "batch['action']")
        if action.shape[0] != b:
            raise ValueError(f"batch['action'] must have batch {b}; got {action.shape[0]}")
        targets = self._tokens(batch["next"], b, "batch['next']", allow_mask=False)
        rel_time = self._rel_time(batch.get("rel_time"), b)

        k_ratio, k_mask, k_history = jax.random.split(key, 3)
        ratio = maskgit.sample_mask_ratio(k_ratio, (b,), self.config.mask_method)
        mask = maskgit.random_mask(k_mask, (b, self.num_tokens), ratio)  # bool [B, N]
        inputs = maskgit.apply_mask(targets, mask, self.mask_id)
        history_mask = self.train_history_mask(k_history, b)
        logits = self.logits(
            params, history, action, inputs, rel_time=rel_time, history_mask=history_mask
        )
        loss, accuracy = self.output_head.cross_entropy(logits, targets, mask)
        metrics = {
            "loss": loss,
            "accuracy": accuracy,
            "mask_ratio": jnp.mean(mask.astype(jnp.float32)),
            "history_mask_ratio": jnp.mean(history_mask.astype(jnp.float32)),
        }
        return loss, metrics

    # -- inference -----------------------------------------------------------------------------
    def step_from_cache(
        self,
        params: dict[str, Any],
        cache: HistoryCache,
        action: jax.Array,
        key: jax.Array,
        *,
        steps: int | None = None,
        temperature: jax.Array | float | None = None,
        rel_time: jax.Array | float | None = None,
    ) -> jax.Array:
        """MaskGIT-decode the next frame from a `history_cache`: action f32 [B, A] (B a
        multiple of the cache batch) -> tokens i32 [B, N] in [0, V). See `step`."""
        cfg = self.config
        steps = cfg.num_decode_steps if steps is None else steps
        temperature = cfg.temperature if temperature is None else temperature
        action = self._action(action, cache.batch)
        b = action.shape[0]
        params = self.inference_params(params)
        cond = self.condition(params, action, rel_time=rel_time)  # once a frame

        def tokens_to_logits(tokens):  # cache and cond are closed over: computed outside
            return self.logits_conditioned(params, cache, cond, tokens)

        return maskgit.decode(
            key,
            tokens_to_logits,
            jnp.full((b, self.num_tokens), self.mask_id, jnp.int32),
            mask_id=self.mask_id,
            num_steps=steps,
            temperature=temperature,
            method=cfg.mask_method,
            choice_temperature=cfg.choice_temperature,
            sample_fn=self.output_head.sample_fn,
        )

    def step(
        self,
        params: dict[str, Any],
        history: jax.Array,
        action: jax.Array,
        key: jax.Array,
        *,
        steps: int | None = None,
        temperature: jax.Array | float | None = None,
        rel_time: jax.Array | float | None = None,
    ) -> jax.Array:
        """Predict z_{t+1}: mask `history_mask_infer` of the history, cache it, unmask.

        Args:
          params: from `init`.
          history: int [Bh, tau, N] token ids in [0, V), oldest frame first.
          action: f32 [B, A], B a multiple of Bh (candidates sharing a history share its
            cache and its history mask).
          key: PRNG key, split into (history mask, decoding).
          steps: unmasking steps (static; default `config.num_decode_steps`).
          temperature: sampling temperature (traced; default `config.temperature`).
          rel_time: f32 [] or [B] (default 1.0).

        Returns:
          i32 [B, N] next-frame tokens in [0, V).
        """
        history = self._history(history)
        self._rel_time(rel_time, self._action(action, history.shape[0]).shape[0])
        key_history, key_decode = jax.random.split(key)
        history_mask = self.inference_history_mask(key_history, history.shape[0])
        cache = self.history_cache(params, history, history_mask=history_mask)
        return self.step_from_cache(
            params,
            cache,
            action,
            key_decode,
            steps=steps,
            temperature=temperature,
            rel_time=rel_time,
        )

    def rollout(
        self,
        params: dict[str, Any],
        history: jax.Array,
        actions: jax.Array,
        key: jax.Array,
        *,
        steps: int | None = None,
        temperature: jax.Array | float | None = None,
    ) -> jax.Array:
        """Autoregressive rollout: `lax.scan` of `step` over a sliding history window.

        Step t uses ``jax.random.fold_in(key, t)``, so a length-1 rollout equals
        ``step(params, history, actions[:, 0], fold_in(key, 0))`` and the first k frames do
        not depend on later actions or on the horizon.

        Args:
          params: from `init`.
          history: int [Bh, tau, N] token ids in [0, V).
          actions: f32 [B, H, A], B a multiple of Bh (each history row is repeated for its
            B / Bh candidates).
          key: PRNG key.
          steps, temperature: as in `step`.

        Returns:
          i32 [B, H, N] predicted frames z_{t+1..t+H}.
        """
        history = self._history(history)
        shape, a = getattr(actions, "shape", None), self.action_dim
        if shape is None or len(shape) != 3 or shape[1] < 1 or shape[2] != a:
            raise ValueError(f"actions must be f32 [B, H >= 1, A={a}]; got shape {shape}")
        self._action(actions[:, 0], history.shape[0], "actions")
        actions = jnp.asarray(actions, jnp.float32)
        b, horizon = shape[0], shape[1]
        history = jnp.repeat(history, b // history.shape[0], axis=0)  # i32 [B, tau, N]
        params = self.inference_params(params)  # once, outside the scan

        def body(window, inputs):
            t, action = inputs
            step_key = jax.random.fold_in(key, t)
            nxt = self.step(params, window, action, step_key, steps=steps, temperature=temperature)
            return jnp.concatenate([window[:, 1:], nxt[:, None]], axis=1), nxt

        xs = (jnp.arange(horizon), jnp.swapaxes(actions, 0, 1))
        _, frames = jax.lax.scan(body, history, xs)  # i32 [H, B, N]
        return jnp.swapaxes(frames, 0, 1)
