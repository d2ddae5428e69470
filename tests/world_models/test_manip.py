"""Block-causal manipulation world model (CompACT Sec. G.2): the mask entry by entry against the
rule, causality of the logits, any horizon <= the trained one gives the same logits, rollout of
one frame equals step, the sliding window beyond the horizon equals chaining windows by hand, a
tiny model learns a shift dynamics, and bad inputs raise ValueError naming the argument."""

import dataclasses

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from tests.world_models._manip_data import random_inputs, shift_batch
from wmplan.nn.layers import cast_dense_weights
from wmplan.world_models import manip

_B, _TAU, _H, _N, _V, _A = 2, 2, 4, 4, 16, 2
_CFG = dataclasses.replace(
    manip.preset("tiny"),
    num_tokens=_N, vocab_size=_V, horizon=_H, action_dim=_A, dim=32, heads=2, mlp_dim=64,
)  # fmt: skip
_WM = manip.ManipWorldModel(_CFG)

# One jitted function per entry point, shared by all tests (each shape compiles once).
_logits = jax.jit(_WM.logits)
_rollout = jax.jit(_WM.rollout)
_step = jax.jit(_WM.step)


@pytest.fixture(scope="module")
def params():
    return jax.jit(_WM.init)(jax.random.key(0))


@pytest.fixture(scope="module")
def inputs():
    """context i32 [B, tau, N], actions f32 [B, H, A], partly masked future i32 [B, H, N]."""
    return random_inputs(_WM, _B, jax.random.key(1))


# -- config ------------------------------------------------------------------------------------


def test_config_and_presets():
    for name in manip.PRESETS:
        manip.preset(name)
    paper = manip.preset("paper")  # Tab. 6, manipulation column; Sec. G.2: tau 2, H 14, 100 steps
    assert (paper.depth, paper.dim, paper.mlp_dim, paper.heads) == (16, 1024, 4096, 16)
    assert (paper.context, paper.horizon, paper.decode_steps) == (2, 14, 100)
    assert (_WM.num_tokens, _WM.vocab_size, _WM.mask_id, _WM.context) == (_N, _V, _V, _TAU)
    assert (_WM.horizon, _WM.action_dim, _WM.config) == (_H, _A, _CFG)
    bad = {
        "num_tokens": 0, "horizon": 1.5, "dim": 33, "mask_method": "exp", "dtype": "float16",
        "temperature": -1.0, "mask_per_frame": 1, "decode_steps": True,
    }  # fmt: skip
    for field, value in bad.items():
        with pytest.raises(ValueError, match=f"ManipConfig.{field}"):
            dataclasses.replace(_CFG, **{field: value})
    with pytest.raises(ValueError, match="preset"):
        manip.preset("huge")


# -- mask ----------------------------------------------------------------------------------------


def _describe(p: int, tau: int, n: int) -> tuple[str, int]:
    """Position p -> ("context", 0) | ("action", i) | ("frame", i): a_{t+i-1} or z_{t+i}."""
    if p < tau * n:
        return "context", 0
    j = p - tau * n
    return ("action" if j % (n + 1) == 0 else "frame"), j // (n + 1) + 1


def _allowed(query: tuple[str, int], key: tuple[str, int]) -> bool:
    """The rule of Sec. G.2 / Fig. 5, written per query type."""
    (qk, qi), (kk, ki) = query, key
    if kk == "context":
        return True  # everyone sees the context
    if qk == "context":
        return False  # the context sees nothing later
    if qk == "action":  # a_{t+i-1}: earlier frames, earlier actions, itself
        return (kk == "frame" and ki < qi) or (kk == "action" and ki <= qi)
    return ki <= qi  # frame t+i: frames up to its own (bidirectional), actions up to a_{t+i-1}


