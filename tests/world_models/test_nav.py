"""Navigation world model (CompACT Sec. G.1): config checks, shapes and ranges for both heads,
the history cache (and its broadcast over candidates) against the uncached pass, history
sensitivity and masking, rollout = scan of step (length 1, prefix/causality), boundary
errors, the factorised sampler, and a tiny model learning a shift dynamics.

Few distinct programs are compiled (one forward and one inference program per head, one
training scan per head, one evaluation): each test calls them with new values."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from wmplan.world_models import maskgit, nav

_B, _M, _H = 2, 3, 3  # histories, candidates per history, rollout horizon
_TAU, _N, _A, _V = 4, 4, 3, 16
_CONFIGS = {
    "full": nav.preset("tiny", num_tokens=_N, levels=(4, 4), vocab_size=_V),
    # Uneven levels: the per-channel logits are padded (4 | 2 | 2 -> [3, 4]).
    "factorized": nav.preset(
        "tiny", num_tokens=_N, levels=(4, 2, 2), vocab_size=_V, head="factorized"
    ),
    # The last history frame's tokens added to the future's input (through the cache too).
    "hint": nav.preset("tiny", num_tokens=_N, levels=(4, 4), vocab_size=_V, last_frame_hint=True),
}

# Test-only compile-speed knob: XLA's backend optimisations cost more compile time than these
# tiny programs ever run for.
_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})


def _perturb(tree, seed, scale=0.3):
    """Random non-zero weights (host numpy): adaLN-Zero and the zero head make a fresh model
    output constant logits, which would make every sensitivity test vacuous."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda p: np.asarray(p) + scale * rng.normal(size=p.shape), tree)


def _inputs(seed, b=_B):
    rng = np.random.default_rng(seed)
    history = rng.integers(0, _V, (b, _TAU, _N)).astype(np.int32)
    action = rng.normal(size=(b * _M, _A)).astype(np.float32)
    tokens = np.where(rng.random((b * _M, _N)) < 0.5, _V, rng.integers(0, _V, (b * _M, _N)))
    history_mask = rng.random((b, _TAU, _N)) < 0.2
    return history, action, tokens.astype(np.int32), history_mask


def _build(head):
    wm = nav.NavWorldModel(_CONFIGS[head])
    params = _jit(wm.init)(jax.random.key(0))
    perturbed = _perturb(params, 1)

    @_jit
    def forward(p, history, action, tokens, history_mask, rel_time):
        """Uncached logits for each candidate vs. the cache of batch Bh and of batch 1."""
        uncached = wm.logits(
            p,
            jnp.repeat(history, _M, axis=0),
            action,
            tokens,
            rel_time=rel_time,
            history_mask=jnp.repeat(history_mask, _M, axis=0),
        )
        cache = wm.history_cache(p, history, history_mask=history_mask)
        cached = wm.logits_from_cache(p, cache, action, tokens, rel_time=rel_time)
        cache1 = wm.history_cache(p, history[:1], history_mask=history_mask[:1])
        cached1 = wm.logits_from_cache(p, cache1, action[:_M], tokens[:_M], rel_time=rel_time[:_M])
        return uncached, cached, cached1

    @_jit
    def infer(p, history, actions, key):
        return {
            "step": wm.step(p, history, actions[:, 0], jax.random.fold_in(key, 0)),
            "rollout1": wm.rollout(p, history, actions[:, :1], key),
            "rollout": wm.rollout(p, history, actions, key),
        }

    return wm, params, perturbed, forward, infer


_BUILT = {}  # head -> _build(head): each head's programs compile once for the whole file


def _built(head):
    if head not in _BUILT:
        _BUILT[head] = _build(head)
    return _BUILT[head]


@pytest.fixture(scope="module", params=sorted(_CONFIGS))
def model(request):
    return _built(request.param)


@pytest.fixture(scope="module")
def full():
    return _built("full")


# -- config --------------------------------------------------------------------------------------


