"""wmplan.nn.layers: attention against a hand-written softmax, masks, adaLN-Zero, MM-DiT
stream separation and mixing, sine-cosine embeddings, patchify."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmplan.nn import layers

_B, _T, _S, _H, _DH = 1, 2, 3, 2, 4
# Test-only compile-speed knob (these programs are tiny); jitting init/apply also avoids eager
# dispatch compiling every primitive separately.
_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})


def _softmax_attention(q, k, v, mask):
    """Reference: per head softmax(q k^T / sqrt(Dh)) v, masked entries at -inf (numpy)."""
    q, k, v = (np.asarray(a, np.float64) for a in (q, k, v))
    logits = np.einsum("bthd,bshd->bhts", q, k) / np.sqrt(q.shape[-1])
    logits = np.where(mask[None, None], logits, -np.inf)
    w = np.exp(logits - logits.max(-1, keepdims=True))
    w = w / w.sum(-1, keepdims=True)
    return np.einsum("bhts,bshd->bthd", w, v)


def test_dot_product_attention_with_mask_equals_manual_softmax():
    kq, kk, kv = jax.random.split(jax.random.key(0), 3)
    q = jax.random.normal(kq, (_B, _T, _H, _DH))
    k = jax.random.normal(kk, (_B, _S, _H, _DH))
    v = jax.random.normal(kv, (_B, _S, _H, _DH))
    mask = np.array([[True, False, True], [False, True, False]])  # [T, S]
    out = layers.dot_product_attention(q, k, v, jnp.asarray(mask))
    np.testing.assert_allclose(out, _softmax_attention(q, k, v, mask), rtol=1e-5, atol=1e-6)
    # Query 1 sees only key 1, so its output is exactly v[:, 1].
    np.testing.assert_allclose(out[:, 1], v[:, 1], rtol=1e-6, atol=1e-6)
    # Masked keys do not matter: change the value of key 1 (hidden from query 0).
    out2 = layers.dot_product_attention(q, k, v.at[:, 1].add(10.0), jnp.asarray(mask))
    np.testing.assert_allclose(out2[:, 0], out[:, 0], rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="mask"):
        layers.dot_product_attention(q, k, v, jnp.ones((_T, _S), jnp.float32))


def test_attention_module_equals_manual_projection_and_softmax():
    x = jax.random.normal(jax.random.key(1), (_B, _S, 8))
    mask = jnp.asarray(np.tril(np.ones((_S, _S), bool)))  # causal
    mod = layers.Attention(num_heads=_H)
    params = _jit(mod.init)(jax.random.key(2), x)["params"]
    out = _jit(mod.apply)({"params": params}, x, mask=mask)

    def proj(name):
        p = params[name]
        return np.einsum("btc,chd->bthd", x, p["kernel"]) + p["bias"]

    ref = _softmax_attention(proj("query"), proj("key"), proj("value"), np.asarray(mask))
    ref = np.einsum("bthd,hdc->btc", ref, params["out"]["kernel"]) + params["out"]["bias"]
    np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-5)


def test_transformer_block_mask_isolates_token_zero():
    x = jax.random.normal(jax.random.key(3), (_B, _S, 8))
    mask = jnp.asarray(np.tril(np.ones((_S, _S), bool)))
    block = layers.TransformerBlock(num_heads=2, mlp_dim=16)
    params = _jit(block.init)(jax.random.key(4), x, mask)
    apply = _jit(block.apply)
    out = apply(params, x, mask)
    out2 = apply(params, x.at[:, 1:].multiply(-2.0), mask)
    assert out.shape == x.shape
    np.testing.assert_allclose(out2[:, 0], out[:, 0], atol=1e-6)  # causal: token 0 sees itself
    assert not np.allclose(out2[:, 1], out[:, 1])


def test_cross_attention_block_reads_memory():
    x = jax.random.normal(jax.random.key(5), (2, 3, 8))
    mem = jax.random.normal(jax.random.key(6), (2, 5, 8))
    block = layers.CrossAttentionBlock(num_heads=2, mlp_dim=16)
    params = _jit(block.init)(jax.random.key(7), x, mem)
    assert {"self_attn", "cross_attn", "mlp", "norm_memory"} <= set(params["params"])
    apply = _jit(block.apply)
    out = apply(params, x, mem)
    assert out.shape == x.shape
    # (A constant shift would vanish in the memory LayerNorm, so perturb with noise.)
    other = mem + jax.random.normal(jax.random.key(16), mem.shape)
    assert not np.allclose(apply(params, x, other), out)


def _perturb(params, seed, scale=0.3):
    """Non-zero weights everywhere (host-side numpy: no per-shape compiles)."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda p: np.asarray(p) + scale * rng.normal(size=p.shape), params)


