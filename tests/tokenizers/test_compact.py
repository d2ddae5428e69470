"""CompACT tokenizer: encode/decode shapes and vocabularies, FSQ^-1, boundary checks, a few
optimizer steps, the MM-DiT's separate streams and joint attention, condition dropout,
MaskGIT decoding, the pretrained-ViT loader, frozen backbones and the registry."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from wmplan.tokenizers import backbones, registry
from wmplan.tokenizers.fsq import FSQ

_B, _SIZE, _GRID = 2, 16, 4  # 16x16 images; target grid 4x4 = 16 target tokens
_OVERRIDES = dict(
    image_size=_SIZE, target={"grid": _GRID}, encoder={"patch_size": 4}, resampler_depth=1
)


# Test-only compile-speed knob: XLA's backend optimisations cost more compile time than these
# tiny programs ever run for; per-jit options leave every other test's compiles untouched.
_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})


def _key(seed):
    # rbg keys compile much faster than threefry on CPU (init draws ~200 parameter arrays).
    return jax.random.key(seed, impl="rbg")


@pytest.fixture(scope="module")
def setup():
    tok = registry.make_tokenizer("compact", "tiny", **_OVERRIDES)
    images = jax.random.randint(jax.random.key(0), (_B, _SIZE, _SIZE, 3), 0, 256)
    images = images.astype(jnp.uint8)
    # Stand-in for trained target params (test_target.py tests the target's own init): random
    # host arrays of the right shapes cost no compile.
    rng = np.random.default_rng(0)
    shapes = jax.eval_shape(tok.target.init, jax.random.key(0), images)
    target_params = jax.tree.map(lambda s: 0.1 * rng.standard_normal(s.shape, np.float32), shapes)
    params = _jit(tok.init)(_key(1), images, target_params=target_params)
    np.testing.assert_array_equal(
        params["target"]["decoder"]["conv_out"]["kernel"],
        target_params["decoder"]["conv_out"]["kernel"],
    )
    return tok, params, images


def _perturb(tree, seed, scale=0.3):
    """Random non-zero weights: adaLN-Zero makes the freshly initialised MM-DiT ignore z.

    On the host with numpy: eager jax.random calls would compile once per leaf shape.
    """
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda p: np.asarray(p) + scale * rng.normal(size=p.shape), tree)


def test_encode_shapes_vocab_and_codes(setup):
    tok, params, images = setup
    assert (tok.num_tokens, tok.vocab_size) == (8, 64_000)
    assert (tok.num_target_tokens, tok.mask_id) == (_GRID * _GRID, 1000)
    run = _jit(lambda p, x: (tok.encode(p, x), tok.encode_codes(p, x)))
    tokens, st_codes = run(params, images)
    assert tokens.shape == (_B, 8) and tokens.dtype == jnp.int32
    assert int(tokens.min()) >= 0 and int(tokens.max()) < tok.vocab_size
    codes = tok.codes(tokens)
    assert codes.shape == (_B, 8, 6) and codes.dtype == jnp.float32
    np.testing.assert_array_equal(codes, FSQ((8, 8, 8, 5, 5, 5)).indices_to_codes(tokens))
    np.testing.assert_allclose(codes, st_codes, atol=1e-6)
    with pytest.raises(ValueError, match=r"tokens must be int32 \[B, 8\]"):
        tok.decode_target_tokens(params, tokens[0], jax.random.key(0))


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((_B, 32, 32, 3), np.uint8),  # wrong size
        np.zeros((_B, _SIZE, _SIZE, 3), np.float32),  # float dtype
        np.zeros((_SIZE, _SIZE, 3), np.uint8),  # no batch axis
    ],
)
def test_bad_images_raise(setup, bad):
    tok, params, _ = setup
    with pytest.raises(ValueError, match=r"images must be uint8 \[B, 16, 16, 3\]"):
        tok.encode(params, bad)
    with pytest.raises(ValueError, match="images"):
        tok.loss(params, {"image": bad}, jax.random.key(0))


def test_bad_target_tokens_raise(setup):
    tok, params, images = setup
    with pytest.raises(ValueError, match=r"batch\['target_tokens'\]"):
        tok.loss(
            params,
            {"image": images, "target_tokens": jnp.zeros((_B, 5), jnp.int32)},
            jax.random.key(0),
        )


def test_a_few_adam_steps_reduce_the_loss(setup):
    tok, params, images = setup
    targets = jax.random.randint(jax.random.key(2), (_B, tok.num_target_tokens), 0, 1000)
    batch = {"image": images, "target_tokens": targets}
    opt = optax.adam(3e-3)
    key = jax.random.key(3)  # one fixed key: the same masks every step

    def loss_fn(compact, target):
        return tok.loss({"compact": compact, "target": target}, batch, key)

    @_jit
    def step(compact, opt_state, target):
        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(compact, target)
        updates, opt_state = opt.update(grads, opt_state, compact)
        return optax.apply_updates(compact, updates), opt_state, metrics

    compact, opt_state = params["compact"], opt.init(params["compact"])
    first = None
    for _ in range(20):
        compact, opt_state, metrics = step(compact, opt_state, params["target"])
        first = metrics if first is None else first
    # zero-init head: uniform over the 1000 target ids
    np.testing.assert_allclose(first["cross_entropy"], np.log(1000.0), rtol=1e-3)
    usage_term = tok.config.usage_weight * (1.0 - first["level_usage"])
    np.testing.assert_allclose(first["loss"], first["cross_entropy"] + usage_term, rtol=1e-6)
    assert 0.0 < float(first["level_usage"]) <= 1.0
    assert float(metrics["loss"]) < 0.7 * float(first["loss"])
    assert float(metrics["accuracy"]) > float(first["accuracy"])
    assert 0.0 < float(metrics["mask_ratio"]) <= 1.0
    assert np.isfinite(float(metrics["codebook_perplexity"]))


def test_mmdit_streams_have_separate_weights(setup):
    tok, params, _ = setup
    dec = params["compact"]["decoder"]
    assert {
        "compact_embed",
        "compact_pos",
        "null_compact",
        "target_embed",
        "target_pos",
        "head",
    } <= set(dec)
    assert dec["target_embed"]["embedding"].shape == (1001, 32)  # target vocab + mask id
    for i in range(tok.config.decoder_depth - 1):
        block = dec[f"block_{i}"]
        for name in ("mod", "qkv", "out", "mlp"):
            a, b = block[f"a_{name}"], block[f"b_{name}"]
            assert jax.tree.map(jnp.shape, a) == jax.tree.map(jnp.shape, b)
        assert not np.allclose(block["a_qkv"]["kernel"], block["b_qkv"]["kernel"])
    last = dec[f"block_{tok.config.decoder_depth - 1}"]
    assert "a_mlp" not in last and "b_mlp" in last  # SD3: the last context block is pre-only


def test_joint_attention_mixes_streams_and_dropout_cuts_the_condition(setup):
    tok, params, _ = setup
    p = {**params, "compact": _perturb(params["compact"], 4)}
    k1, k2, k3 = jax.random.split(jax.random.key(5), 3)
    codes_a = tok.codes(jax.random.randint(k1, (_B, 8), 0, tok.vocab_size))
    codes_b = tok.codes(jax.random.randint(k2, (_B, 8), 0, tok.vocab_size))
    inputs = jax.random.randint(k3, (_B, tok.num_target_tokens), 0, tok.mask_id + 1)
    logits = _jit(tok.target_logits)
    on, off = jnp.zeros((_B,), bool), jnp.ones((_B,), bool)
    la = logits(p, codes_a, inputs, on)
    assert la.shape == (_B, tok.num_target_tokens, 1000) and la.dtype == jnp.float32
    assert not np.allclose(la, logits(p, codes_b, inputs, on), atol=1e-4)
    np.testing.assert_array_equal(logits(p, codes_a, inputs, off), logits(p, codes_b, inputs, off))
    # Dropout is per example: dropping row 0 only leaves row 1 conditional.
    mixed = logits(p, codes_a, inputs, jnp.array([True, False]))
    np.testing.assert_array_equal(mixed[1], la[1])
    assert not np.allclose(mixed[0], la[0], atol=1e-4)


def test_decode_returns_valid_target_tokens_and_images(setup):
    tok, params, images = setup

    @_jit
    def run(params, images, key):  # one compile: target tokens, and pixels via `decode`
        tokens = tok.encode(params, images)
        tt = tok.decode_target_tokens(params, tokens, key, steps=3, guidance=2.0)
        out = tok.decode(params, tokens, key, steps=3, guidance=2.0)
        return tt, out, tok.target.decode(params["target"], tt)

    tt, out, ref = run(params, images, jax.random.key(6))
    assert tt.shape == (_B, tok.num_target_tokens) and tt.dtype == jnp.int32
    assert int(tt.min()) >= 0 and int(tt.max()) < tok.mask_id  # no mask id left
    assert out.shape == (_B, _SIZE, _SIZE, 3) and out.dtype == jnp.uint8
    # decode = D_psi(decode_target_tokens); deterministic given the key, and the key matters.
    np.testing.assert_array_equal(out, ref)
    tt2, out2, _ = run(params, images, jax.random.key(6))
    np.testing.assert_array_equal(tt, tt2)
    np.testing.assert_array_equal(out, out2)
    tt3, _, _ = run(params, images, jax.random.key(7))
    assert not np.array_equal(tt, tt3)


@pytest.fixture(scope="module")
def vit(setup):
    tok, _, _ = setup
    config = tok.config.encoder
    dummy = jnp.zeros((1, _SIZE, _SIZE, 3), jnp.float32)
    params = _jit(backbones.vit_from_config(config).init)(_key(8), dummy)["params"]
    # Non-trivial final LN affine, so that re-initialisation is visible.
    params["final_norm"] = {
        "scale": params["final_norm"]["scale"] + 0.5,
        "bias": params["final_norm"]["bias"] - 0.25,
    }
    return config, params


@pytest.mark.parametrize("suffix", [".npz", ".msgpack"])
def test_pretrained_vit_round_trip(vit, tmp_path, suffix):
    config, saved = vit
    path = tmp_path / f"vit{suffix}"
    backbones.save_vit_params(path, saved)
    loaded = backbones.load_pretrained_vit(path, config)
    flat_saved = backbones._flatten(saved)
    flat_loaded = backbones._flatten(loaded)
    assert set(flat_loaded) == set(flat_saved)
    for name, value in flat_saved.items():
        if name.startswith("final_norm/"):
            continue
        np.testing.assert_array_equal(flat_loaded[name], value, err_msg=name)
    np.testing.assert_array_equal(loaded["final_norm"]["scale"], 1.0)  # CompACT Sec. E
    np.testing.assert_array_equal(loaded["final_norm"]["bias"], 0.0)
    kept = backbones.load_pretrained_vit(path, config, reinit_final_norm=False)
    np.testing.assert_array_equal(kept["final_norm"]["scale"], saved["final_norm"]["scale"])


def test_pretrained_vit_errors(vit, tmp_path):
    config, saved = vit
    with pytest.raises(FileNotFoundError, match="not found"):
        backbones.load_pretrained_vit(tmp_path / "missing.npz", config)
    flat = {k: np.asarray(v) for k, v in backbones._flatten(saved).items()}
    bad = dict(flat, **{"block_0/mlp/fc1/kernel": np.zeros((32, 65), np.float32)})
    np.savez(tmp_path / "shape.npz", **bad)
    with pytest.raises(ValueError, match=r"'block_0/mlp/fc1/kernel' has shape \(32, 65\)"):
        backbones.load_pretrained_vit(tmp_path / "shape.npz", config)
    np.savez(tmp_path / "missing_param.npz", **{k: v for k, v in flat.items() if k != "pos_embed"})
    with pytest.raises(ValueError, match="missing parameter 'pos_embed'"):
        backbones.load_pretrained_vit(tmp_path / "missing_param.npz", config)
    np.savez(tmp_path / "extra.npz", **flat, cls_token=np.zeros((1, 1, 32), np.float32))
    with pytest.raises(ValueError, match="'cls_token'"):
        backbones.load_pretrained_vit(tmp_path / "extra.npz", config)


def test_frozen_backbone_and_trainable_mask(setup, vit, tmp_path):
    tok, params, images = setup
    config, saved = vit
    path = tmp_path / "vit.npz"
    backbones.save_vit_params(path, saved)
    frozen_tok = registry.make_tokenizer(
        "compact", "tiny", **{**_OVERRIDES, "encoder": {"patch_size": 4, "frozen": True}}
    )
    p = frozen_tok.load_backbone(params, str(path))
    np.testing.assert_array_equal(
        p["compact"]["encoder"]["backbone"]["pos_embed"], saved["pos_embed"]
    )
    np.testing.assert_array_equal(p["compact"]["encoder"]["backbone"]["final_norm"]["bias"], 0.0)
    # Gradients stop at the backbone's blocks; its re-initialised final LayerNorm still learns.
    vit_frozen = backbones.vit_from_config(frozen_tok.config.encoder)
    x = images.astype(jnp.float32) / 255.0
    grad_fn = _jit(jax.grad(lambda q: jnp.sum(vit_frozen.apply({"params": q}, x) ** 3)))
    grads = grad_fn(p["compact"]["encoder"]["backbone"])
    assert float(jnp.abs(grads["block_0"]["mlp"]["fc1"]["kernel"]).max()) == 0.0
    assert float(jnp.abs(grads["patch_embed"]["kernel"]).max()) == 0.0
    assert float(jnp.abs(grads["final_norm"]["scale"]).max()) > 0.0
    mask = frozen_tok.trainable_mask(p)
    assert not any(jax.tree.leaves(mask["target"]))
    assert not mask["compact"]["encoder"]["backbone"]["block_0"]["attn"]["query"]["kernel"]
    assert mask["compact"]["encoder"]["backbone"]["final_norm"]["scale"]
    assert all(jax.tree.leaves(mask["compact"]["decoder"]))
    assert all(jax.tree.leaves(tok.trainable_mask(params)["compact"]))  # not frozen: all train


def test_registry_overrides_and_paper_size():
    tok = registry.make_tokenizer("compact", "tiny", image_size=64, num_tokens=16)
    cfg = tok.config
    assert cfg.image_size == cfg.encoder.image_size == cfg.target.image_size == 64
    assert tok.num_tokens == 16 and tok.num_target_tokens == 8 * 8  # tiny target grid 8
    with pytest.raises(ValueError, match="unknown config field 'patch'"):
        registry.make_tokenizer("compact", "tiny", encoder={"patch": 4})
    with pytest.raises(ValueError, match="must equal target.image_size"):
        registry.make_tokenizer("compact", "tiny", encoder={"image_size": 64})
    bf16 = registry.make_config("compact", "tiny", dtype="bfloat16")
    assert bf16.dtype == bf16.encoder.dtype == "bfloat16" and bf16.target.dtype == "float32"
    # CompACT reports 775M parameters for E_compact + D_compact + D_psi at Tab. 4 sizes.
    paper = registry.make_tokenizer("compact", "paper")
    shapes = jax.eval_shape(
        paper.init, jax.random.key(0), jax.ShapeDtypeStruct((1, 256, 256, 3), jnp.uint8)
    )
    count = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(shapes))
    assert 740e6 < count < 810e6, count
    assert dataclasses.asdict(paper.config)["decoder_dim"] == 1024


def test_attention_implementation_reaches_resampler_and_decoder():
    """`attention` picks the kernels of the resampler's and D_compact's attention, not the
    parameters; it needs bf16, and tracing the cuDNN model on a CPU fails in JAX's cuDNN
    attention (so the choice reaches the kernels)."""
    assert registry.make_config("compact", "tiny").attention == "xla"
    with pytest.raises(ValueError, match="CompactConfig.attention must be one of"):
        registry.make_config("compact", "tiny", attention="flash")
    with pytest.raises(ValueError, match='attention="cudnn" needs dtype="bfloat16"'):
        registry.make_config("compact", "tiny", attention="cudnn")
    xla = registry.make_tokenizer("compact", "tiny", dtype="bfloat16", **_OVERRIDES)
    cudnn = registry.make_tokenizer(
        "compact", "tiny", dtype="bfloat16", attention="cudnn", **_OVERRIDES
    )
    assert (xla.decoder.attention, xla.encoder.resampler.attention) == ("xla", "xla")
    assert (cudnn.decoder.attention, cudnn.encoder.resampler.attention) == ("cudnn", "cudnn")
    images = jax.ShapeDtypeStruct((1, _SIZE, _SIZE, 3), jnp.uint8)
    jax.eval_shape(xla.init, jax.random.key(0), images)  # XLA: traces on a CPU
    if jax.default_backend() == "cpu":
        with pytest.raises(RuntimeError, match="cuDNN"):
            jax.eval_shape(cudnn.init, jax.random.key(0), images)


def test_target_features_read_the_target_code_grid(setup):
    """features="target": no ViT; E_compact is the resampler over the frozen target tokenizer's
    codes of the image (+ a position embedding), the same from images (encode) as from cached
    target tokens (loss); the target params get no gradient and stay untrained."""
    _, base_params, images = setup
    tok = registry.make_tokenizer("compact", "tiny", **_OVERRIDES, features="target")
    params = _jit(tok.init)(_key(1), images, target_params=base_params["target"])
    enc = params["compact"]["encoder"]
    assert set(enc) == {"resampler"}  # no backbone
    assert enc["resampler"]["pos_embed"].shape == (_GRID * _GRID, tok.config.resampler_dim)
    enc = jax.tree.map(np.asarray, _perturb(enc, 5, scale=0.1))
    params = {**params, "compact": {**params["compact"], "encoder": enc}}
    tokens = _jit(tok.encode)(params, images)
    # By hand: the target's codes of the images, through the resampler, FSQ.
    codes_t = tok.target.codes(tok.target.encode(params["target"], images))  # [B, M, D_t]
    latents = tok.encoder.resampler.apply({"params": enc["resampler"]}, codes_t)
    np.testing.assert_array_equal(tokens, tok.fsq.codes_to_indices(tok.fsq.quantize(latents)))
    # The position embedding matters: permuting the grid changes the tokens' latents.
    shuffled = tok.encoder.resampler.apply({"params": enc["resampler"]}, codes_t[:, ::-1])
    assert float(jnp.abs(shuffled - latents).max()) > 1e-3
    targets = tok.target_tokens(params, images)
    key = _key(3)
    loss_cached, _ = _jit(tok.loss)(params, {"image": images, "target_tokens": targets}, key)
    loss_here, _ = _jit(tok.loss)(params, {"image": images}, key)
    np.testing.assert_allclose(loss_cached, loss_here, rtol=1e-6)
    grads = _jit(jax.grad(lambda p: tok.loss(p, {"image": images}, key)[0]))(params)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads["target"]))
    assert float(jnp.abs(grads["compact"]["encoder"]["resampler"]["pos_embed"]).max()) > 0.0
    assert not any(jax.tree.leaves(tok.trainable_mask(params)["target"]))
    assert all(jax.tree.leaves(tok.trainable_mask(params)["compact"]))
    with pytest.raises(ValueError, match="features must be one of"):
        registry.make_tokenizer("compact", "tiny", features="dino")
    with pytest.raises(ValueError, match="backbone_path loads ViT weights"):
        registry.make_tokenizer("compact", "tiny", features="target", backbone_path="vit.npz")