def test_presets_and_config_validation():
    small, paper, tiny = nav.preset("small"), nav.preset("paper"), nav.preset("tiny")
    assert nav.PRESETS == ("tiny", "small", "paper")
    assert (paper.depth, paper.dim, paper.mlp_dim, paper.heads) == (12, 768, 3072, 12)  # Tab. 6
    assert (paper.context, paper.action_dim, paper.vocab_size) == (4, 3, 64_000)
    # Paper: 8 decoding steps for 16 tokens, 4 for 8 tokens.
    assert small.num_decode_steps == 8 and tiny.num_decode_steps == 4
    assert dataclasses.replace(tiny, decode_steps=2).num_decode_steps == 2
    assert paper.history_mask_infer == 0.2
    bad = [
        (dict(dim=30, heads=4), "NavConfig.dim"),
        (dict(head="mixture"), "NavConfig.head"),
        (dict(head="factorized", levels=(4, 4)), "NavConfig.levels"),
        (dict(levels=(4, 1)), "NavConfig.levels"),
        (dict(history_mask_infer=1.0), "NavConfig.history_mask_infer"),
        (dict(history_mask_prob=-0.1), "NavConfig.history_mask_prob"),
        (dict(decode_steps=0), "NavConfig.decode_steps"),
        (dict(num_tokens=0), "NavConfig.num_tokens"),
        (dict(mask_method="exp"), "NavConfig.mask_method"),
        (dict(dtype="float16"), "NavConfig.dtype"),
        (dict(temperature=-1.0), "NavConfig.temperature"),
        (dict(attention="flash"), "NavConfig.attention"),
        (dict(attention="cudnn"), 'attention="cudnn" needs dtype="bfloat16"'),
        (dict(last_frame_hint="yes"), "NavConfig.last_frame_hint must be a bool"),
    ]
    for overrides, match in bad:
        with pytest.raises(ValueError, match=match):
            nav.preset("tiny", **overrides)
    with pytest.raises(ValueError, match="preset"):
        nav.preset("huge")


def test_attention_implementation_reaches_every_block():
    """`attention` picks the kernels of both attentions of every block, not the parameters:
    the cuDNN model binds the XLA model's parameters, and tracing it on a machine without
    cuDNN fails in JAX's cuDNN attention (so the choice reaches the kernels)."""
    assert nav.preset("tiny").attention == "xla"
    xla = nav.NavWorldModel(nav.preset("tiny", dtype="bfloat16"))
    cudnn = nav.NavWorldModel(nav.preset("tiny", dtype="bfloat16", attention="cudnn"))
    assert (xla.net.attention, cudnn.net.attention) == ("xla", "cudnn")
    variables = {"params": xla.init(jax.random.key(0))}
    blocks = cudnn.net.bind(variables).blocks
    assert len(blocks) == 2 and all(b.attention == "cudnn" for b in blocks)
    assert all(b.self_attn.implementation == "cudnn" for b in blocks)
    history = jnp.zeros((1, xla.context, xla.num_tokens), jnp.int32)
    tokens = jnp.full((1, xla.num_tokens), xla.mask_id, jnp.int32)
    action, rel_time = jnp.zeros((1, xla.action_dim)), jnp.zeros((1,))
    args = (history, tokens, action, rel_time)
    jax.eval_shape(lambda v: xla.net.apply(v, *args), variables)  # XLA: traces on a CPU
    if jax.default_backend() == "cpu":
        with pytest.raises(RuntimeError, match="cuDNN"):
            jax.eval_shape(lambda v: cudnn.net.apply(v, *args), variables)


# -- shapes, cache, sensitivity ------------------------------------------------------------------


def test_shapes_dtypes_and_ranges(model):
    wm, _, perturbed, forward, infer = model
    history, action, tokens, history_mask = _inputs(0)
    logits, _, _ = forward(perturbed, history, action, tokens, history_mask, np.ones(_B * _M))
    if wm.factorized:  # per-channel logits, padded to max(levels)
        assert logits.shape == (_B * _M, _N, 3, 4) and logits.dtype == jnp.float32
        assert np.all(np.asarray(logits)[..., 1:, 2:] <= -1e8)  # the padding of levels 2, 2
    else:
        assert logits.shape == (_B * _M, _N, _V) and logits.dtype == jnp.float32
    logp = wm.log_probs(logits)  # joint log-probabilities either way
    assert logp.shape == (_B * _M, _N, _V)
    np.testing.assert_allclose(np.exp(logp).sum(-1), 1.0, rtol=1e-5)
    targets = np.arange(_B * _M * _N).reshape(_B * _M, _N) % _V
    picked = np.take_along_axis(np.asarray(logp), targets[..., None], -1)[..., 0]
    np.testing.assert_allclose(wm.token_log_prob(logits, targets), picked, rtol=1e-5, atol=1e-6)

    actions = np.random.default_rng(1).normal(size=(_B, _H, _A)).astype(np.float32)
    out = infer(perturbed, history, actions, jax.random.key(2))
    assert out["step"].shape == (_B, _N) and out["rollout"].shape == (_B, _H, _N)
    for value in out.values():
        assert value.dtype == jnp.int32
        assert int(value.min()) >= 0 and int(value.max()) < _V
    assert (wm.num_tokens, wm.vocab_size, wm.mask_id, wm.context, wm.action_dim) == (
        _N, _V, _V, _TAU, _A
    )  # fmt: skip


