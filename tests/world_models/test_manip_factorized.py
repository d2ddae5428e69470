"""The manipulation world model with the factorised per-FSQ-channel head (`head="factorized"`,
wmplan/world_models/fsq_head.py): config checks, the parameter tree of each head, joint
log-probabilities that normalise, block-causal logits, sampling in range (rollout of one frame
= step, the sliding window), a training scan whose loss falls, and building it through the
registry from a tokenizer."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from tests.world_models._manip_data import random_inputs, shift_batch
from wmplan.tokenizers import registry as tok_registry
from wmplan.world_models import manip
from wmplan.world_models import registry as wm_registry

_B, _TAU, _H, _N, _A = 2, 2, 3, 4, 2
_LEVELS, _V = (4, 2, 2), 16  # uneven: the per-channel logits are padded (4 | 2 | 2 -> [3, 4])
_CFG = dataclasses.replace(
    manip.preset("tiny"),
    num_tokens=_N, vocab_size=_V, levels=_LEVELS, head="factorized", horizon=_H,
    action_dim=_A, dim=32, heads=2, mlp_dim=64,
)  # fmt: skip
_WM = manip.ManipWorldModel(_CFG)

# Test-only compile-speed knob (as in test_nav.py): these tiny programs run for less time than
# XLA's backend optimisations take.
_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})
_logits = _jit(_WM.logits)
_rollout = _jit(_WM.rollout)
_step = _jit(_WM.step)


@pytest.fixture(scope="module")
def params():
    return _jit(_WM.init)(jax.random.key(0))


@pytest.fixture(scope="module")
def inputs():
    """context i32 [B, tau, N], actions f32 [B, H, A], partly masked future i32 [B, H, N]."""
    return random_inputs(_WM, _B, jax.random.key(1))


def test_config_and_parameter_trees():
    assert manip.HEADS == ("full", "factorized") and manip.preset("tiny").head == "full"
    assert _WM.factorized and _CFG.levels == _LEVELS
    bad = [
        (dict(head="mixture"), "ManipConfig.head"),
        (dict(levels=(4, 4, 4)), "ManipConfig.levels"),  # prod 64 != vocab_size 16
        (dict(levels=(1, 16)), "ManipConfig.levels"),  # not valid FSQ levels
    ]
    for overrides, match in bad:
        with pytest.raises(ValueError, match=match):
            dataclasses.replace(_CFG, **overrides)
    # The full head needs no matching levels (the defaults, prod 64,000, with V = 16).
    full = manip.ManipWorldModel(dataclasses.replace(_CFG, head="full", levels=(8, 8, 8, 5, 5, 5)))
    shapes = {
        head: jax.tree.map(lambda x: x.shape, jax.eval_shape(wm.init, jax.random.key(0)))
        for head, wm in (("full", full), ("factorized", _WM))
    }
    assert shapes["full"]["head"] == {"kernel": (32, _V), "bias": (_V,)}
    assert shapes["factorized"]["head"] == {"kernel": (32, 8), "bias": (8,)}  # 4 + 2 + 2
    shapes["full"].pop("head"), shapes["factorized"].pop("head")
    assert shapes["full"] == shapes["factorized"]  # only the head differs


def test_joint_log_probs_normalise(params, inputs):
    logits = np.asarray(_logits(params, *inputs))
    assert logits.shape == (_B, _H, _N, 3, 4) and logits.dtype == np.float32
    assert np.all(logits[..., 1:, 2:] <= -1e8)  # the padding of the two 2-level channels
    logp = _WM.log_probs(logits)  # f32 [B, H, N, V]
    assert logp.shape == (_B, _H, _N, _V)
    np.testing.assert_allclose(jax.nn.logsumexp(logp, axis=-1), 0.0, atol=1e-5)
    targets = np.arange(_B * _H * _N).reshape(_B, _H, _N) % _V
    picked = np.take_along_axis(np.asarray(logp), targets[..., None], -1)[..., 0]
    np.testing.assert_allclose(_WM.token_log_prob(logits, targets), picked, rtol=1e-5, atol=1e-6)


def test_factorized_logits_are_block_causal(params, inputs):
    # As test_manip.py's test: variant 2k + 1 changes every token of future frame k, variant
    # 2k + 2 changes action k; frames before k must not move, frame k and later must.
    context, actions, future = inputs
    variants = [(actions, future)]
    for k in range(_H):
        new = (future[:, k] + 1 + jnp.arange(_N)) % (_V + 1)  # all N ids differ (mask id too)
        variants.append((actions, future.at[:, k].set(new)))
        variants.append((actions.at[:, k].add(1.0), future))
    acts = jnp.concatenate([a for a, _ in variants])  # [(2H + 1) B, H, A]
    futs = jnp.concatenate([f for _, f in variants])
    ctxs = jnp.tile(context, (len(variants), 1, 1))
    out = np.asarray(_logits(params, ctxs, acts, futs)).reshape(len(variants), _B, _H, _N, 3, 4)
    out = np.where(out <= -1e8, 0.0, out)  # the constant padding
    base = out[0]
    for v in range(1, len(variants)):
        k = (v - 1) // 2
        np.testing.assert_allclose(out[v][:, :k], base[:, :k], rtol=0, atol=1e-6)
        diff = np.abs(out[v][:, k:] - base[:, k:]).max(axis=(0, 2, 3, 4))  # [H - k]
        assert np.all(diff > 1e-4), (v, diff)


def test_sampling_returns_ids_in_range(params, inputs):
    context, actions, _ = inputs
    key = jax.random.key(3)
    one = _rollout(params, context, actions[:, :1], key)  # [B, 1, N]
    step = _step(params, context, actions[:, 0], key)
    np.testing.assert_array_equal(one[:, 0], step)
    h = 2 * _H + 1  # two windows under the scan, then a window of one frame
    long_actions = jax.random.normal(jax.random.key(4), (_B, h, _A))
    for temperature in (1.0, 0.0):
        out = _rollout(params, context, long_actions, key, temperature=temperature)
        assert out.shape == (_B, h, _N) and out.dtype == jnp.int32
        assert int(out.min()) >= 0 and int(out.max()) < _V


def _shift_batch(key: jax.Array, batch: int) -> dict[str, jax.Array]:
    return shift_batch(_WM, key, batch)  # z_{k+1} = (z_k + o_k) mod V, o_k from the action


def test_training_lowers_the_loss(params):
    """200 AdamW steps (batch 32, lr 3e-3) in one scan. Measured over init seeds 0-3 (train
    keys 100-103): the loss (sum of the 3 channels' NLL per masked token) falls from 2.9-3.3
    nats over the first 10 steps to 2.05-2.45 over the last 10 (drop 0.82-0.98), masked-token
    accuracy 0.14-0.25 (chance 1/16); with this test's seeds 3.16 -> 2.27 and 0.18. The
    factorised head learns this task slower than the full one (300 steps at batch 64: ~0.7
    nats in 3 of 4 seeds, the full head ~0.1). Asserted: a drop >= 0.5 nats, accuracy > 0.1."""
    opt = optax.adamw(3e-3, weight_decay=0.0)

    @_jit
    def train(params, key):
        def body(state, key):
            params, opt_state = state
            k_data, k_loss = jax.random.split(key)
            grad_fn = jax.grad(_WM.loss, has_aux=True)
            grads, metrics = grad_fn(params, _shift_batch(k_data, 32), k_loss)
            updates, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), metrics

        state = (params, opt.init(params))
        _, metrics = jax.lax.scan(body, state, jax.random.split(key, 200))
        return metrics  # f32 [steps] each

    metrics = train(params, jax.random.key(5))
    loss, accuracy = np.asarray(metrics["loss"]), np.asarray(metrics["accuracy"])
    assert np.all(np.isfinite(loss))
    assert loss[-10:].mean() < loss[:10].mean() - 0.5, (loss[:10].mean(), loss[-10:].mean())
    assert accuracy[-10:].mean() > 0.1, accuracy[-10:].mean()


def test_built_from_a_tokenizer_with_the_head_override():
    # As `wmplan train world-model --kind manip --set head=factorized` builds it: the levels
    # come from the tokenizer (the tiny target: (8, 5, 5, 5), V = 1000).
    tok = tok_registry.make_tokenizer("target", "tiny")
    wm = wm_registry.for_tokenizer("manip", "tiny", tok, _A, head="factorized")
    assert wm.factorized and wm.config.levels == (8, 5, 5, 5) and wm.vocab_size == 1000
    assert wm.output_head.out_dim == 23
    assert not wm_registry.for_tokenizer("manip", "tiny", tok, _A).factorized
    with pytest.raises(ValueError, match="ManipConfig.head"):
        wm_registry.make_world_model("manip", "tiny", head="mixture")