def test_mmdit_block_zero_init_is_identity_and_streams_mix_when_trained():
    a = jax.random.normal(jax.random.key(8), (2, 3, 8))
    b = jax.random.normal(jax.random.key(9), (2, 5, 8))
    cond = jax.random.normal(jax.random.key(10), (2, 8))
    block = layers.MMDiTBlock(num_heads=2, mlp_dim=16)
    params = _jit(block.init)(jax.random.key(11), a, b, cond)
    apply = _jit(block.apply)
    p = params["params"]
    for name in ("mod", "qkv", "out", "mlp"):
        assert f"a_{name}" in p and f"b_{name}" in p
    # adaLN-Zero: every gate is 0 at init, so the block is the identity on both streams.
    a0, b0 = apply(params, a, b, cond)
    np.testing.assert_allclose(a0, a, atol=1e-6)
    np.testing.assert_allclose(b0, b, atol=1e-6)
    # With non-zero weights the joint attention carries stream a into stream b.
    trained = _perturb(params, 12)
    _, b1 = apply(trained, a, b, cond)
    a_other = a + jax.random.normal(jax.random.key(17), a.shape)  # LN would cancel a + const
    _, b2 = apply(trained, a_other, b, cond)
    assert not np.allclose(b1, b2, atol=1e-4)
    # The last block of a stack only lends stream a's keys/values: a comes back unchanged.
    last = layers.MMDiTBlock(num_heads=2, mlp_dim=16, a_pre_only=True)
    lp = _perturb(_jit(last.init)(jax.random.key(13), a, b, cond), 14)
    assert "a_mlp" not in lp["params"] and "a_out" not in lp["params"]
    last_apply = _jit(last.apply)
    a3, b3 = last_apply(lp, a, b, cond)
    np.testing.assert_array_equal(a3, a)
    assert not np.allclose(last_apply(lp, a_other, b, cond)[1], b3, atol=1e-4)


def test_modulate_and_timestep_embedding():
    x = jnp.full((1, 2, 4), 2.0)
    out = layers.modulate(x, jnp.full((1, 1, 4), 1.0), jnp.full((1, 1, 4), 0.5))
    np.testing.assert_allclose(out, 2.0 * 1.5 + 1.0)
    emb = layers.timestep_embedding(jnp.zeros((3,)), 8)
    np.testing.assert_allclose(emb, np.tile([1, 1, 1, 1, 0, 0, 0, 0], (3, 1)))  # cos 0, sin 0


def test_sincos_2d_embedding_shape_and_position_zero():
    dim, gh, gw = 16, 2, 3
    emb = layers.sincos_2d_pos_embed(dim, gh, gw)
    assert emb.shape == (gh * gw, dim) and emb.dtype == np.float32
    q = dim // 4
    # (row 0, col 0): sin 0 = 0 and cos 0 = 1 for both the row half and the column half.
    np.testing.assert_allclose(emb[0], [0] * q + [1] * q + [0] * q + [1] * q)
    # (row 0, col 1): row half unchanged; column half = [sin(w_i), cos(w_i)], w_0 = 1.
    np.testing.assert_allclose(emb[1, : dim // 2], emb[0, : dim // 2])
    np.testing.assert_allclose(emb[1, dim // 2], np.sin(1.0), rtol=1e-6)
    np.testing.assert_allclose(emb[1, dim // 2 + q], np.cos(1.0), rtol=1e-6)
    # (row 1, col 0) = index gw: the column half equals position 0's.
    np.testing.assert_allclose(emb[gw, dim // 2 :], emb[0, dim // 2 :])
    np.testing.assert_allclose(emb[gw, 0], np.sin(1.0), rtol=1e-6)
    with pytest.raises(ValueError, match="divisible by 4"):
        layers.sincos_2d_pos_embed(6, 2, 2)


def test_patchify_layout_and_roundtrip():
    images = jax.random.uniform(jax.random.key(15), (2, 8, 12, 3))
    patches = layers.patchify(images, 4)
    assert patches.shape == (2, 2 * 3, 4 * 4 * 3)
    # Patch 1 is row 0, column 1 of the patch grid.
    np.testing.assert_array_equal(patches[:, 1], images[:, 0:4, 4:8].reshape(2, -1))
    np.testing.assert_array_equal(patches[:, 3], images[:, 4:8, 0:4].reshape(2, -1))
    np.testing.assert_array_equal(layers.unpatchify(patches, 4, 8, 12), images)
    with pytest.raises(ValueError, match="patch_size"):
        layers.patchify(images, 5)