@pytest.mark.parametrize("tau,h,n", [(2, 3, 4), (1, 4, 2), (3, 1, 1), (2, 14, 16)])
def test_block_causal_mask_entry_by_entry(tau, h, n):
    mask = manip.block_causal_mask(tau, h, n)
    length = manip.sequence_length(tau, h, n)
    assert mask.shape == (length, length) and mask.dtype == np.bool_
    pos = [_describe(p, tau, n) for p in range(length)]
    expected = np.array([[_allowed(q, k) for k in pos] for q in pos])
    np.testing.assert_array_equal(mask, expected)
    # Any shorter horizon is the top-left block: the model runs at h' <= h with the same mask.
    short = manip.sequence_length(tau, 1, n)
    np.testing.assert_array_equal(manip.block_causal_mask(tau, 1, n), mask[:short, :short])


def test_block_causal_mask_hand_example():
    # tau = 1, H = 1, N = 2: [z0a, z0b, a0, z1a, z1b].
    expected = np.array(
        [
            [1, 1, 0, 0, 0],  # z0a: the context only
            [1, 1, 0, 0, 0],  # z0b
            [1, 1, 1, 0, 0],  # a0: context and itself
            [1, 1, 1, 1, 1],  # z1a: everything up to its own frame
            [1, 1, 1, 1, 1],  # z1b
        ],
        bool,
    )
    np.testing.assert_array_equal(manip.block_causal_mask(1, 1, 2), expected)


# -- logits --------------------------------------------------------------------------------------


def test_logits_are_block_causal(params, inputs):
    context, actions, future = inputs
    # Variant 2k + 1 changes every token of future frame k; variant 2k + 2 changes action k.
    variants = [(actions, future)]
    for k in range(_H):
        new = (future[:, k] + 1 + jnp.arange(_N)) % (_V + 1)  # all N ids differ (mask id too)
        variants.append((actions, future.at[:, k].set(new)))
        variants.append((actions.at[:, k].add(1.0), future))
    acts = jnp.concatenate([a for a, _ in variants])  # [(2H + 1) B, H, A]
    futs = jnp.concatenate([f for _, f in variants])
    ctxs = jnp.tile(context, (len(variants), 1, 1))
    out = np.asarray(_logits(params, ctxs, acts, futs)).reshape(len(variants), _B, _H, _N, _V)
    assert np.all(np.isfinite(out))
    base = out[0]
    for v in range(1, len(variants)):
        k = (v - 1) // 2
        # Frames before k never see future frame k or action k ...
        np.testing.assert_allclose(out[v][:, :k], base[:, :k], rtol=0, atol=1e-6)
        # ... while frame k and every later frame do.
        diff = np.abs(out[v][:, k:] - base[:, k:]).max(axis=(0, 2, 3))  # [H - k]
        assert np.all(diff > 1e-4), (v, diff)


def test_any_horizon_gives_the_full_horizon_logits(params, inputs):
    context, actions, future = inputs
    full = _logits(params, context, actions, future)  # [B, H, N, V]
    assert full.shape == (_B, _H, _N, _V) and full.dtype == jnp.float32
    for h in (1, 2):
        short = _logits(params, context, actions[:, :h], future[:, :h])
        np.testing.assert_allclose(short, full[:, :h], rtol=1e-5, atol=1e-5)


def test_bfloat16_logits_are_finite(params, inputs):
    # Same parameter tree (float32 storage); only the compute dtype changes.
    wm = manip.ManipWorldModel(dataclasses.replace(_CFG, dtype="bfloat16"))
    out = jax.jit(wm.logits)(params, *inputs)
    assert out.dtype == jnp.float32 and out.shape == (_B, _H, _N, _V)
    assert bool(jnp.all(jnp.isfinite(out)))
    # bf16 keeps ~3 significant digits: measured max |diff| 0.023 on logits of magnitude <= 1.9.
    np.testing.assert_allclose(out, _logits(params, *inputs), atol=0.1)
    # predict's weights, cast to bfloat16 once before the decoding loop: the very same logits
    cast = cast_dense_weights(params, "bfloat16")
    assert cast["head"]["kernel"].dtype == jnp.bfloat16
    frozen = cast_dense_weights(flax.core.FrozenDict(params), "bfloat16")  # any Mapping
    assert frozen["head"]["kernel"].dtype == jnp.bfloat16
    np.testing.assert_array_equal(jax.jit(wm.logits)(cast, *inputs), out)


