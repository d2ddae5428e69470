"""Target tokenizer (conv FSQ autoencoder): shapes, vocabulary, FSQ^-1, boundary checks, a
few optimizer steps, the loss pieces, and the tokenizer registry."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from wmplan.tokenizers import registry
from wmplan.tokenizers import target as target_lib
from wmplan.tokenizers.fsq import FSQ

_B, _SIZE, _GRID = 2, 16, 4  # 16x16 images -> 4x4 = 16 tokens (2 downsamples)


# Test-only compile-speed knob: XLA's backend optimisations cost more compile time than these
# tiny programs ever run for; per-jit options leave every other test's compiles untouched.
_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})


def _key(seed):
    # rbg keys compile much faster than threefry on CPU (init draws ~90 parameter arrays).
    return jax.random.key(seed, impl="rbg")


@pytest.fixture(scope="module")
def setup():
    tok = registry.make_tokenizer("target", "tiny", image_size=_SIZE, grid=_GRID)
    images = jax.random.randint(jax.random.key(0), (_B, _SIZE, _SIZE, 3), 0, 256).astype(jnp.uint8)
    params = _jit(tok.init)(_key(1), images)
    return tok, params, images


def test_encode_decode_shapes_and_vocab(setup):
    tok, params, images = setup

    @_jit
    def run(params, images):  # one compile for the whole round trip
        tokens = tok.encode(params, images)
        decoded, decoded01 = tok.decode(params, tokens), tok.decode_float(params, tokens)
        return tokens, decoded, decoded01, tok.reconstruct(params, images)

    assert tok.num_tokens == _GRID * _GRID and tok.vocab_size == 8 * 5 * 5 * 5
    tokens, out, f, recon = run(params, images)
    assert tokens.shape == (_B, tok.num_tokens) and tokens.dtype == jnp.int32
    assert int(tokens.min()) >= 0 and int(tokens.max()) < tok.vocab_size
    assert out.shape == (_B, _SIZE, _SIZE, 3) and out.dtype == jnp.uint8
    assert f.dtype == jnp.float32 and float(f.min()) >= 0.0 and float(f.max()) <= 1.0
    np.testing.assert_array_equal(out, np.round(np.asarray(f) * 255).astype(np.uint8))
    # decode(encode(x)) equals the straight reconstruction: the index round trip is exact.
    np.testing.assert_allclose(f, recon, atol=1e-6)


def test_codes_are_fsq_inverse_and_grid_is_row_major(setup):
    tok, params, images = setup
    tokens, grid_codes = _jit(lambda p, x: (tok.encode(p, x), tok.encode_codes(p, x)))(
        params, images
    )  # grid_codes: f32 [B, g, g, D]
    codes = tok.codes(tokens)
    assert codes.shape == (_B, tok.num_tokens, 4) and codes.dtype == jnp.float32
    np.testing.assert_array_equal(codes, FSQ((8, 5, 5, 5)).indices_to_codes(tokens))
    np.testing.assert_allclose(codes.reshape(grid_codes.shape), grid_codes, atol=1e-6)
    np.testing.assert_allclose(codes[:, 1], grid_codes[:, 0, 1], atol=1e-6)  # row 0, col 1
    # codes takes any leading shape (vmap-friendly); decoding needs a batch [B, N].
    np.testing.assert_array_equal(tok.codes(tokens[0]), codes[0])
    with pytest.raises(ValueError, match=r"tokens must be int32 \[\.\.\., 16\]"):
        tok.codes(tokens[:, :3])
    with pytest.raises(ValueError, match=r"tokens must be int32 \[B, 16\]"):
        tok.decode(params, tokens[0])
    with pytest.raises(ValueError, match="dtype float32"):
        tok.decode(params, tokens.astype(jnp.float32))


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((_B, 8, 8, 3), np.uint8),  # wrong size
        np.zeros((_B, _SIZE, _SIZE, 3), np.float32),  # float dtype
        np.zeros((_SIZE, _SIZE, 3), np.uint8),  # no batch axis
        np.zeros((_B, _SIZE, _SIZE, 1), np.uint8),  # one channel
    ],
)
def test_bad_images_raise(setup, bad):
    tok, params, _ = setup
    with pytest.raises(ValueError, match=r"images must be uint8 \[B, 16, 16, 3\]"):
        tok.encode(params, bad)
    with pytest.raises(ValueError, match="images"):
        tok.loss(params, {"image": bad})


def test_config_validation():
    with pytest.raises(ValueError, match="power of two"):
        target_lib.TargetConfig(image_size=16, grid=3)
    with pytest.raises(ValueError, match="power of two"):
        target_lib.TargetConfig(image_size=24, grid=4)  # factor 6
    with pytest.raises(ValueError, match="channel_mult"):
        target_lib.TargetConfig(image_size=64, grid=8, channel_mult=(1, 2))
    assert target_lib.TargetConfig(image_size=64, grid=8).channels == (64, 128, 256, 256)


def test_loss_pieces():
    ramp = jnp.tile(jnp.arange(8.0)[None, None, :, None], (1, 8, 1, 3))  # x-slope 1 per pixel
    gx, gy = _jit(target_lib.sobel)(ramp)
    np.testing.assert_allclose(gx[:, :, 1:-1], 1.0)  # interior; the edge padding halves borders
    np.testing.assert_allclose(gy, 0.0)
    edge = _jit(target_lib.multiscale_edge_loss)
    assert float(edge(ramp, ramp + 3.0)) == 0.0  # a brightness shift keeps the edges
    assert float(edge(ramp, 2.0 * ramp)) > 0.0
    a = jnp.zeros((1, 4, 4, 3))
    np.testing.assert_allclose(target_lib.psnr(a, a + 0.1), [20.0], rtol=1e-5)  # mse 0.01


def test_a_few_adam_steps_reduce_the_loss(setup):
    tok, params, images = setup
    opt = optax.adam(3e-3)
    batch = {"image": images}

    @_jit
    def step(params, opt_state):
        (loss, metrics), grads = jax.value_and_grad(tok.loss, has_aux=True)(params, batch)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, metrics

    opt_state = opt.init(params)
    first = None
    for _ in range(20):
        params, opt_state, metrics = step(params, opt_state)
        first = metrics if first is None else first
    for name in ("loss", "l1", "l2", "edge", "psnr", "codebook_used_fraction"):
        assert np.isfinite(float(metrics[name])), name
    assert float(metrics["loss"]) < 0.8 * float(first["loss"])
    assert float(metrics["psnr"]) > float(first["psnr"])


def test_registry():
    assert registry.ALL_TOKENIZERS == tuple(sorted(registry.ALL_TOKENIZERS))
    assert set(registry.ALL_TOKENIZERS) == {"compact", "target"}
    with pytest.raises(ValueError, match="unknown tokenizer"):
        registry.make_tokenizer("vqgan", "tiny")
    with pytest.raises(ValueError, match="unknown preset"):
        registry.make_tokenizer("target", "huge")
    with pytest.raises(ValueError, match="unknown config field 'gird'"):
        registry.make_tokenizer("target", "tiny", gird=4)
    with pytest.raises(ValueError, match="grid expects int"):
        registry.make_tokenizer("target", "tiny", grid="4")
    cfg = registry.make_config("target", "small", grid=8, levels=[8, 8, 8, 5, 5, 5])
    assert cfg == dataclasses.replace(target_lib.preset("small"), grid=8, levels=(8, 8, 8, 5, 5, 5))
