"""`optim.global_norm` (one reduction over the concatenated leaves) and the clipping built on
it agree with optax's per-leaf versions; the optimizer state does not depend on the choice."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from wmplan.train import OptimConfig, make_optimizer, train_step
from wmplan.train.optim import clip_by_global_norm, global_norm
from wmplan.train.state import TrainState


def _tree(scale: float = 1.0, half=jnp.float32):
    rng = np.random.default_rng(0)
    return {
        "dense": {"kernel": jnp.asarray(rng.normal(size=(5, 7)) * scale, jnp.float32)},
        "bias": jnp.asarray(rng.normal(size=(7,)) * scale, jnp.float32),
        "half": [jnp.asarray(rng.normal(size=(3, 2, 2)) * scale, half)],
        "scalar": jnp.float32(2.0 * scale),
    }


@pytest.mark.parametrize("fused", [True, False])
def test_global_norm_is_optax_norm(fused):
    tree = _tree()
    want = float(optax.tree.norm(tree))
    got = global_norm(tree, fused=fused)
    assert got.dtype == jnp.float32 and got.shape == ()
    np.testing.assert_allclose(float(got), want, rtol=1e-6)
    np.testing.assert_allclose(
        float(global_norm(tree, squared=True, fused=fused)), want**2, rtol=1e-6
    )
    assert float(global_norm({}, fused=fused)) == 0.0


def test_fused_norm_sums_bf16_leaves_in_f32():
    tree = _tree(half=jnp.bfloat16)
    want = float(optax.tree.norm(jax.tree.map(lambda x: x.astype(jnp.float32), tree)))
    np.testing.assert_allclose(float(global_norm(tree)), want, rtol=1e-6)


def test_fused_norm_is_one_reduction():
    tree = {f"w{i}": jnp.ones((i + 1, 3)) for i in range(12)}

    def reductions(fused):
        text = jax.jit(lambda t: global_norm(t, fused=fused)).lower(tree).as_text(dialect="hlo")
        return len(re.findall(r"= f32\[\] reduce\(", text))

    assert reductions(True) == 1
    assert reductions(False) == 12  # one a leaf


@pytest.mark.parametrize("scale", [0.01, 10.0])  # below and above the clipping norm
@pytest.mark.parametrize("fused", [True, False])
def test_clip_matches_optax(scale, fused):
    tree = _tree(scale)
    want, _ = optax.clip_by_global_norm(1.0).update(tree, optax.EmptyState())
    got, state = clip_by_global_norm(1.0, fused=fused).update(tree, optax.EmptyState())
    assert state == optax.EmptyState()
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        assert g.dtype == w.dtype
        np.testing.assert_allclose(
            np.asarray(g, np.float32),
            np.asarray(w, np.float32),
            rtol=1e-2 if g.dtype == jnp.bfloat16 else 1e-6,
        )
    if scale > 1:
        np.testing.assert_allclose(float(global_norm(got)), 1.0, rtol=1e-2)


def test_optimizer_and_train_step_do_not_depend_on_fused_norm():
    params = {"w": jnp.ones((4, 3)), "b": jnp.zeros((3,))}
    cfg = OptimConfig(lr=0.1, warmup_steps=1, total_steps=10, grad_clip=0.5)

    def loss_fn(p, batch, key):
        del key
        return jnp.mean((batch @ p["w"] + p["b"] - 1.0) ** 2), {}

    batch = jnp.arange(8.0).reshape(2, 4)
    out = {}
    for fused in (True, False):
        tx = make_optimizer(cfg, fused_norm=fused)
        state = TrainState.create(params, tx, jax.random.key(0))
        step = jax.jit(lambda s, b, tx=tx, f=fused: train_step(s, b, tx, loss_fn, fused_norm=f))
        out[fused] = step(state, batch)
    (s1, m1), (s0, m0) = out[True], out[False]
    assert jax.tree.structure(s1.opt_state) == jax.tree.structure(s0.opt_state)
    assert float(m1["grad_norm"]) > 0.5  # the update was clipped
    np.testing.assert_allclose(float(m1["grad_norm"]), float(m0["grad_norm"]), rtol=1e-6)
    for a, b in zip(jax.tree.leaves(s1.params), jax.tree.leaves(s0.params), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