def test_cached_context_gives_the_full_sequence_logits(params, inputs):
    # predict's unmasking iterations run the future's positions against the context's keys
    # and values computed once: the same head outputs as the whole sequence, any horizon
    context, actions, future = inputs
    apply = jax.jit(_WM.net.apply)
    kv = apply({"params": params}, context)  # depth x (k, v) [B, tau N, heads, Dh]
    assert len(kv) == _CFG.depth and kv[0][0].shape == (_B, _TAU * _N, 2, 16)
    for h in (1, _H):
        full = apply({"params": params}, context, actions[:, :h], future[:, :h])
        cached = apply({"params": params}, context, actions[:, :h], future[:, :h], context_kv=kv)
        assert cached.shape == full.shape == (_B, h, _N, _V)
        np.testing.assert_allclose(cached, full, rtol=1e-5, atol=1e-5)
    # and the cache is the context's alone: other actions and futures leave it unchanged
    other = apply({"params": params}, context, -actions, jnp.zeros_like(future))
    wrong = apply({"params": params}, context, -actions, jnp.zeros_like(future), context_kv=kv)
    np.testing.assert_allclose(wrong, other, rtol=1e-5, atol=1e-5)


# -- inference -----------------------------------------------------------------------------------


def test_rollout_of_one_frame_equals_step(params, inputs):
    context, actions, _ = inputs
    key = jax.random.key(3)
    history = jnp.concatenate([context[:, :1], context], axis=1)  # [B, 3, N]: extra old frame
    one = _rollout(params, context, actions[:, :1], key)  # [B, 1, N]
    step = _step(params, history, actions[:, 0], key)  # [B, N], reads the last tau frames
    assert one.shape == (_B, 1, _N) and step.shape == (_B, _N) and step.dtype == jnp.int32
    np.testing.assert_array_equal(one[:, 0], step)


def test_predict_beyond_the_trained_horizon_slides_a_window(params, inputs):
    context, _, _ = inputs
    h = 2 * _H + 1  # two full windows under the scan, then a window of one frame
    actions = jax.random.normal(jax.random.key(4), (_B, h, _A))
    key = jax.random.key(5)
    out = _rollout(params, context, actions, key)
    assert out.shape == (_B, h, _N) and out.dtype == jnp.int32
    assert int(out.min()) >= 0 and int(out.max()) < _V
    # The documented rule, by hand: window k gets split(key, 3)[k] and the last tau frames.
    keys = jax.random.split(key, 3)
    w0 = _rollout(params, context, actions[:, :_H], keys[0])
    w1 = _rollout(params, w0[:, -_TAU:], actions[:, _H : 2 * _H], keys[1])
    w2 = _rollout(params, w1[:, -_TAU:], actions[:, 2 * _H :], keys[2])
    np.testing.assert_array_equal(out, jnp.concatenate([w0, w1, w2], axis=1))


# -- training ------------------------------------------------------------------------------------


def _shift_batch(key: jax.Array, batch: int) -> dict[str, jax.Array]:
    return shift_batch(_WM, key, batch)  # z_{k+1} = (z_k + o_k) mod V, o_k from the action


def test_loss_with_one_mask_ratio_per_example(params):
    # The default per-frame masking is trained in the learning test below.
    batch = _shift_batch(jax.random.key(6), 8)
    wm = manip.ManipWorldModel(dataclasses.replace(_CFG, mask_per_frame=False))
    loss, metrics = jax.jit(wm.loss)(params, batch, jax.random.key(7))
    assert set(metrics) == {"loss", "accuracy", "mask_ratio"}
    assert np.isfinite(float(loss)) and 0.0 < float(metrics["mask_ratio"]) <= 1.0
    assert 0.0 <= float(metrics["accuracy"]) <= 1.0