def test_cached_logits_match_uncached_and_broadcast(model):
    _, _, perturbed, forward, _ = model
    history, action, tokens, history_mask = _inputs(3)
    uncached, cached, cached1 = forward(
        perturbed, history, action, tokens, history_mask, np.ones(_B * _M)
    )
    # Cache of batch B serves B * M candidates; a cache of batch 1 serves M candidates. The
    # logits reach ~20 with the perturbed weights; folding candidates into the query axis
    # only reorders float32 sums.
    np.testing.assert_allclose(cached, uncached, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(cached1, uncached[:_M], rtol=1e-5, atol=1e-4)
    assert np.ptp(np.asarray(uncached)) > 1e-2  # not a constant output


def test_last_frame_hint_starts_inert_and_reads_the_last_frame(full):
    """The hint projection is zero-initialised: a hint model computes what the same weights
    without it compute. Once it is non-zero, the logits depend on the last history frame
    through it (with the cache broadcast over candidates checked by the test above)."""
    hint_wm, params, perturbed, forward, _ = _built("hint")
    assert set(params) - set(full[1]) == {"hint_proj"}
    assert not np.any(np.asarray(params["hint_proj"]["kernel"]))
    history, action, tokens, history_mask = _inputs(4)
    args = (history, action, tokens, history_mask, np.ones(_B * _M))
    inert = {**perturbed, "hint_proj": jax.tree.map(np.zeros_like, perturbed["hint_proj"])}
    without = {k: v for k, v in inert.items() if k != "hint_proj"}
    np.testing.assert_allclose(forward(inert, *args)[0], full[3](without, *args)[0], atol=1e-6)
    hinted = forward(perturbed, *args)[0]
    assert float(jnp.abs(hinted - forward(inert, *args)[0]).max()) > 1e-2
    # Only the last frame feeds the hint: with cross-attention silenced (zero output
    # projections), changing an older frame leaves the logits alone, the last frame does not.
    silent = jax.tree_util.tree_map_with_path(
        lambda path, x: np.zeros_like(x) if "cross_out" in jax.tree_util.keystr(path) else x,
        perturbed,
    )
    older, last = history.copy(), history.copy()
    older[:, 0] = (older[:, 0] + 1) % _V
    last[:, -1] = (last[:, -1] + 1) % _V
    base = forward(silent, *args)[0]
    np.testing.assert_allclose(forward(silent, older, *args[1:])[0], base, atol=1e-6)
    assert float(jnp.abs(forward(silent, last, *args[1:])[0] - base).max()) > 1e-2


@pytest.mark.parametrize("dtype, tol", [(jnp.float32, 1e-5), (jnp.bfloat16, 2e-2)])
def test_heads_major_cross_attention_matches_jax(dtype, tol):
    """The cache's heads-major attention equals `jax.nn.dot_product_attention` on the usual
    [B, S, H, Dh] layout, and M query rows folded onto one history row equal the broadcast
    cache."""
    from wmplan.world_models.nav_net import _attend_heads_major, _cross_attention

    kq, kk, kv = jax.random.split(jax.random.key(3), 3)
    q = jax.random.normal(kq, (_B * _M, 5, 2, 8)).astype(dtype)  # [Bq, T, H, Dh]
    k = jax.random.normal(kk, (_B, 12, 2, 8)).astype(dtype)  # [Bk, S, H, Dh]
    v = jax.random.normal(kv, (_B, 12, 2, 8)).astype(dtype)
    k_hm, v_hm = jnp.swapaxes(k, 1, 2), jnp.swapaxes(v, 1, 2)  # [Bk, H, S, Dh]
    ref = jax.nn.dot_product_attention(q[:_B], k, v)
    got = _attend_heads_major(q[:_B], k_hm, v_hm)
    assert got.dtype == dtype and got.shape == q[:_B].shape
    np.testing.assert_allclose(np.float32(got), np.float32(ref), atol=tol, rtol=tol)
    wide = [jnp.repeat(a, _M, axis=0) for a in (k, v)]  # row b * M + m reads history b
    ref = jax.nn.dot_product_attention(q, *wide)
    np.testing.assert_allclose(
        np.float32(_cross_attention(q, k_hm, v_hm)), np.float32(ref), atol=tol, rtol=tol
    )


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_condition_once_a_frame_and_inference_params_are_exact(dtype):
    """An unmasking iteration from a precomputed `condition` and `inference_params` (the
    rollout's way: both computed once, outside the unmasking loop) gives the very logits of
    `logits_from_cache` with the stored float32 weights; only dense and embedding weights
    change dtype (norm scales and position tables stay float32)."""
    wm = nav.NavWorldModel(dataclasses.replace(_CONFIGS["factorized"], dtype=dtype))
    params = jax.tree.map(jnp.float32, _perturb(_jit(wm.init)(jax.random.key(0)), 2))
    history, action, tokens, _ = _inputs(4)
    ref = _jit(lambda p: wm.logits_from_cache(p, wm.history_cache(p, history), action, tokens))
    cast = wm.inference_params(params)

    @_jit
    def split(p):
        return wm.logits_conditioned(
            p, wm.history_cache(p, history), wm.condition(p, action), tokens
        )

    np.testing.assert_array_equal(np.asarray(split(cast)), np.asarray(ref(params)))
    want = jnp.dtype(dtype)
    assert cast["token_embed"]["embedding"].dtype == want
    assert cast["blocks_0"]["mlp"]["fc1"]["kernel"].dtype == want
    assert cast["blocks_0"]["mlp"]["fc1"]["bias"].dtype == want
    assert cast["blocks_0"]["history_norm"]["scale"].dtype == jnp.float32
    assert cast["token_pos"].dtype == jnp.float32
    with pytest.raises(ValueError, match="cond has 6 rows, not a multiple"):
        wm.logits_conditioned(
            cast,
            wm.history_cache(cast, history[:1].repeat(4, 0)),
            wm.condition(cast, action),
            tokens,
        )


def test_history_action_and_time_change_logits(full):
    _, _, perturbed, forward, _ = full
    history, action, tokens, history_mask = _inputs(4)
    rel_time = np.ones(_B * _M, np.float32)
    base = np.asarray(forward(perturbed, history, action, tokens, history_mask, rel_time)[0])
    other = (history + 1) % _V
    for args in [
        (other, action, tokens, history_mask, rel_time),
        (history, action + 1.0, tokens, history_mask, rel_time),
        (history, action, tokens, history_mask, rel_time + 1.0),
    ]:
        changed = np.asarray(forward(perturbed, *args)[0])
        assert np.max(np.abs(changed - base)) > 1e-3


def test_history_mask_is_applied(full):
    wm, _, perturbed, forward, _ = full
    history, action, tokens, history_mask = _inputs(5)
    rel_time = np.ones(_B * _M, np.float32)
    base = np.asarray(forward(perturbed, history, action, tokens, history_mask, rel_time)[0])
    # Changing only masked history tokens changes nothing; changing a visible one does.
    hidden = np.where(history_mask, (history + 5) % _V, history)
    np.testing.assert_allclose(
        forward(perturbed, hidden, action, tokens, history_mask, rel_time)[0], base, atol=1e-6
    )
    visible = np.where(history_mask, history, (history + 5) % _V)
    changed = np.asarray(forward(perturbed, visible, action, tokens, history_mask, rel_time)[0])
    assert np.max(np.abs(changed - base)) > 1e-3

    # Inference mask: ~20% of tokens (512 * 4 * 4 = 8192 Bernoulli(0.2) draws, sd 0.0044),
    # deterministic given the key; training mask: E[ratio] = 0.5 * 0.5 = 0.25 of tokens.
    infer_mask = _jit(wm.inference_history_mask, static_argnums=1)
    m1, m2 = infer_mask(jax.random.key(6), 512), infer_mask(jax.random.key(6), 512)
    assert m1.shape == (512, _TAU, _N) and m1.dtype == jnp.bool_
    assert 0.18 < float(m1.mean()) < 0.22
    np.testing.assert_array_equal(m1, m2)
    assert not np.array_equal(m1, infer_mask(jax.random.key(7), 512))
    train_mask = _jit(wm.train_history_mask, static_argnums=1)(jax.random.key(8), 512)
    assert 0.22 < float(train_mask.mean()) < 0.28
    off = nav.NavWorldModel(dataclasses.replace(wm.config, history_mask_infer=0.0))
    assert off.inference_history_mask(jax.random.key(6), 4) is None


# -- rollout -------------------------------------------------------------------------------------


def test_rollout_is_a_scan_of_step(model):
    _, _, perturbed, _, infer = model
    history = _inputs(9)[0]
    rng = np.random.default_rng(10)
    actions = rng.normal(size=(_B, _H, _A)).astype(np.float32)
    out = infer(perturbed, history, actions, jax.random.key(11))
    np.testing.assert_array_equal(out["rollout1"][:, 0], out["step"])
    np.testing.assert_array_equal(out["rollout"][:, :1], out["rollout1"])
    # Causality: later actions do not change earlier frames.
    later = actions.copy()
    later[:, 1:] = rng.normal(size=(_B, _H - 1, _A))
    out_later = infer(perturbed, history, later, jax.random.key(11))
    np.testing.assert_array_equal(out_later["rollout"][:, 0], out["rollout"][:, 0])
    # The same key reproduces the rollout; another key gives another sample.
    again = infer(perturbed, history, actions, jax.random.key(11))
    np.testing.assert_array_equal(again["rollout"], out["rollout"])
    other = infer(perturbed, history, actions, jax.random.key(12))
    assert not np.array_equal(other["rollout"], out["rollout"])


# -- boundary checks -----------------------------------------------------------------------------


def test_bad_inputs_raise(full):
    wm, params, _, _, _ = full
    history, action, tokens, history_mask = _inputs(13)
    action, tokens = action[:_B], tokens[:_B]
    key = jax.random.key(0)
    bad_calls = [
        (lambda: wm.step(params, np.full_like(history, _V), action, key), r"history.*\[0, 16\)"),
        (lambda: wm.step(params, history - _V, action, key), "history"),
        (lambda: wm.step(params, history[:, 1:], action, key), r"history must be int \[B, tau=4"),
        (lambda: wm.step(params, history[..., :-1], action, key), "N=4"),
        (lambda: wm.step(params, history[0], action, key), "history"),
        (lambda: wm.step(params, history.astype(np.float32), action, key), "dtype"),
        (lambda: wm.step(params, history, action[:, :2], key), r"action must be f32 \[B, A=3\]"),
        (lambda: wm.step(params, history, action[0], key), "action"),
        (lambda: wm.step(params, history, action[:1], key), "multiple of the history batch"),
        (lambda: wm.step(params, history, action, key, rel_time=np.ones(5)), "rel_time"),
        (lambda: wm.logits(params, history, action, tokens + _V), "tokens"),
        (lambda: wm.logits(params, history, action, tokens[:, :3]), "tokens"),
        (
            lambda: wm.logits(params, history, action, tokens, history_mask=history_mask * 1),
            "history_mask",
        ),
        (lambda: wm.rollout(params, history, action, key), r"actions must be f32 \[B, H >= 1"),
        (lambda: wm.rollout(params, history, action[:, None, :2], key), "actions"),
        (lambda: wm.loss(params, {"history": history, "action": action}, key), "next"),
        (
            lambda: wm.loss(
                params, {"history": history, "action": action, "next": tokens + _V}, key
            ),
            r"batch\['next'\]",
        ),
    ]
    for call, match in bad_calls:
        with pytest.raises(ValueError, match=match):
            call()


# -- the factorised head -------------------------------------------------------------------------


def test_factorized_sampler_recovers_target():
    """`maskgit.decode` with the factorised sampler, on per-channel logits that put all mass
    on a known target's FSQ digits (an analytic stub), returns that target."""
    wm = nav.NavWorldModel(_CONFIGS["factorized"])
    target = np.random.default_rng(14).integers(0, _V, (_B, _N))
    digits = wm.fsq.indices_to_digits(target)  # i32 [B, N, 3]
    stub = jnp.where(jax.nn.one_hot(digits, 4) > 0, 0.0, -30.0)  # f32 [B, N, 3, 4]
    decode = _jit(
        lambda key: maskgit.decode(
            key,
            lambda tokens: stub + 0.0 * tokens[..., None, None],
            jnp.full((_B, _N), wm.mask_id, jnp.int32),
            mask_id=wm.mask_id,
            num_steps=4,
            sample_fn=wm.output_head.sample_fn,
        )
    )
    np.testing.assert_array_equal(decode(jax.random.key(15)), target)


# -- learning ------------------------------------------------------------------------------------


def _shift_batch(key, b):
    """Trivial dynamics: next = (last history frame + s) mod V, s in {0..3} given by dx."""
    k_hist, k_shift = jax.random.split(key)
    history = jax.random.randint(k_hist, (b, _TAU, _N), 0, _V)
    shift = jax.random.randint(k_shift, (b,), 0, 4)
    action = jnp.stack([shift - 1.5, jnp.zeros(b), jnp.zeros(b)], axis=-1)  # f32 [b, 3]
    return {"history": history, "action": action, "next": (history[:, -1] + shift[:, None]) % _V}


def _trainer(wm, steps, batch_size=64, lr=3e-3):
    # Without the warmup, 1 of 4 seeds stalled at ~0.6 accuracy (adaLN-Zero gates and the
    # zero-initialised head start every branch at 0); with it 8 of 8 reached ~0.76.
    schedule = optax.warmup_cosine_decay_schedule(0.0, lr, 30, steps)
    opt = optax.adamw(schedule, weight_decay=1e-2)

    @_jit
    def train(params, key):
        def body(state, key):
            params, opt_state = state
            k_data, k_loss = jax.random.split(key)
            grad_fn = jax.value_and_grad(wm.loss, has_aux=True)
            (_, metrics), grads = grad_fn(params, _shift_batch(k_data, batch_size), k_loss)
            updates, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), metrics

        state = (params, opt.init(params))
        (params, _), metrics = jax.lax.scan(body, state, jax.random.split(key, steps))
        return params, metrics  # metrics: f32 [steps] each

    return train