def test_tiny_model_learns_shift_dynamics():
    # Measured with 300 AdamW steps (batch 64, lr 3e-3) over init seeds 0-3: masked-token
    # accuracy 0.93-0.97, greedy `predict` token match 0.93-0.97 (frame 1: >= 0.999, frame 4:
    # 0.82-0.91). A model ignoring the actions gets 1/4 of frame 1 right, chance is 1/16.
    opt = optax.adamw(3e-3, weight_decay=0.0)

    @jax.jit
    def train(params, opt_state, key):
        k_data, k_loss = jax.random.split(key)
        grads, metrics = jax.grad(_WM.loss, has_aux=True)(params, _shift_batch(k_data, 64), k_loss)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, metrics

    params = jax.jit(_WM.init)(jax.random.key(0))
    opt_state = opt.init(params)
    for key in jax.random.split(jax.random.key(101), 300):
        params, opt_state, metrics = train(params, opt_state, key)

    test = _shift_batch(jax.random.key(99), 256)

    @jax.jit
    def evaluate(params):
        _, metrics = _WM.loss(params, test, jax.random.key(5))
        pred = _WM.predict(params, test["context"], test["actions"], jax.random.key(6),
                           temperature=0.0)  # fmt: skip
        return metrics["accuracy"], jnp.mean(pred == test["future"], axis=(0, 2))  # [H]

    accuracy, match = evaluate(params)
    assert float(accuracy) > 0.8, float(accuracy)
    assert float(jnp.mean(match)) > 0.8 and float(match[0]) > 0.95, match


# -- validation ----------------------------------------------------------------------------------


def test_bad_inputs_raise_naming_the_argument(params, inputs):
    context, actions, future = inputs
    key = jax.random.key(8)
    cases = [
        (lambda: _WM.logits(params, context.at[0, 0, 0].set(_V), actions, future), "context"),
        (lambda: _WM.logits(params, context.at[0, 0, 0].set(-1), actions, future), "context"),
        (lambda: _WM.logits(params, context[:, :1], actions, future), "context"),  # < tau
        (lambda: _WM.logits(params, context[..., :3], actions, future), "context"),  # N
        (lambda: _WM.logits(params, context[0], actions, future), "context"),  # rank
        (lambda: _WM.logits(params, context.astype(float), actions, future), "context"),
        (lambda: _WM.logits(params, context, actions[..., :1], future), "actions"),  # A
        (lambda: _WM.logits(params, context, actions[:1], future), "actions"),  # batch
        (lambda: _WM.logits(params, context, actions[0], future), "actions"),  # rank
        (lambda: _WM.logits(params, context, actions, future.at[0, 0, 0].set(_V + 1)),
         "future_tokens"),
        (lambda: _WM.logits(params, context, actions, future[:, :2]), "future_tokens"),
        (lambda: _WM.logits(params, context, jnp.tile(actions, (1, 2, 1)),
                            jnp.tile(future, (1, 2, 1))), "horizon"),
        (lambda: _WM.predict(params, context, actions, key, steps=0), "steps"),
        (lambda: _WM.predict(params, context, actions[:, :0], key), "actions"),
        (lambda: _WM.rollout(params, context[:, :1], actions, key), "history"),
        (lambda: _WM.step(params, context, actions, key), "action"),
        (lambda: _WM.step(params, context, actions[:, 0, :1], key), "action"),
        (lambda: _WM.loss(params, {"context": context, "actions": actions}, key), "future"),
        # The mask id is a valid input of `logits` but not a training target.
        (lambda: _WM.loss(params, {"context": context, "actions": actions, "future": future},
                          key), "batch\\['future'\\]"),
    ]  # fmt: skip
    for i, (call, name) in enumerate(cases):
        with pytest.raises(ValueError, match=name):
            call()
            pytest.fail(f"case {i} did not raise")