def test_learns_shift_dynamics(full):
    """300 AdamW steps (batch 64, warmup + cosine) with the default history masking.

    Measured: the masked-token accuracy of the loss reaches 0.76 (ceiling ~0.77: a quarter of
    the history tokens are masked in training, and a masked last-frame token is unguessable),
    0.75-0.77 over 8 seeds; step() matches 0.81 of the next tokens with the 20% inference
    history mask (ceiling 0.8 + 0.2 / 16 = 0.8125). Chance is 1/16. Thresholds 0.6 and 0.65
    leave margin for seeds and XLA versions."""
    wm, params, _, _, _ = full
    trained, metrics = _trainer(wm, steps=300)(params, jax.random.key(16))
    accuracy = np.asarray(metrics["accuracy"])
    assert accuracy[:20].mean() < 0.2

    @_jit
    def evaluate(params, key):
        batch = _shift_batch(key, 256)
        pred = wm.step(params, batch["history"], batch["action"], jax.random.fold_in(key, 1))
        return jnp.mean(pred == batch["next"]), wm.loss(params, batch, key)[1]["accuracy"]

    match, masked_accuracy = evaluate(trained, jax.random.key(17))
    assert float(masked_accuracy) > 0.6, float(masked_accuracy)
    assert float(match) > 0.65, float(match)


def test_factorized_head_trains():
    """200 steps on the same task. Measured: the loss (sum of the 3 channels' NLL) falls from
    log 16 = 2.77 nats (uniform channels) to ~2.0 over the last 20 steps and is still
    falling (5 of 6 seeds reach the full head's ~0.7 nats by 300 steps); asserted: >= 0.3."""
    wm, params, _, _, _ = _built("factorized")
    _, metrics = _trainer(wm, steps=200)(params, jax.random.key(18))
    loss = np.asarray(metrics["loss"])
    assert np.all(np.isfinite(loss))
    assert loss[-20:].mean() < loss[:20].mean() - 0.3, (loss[:20].mean(), loss[-20:].mean())
