"""Inverse dynamics model: config and input validation, FiLM conditioning, action
normalisation, a tiny IDM learning a synthetic token-shift task, and train_idm end to end.

The synthetic task: frame 0 holds N random ids of a vocabulary of V = 8; frame 1 is frame 0
shifted by k in {0, 1, 2, 3} (mod V); the action is a deterministic function of k,
``0.05 * (2 k / 3 - 1, 1 - 2 (k mod 2))`` (both dimensions in the bounds +-0.05).
"""

from __future__ import annotations

import dataclasses
import json

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from wmplan.nn.layers import sincos_1d_pos_embed, sincos_2d_pos_embed
from wmplan.policies.idm import IDMConfig, InverseDynamics, preset, token_place_embed
from wmplan.train.idm import IDMRun, action_metrics, evaluate_idm, load_idm, train_idm

_B, _N, _V, _K, _A = 64, 4, 8, 4, 2
_BOUND = 0.05
_TRAIN_STEPS = 1000
# Measured (seeds below, CPU): after 1000 steps eps-MSE ~0.03 (from ~1.4 at init) and
# R^2 0.95 (20 sampling steps) / 0.97 (100 = all steps); at 1200 steps 0.99. The thresholds
# leave margin for other seeds / XLA builds.
_R2_MIN = 0.8


def _task(key: jax.Array, batch: int) -> dict[str, jax.Array]:
    k1, k2 = jax.random.split(key)
    f0 = jax.random.randint(k1, (batch, _N), 0, _V)
    k = jax.random.randint(k2, (batch,), 0, _K)
    f1 = (f0 + k[:, None]) % _V
    action = _BOUND * jnp.stack([2.0 * k / (_K - 1) - 1.0, 1.0 - 2.0 * (k % 2)], -1)
    return {"tokens": jnp.stack([f0, f1], 1).astype(jnp.int32), "action": action}


def _config(**kw) -> IDMConfig:
    return preset(
        "tiny",
        num_tokens=_N,
        vocab_size=_V,
        action_dim=_A,
        action_low=(-_BOUND,) * _A,
        action_high=(_BOUND,) * _A,
        **kw,
    )


@pytest.fixture(scope="module")
def idm():
    return InverseDynamics(_config())


@pytest.fixture(scope="module")
def trained(idm):
    """(params, losses): the tiny IDM after _TRAIN_STEPS AdamW steps on fresh task batches."""
    params = jax.jit(idm.init)(jax.random.key(0))
    tx = optax.adamw(3e-3)

    @jax.jit
    def step(params, opt, key):
        k_batch, k_loss = jax.random.split(key)
        grads, loss = jax.grad(lambda p: idm.loss(p, _task(k_batch, _B), k_loss), has_aux=True)(
            params
        )
        updates, opt = tx.update(grads, opt, params)
        return optax.apply_updates(params, updates), opt, loss["eps_mse"]

    opt, losses = tx.init(params), []
    for i in range(_TRAIN_STEPS):
        params, opt, loss = step(params, opt, jax.random.key(i + 1))
        losses.append(loss)
    return params, np.asarray(jax.device_get(losses))


def test_config_validation_names_the_field():
    for field, value in (("dim", 0), ("heads", 3), ("denoiser_layers", 1), ("sample_steps", 101)):
        with pytest.raises(ValueError, match=field):
            _config(**{field: value})
    with pytest.raises(ValueError, match="action_high"):
        preset("tiny", num_tokens=_N, vocab_size=_V, action_dim=_A, action_low=(0.0, 0.0))
    with pytest.raises(ValueError, match="action_low"):
        _config().__class__(**{**dataclasses.asdict(_config()), "action_low": (0.1, 0.1)})
    with pytest.raises(ValueError, match="action_low"):
        preset("tiny", action_dim=2, action_low=(0.0,), action_high=(1.0,))
    with pytest.raises(ValueError, match="name"):
        preset("huge")
    for field in ("pos_embed", "frame_fusion"):
        with pytest.raises(ValueError, match=field):
            _config(**{field: "rotary"})
    with pytest.raises(ValueError, match="dim must be even"):
        _config(dim=33, heads=1, pos_embed="sincos")
    paper = preset("paper")
    assert (paper.depth, paper.dim, paper.mlp_dim, paper.heads) == (4, 512, 2048, 8)  # Tab. 5
    assert (paper.denoiser_layers, paper.denoiser_hidden, paper.diffusion_steps) == (4, 512, 1000)
    assert paper.num_sample_steps == 1000 and _config(sample_steps=20).num_sample_steps == 20


def test_bad_inputs_raise_naming_the_argument(idm):
    params = jax.eval_shape(idm.init, jax.random.key(0))
    good = _task(jax.random.key(0), 2)
    key = jax.random.key(1)
    with pytest.raises(ValueError, match=r"tokens must hold token ids in \[0, 8\)"):
        idm.predict(params, good["tokens"].at[0, 1, 2].set(_V), key)
    with pytest.raises(ValueError, match="tokens must be int"):
        idm.predict(params, good["tokens"][:, :1], key)
    with pytest.raises(ValueError, match="tokens must be int"):
        idm.predict(params, good["tokens"].astype(jnp.float32), key)
    with pytest.raises(ValueError, match="steps"):
        idm.predict(params, good["tokens"], key, steps=101)
    with pytest.raises(ValueError, match=r'batch\["action"\].*action_dim 2'):
        idm.loss(params, {**good, "action": jnp.zeros((2, 3))}, key)
    with pytest.raises(ValueError, match=r'batch\["tokens"\] must hold token ids'):
        idm.loss(params, {**good, "tokens": good["tokens"] - 1}, key)
    with pytest.raises(ValueError, match="'action'"):
        idm.loss(params, {"tokens": good["tokens"]}, key)


def test_normalisation_maps_the_bounds_to_plus_minus_one(idm):
    a = jnp.array([[-_BOUND, _BOUND], [0.0, 0.025]])
    np.testing.assert_allclose(idm.normalize(a), [[-1.0, 1.0], [0.0, 0.5]], atol=1e-6)
    np.testing.assert_allclose(idm.denormalize(idm.normalize(a)), a, atol=1e-7)
    raw = InverseDynamics(preset("tiny", num_tokens=_N, vocab_size=_V, action_dim=_A))
    np.testing.assert_array_equal(raw.normalize(a), a)


def test_film_conditioning(idm, trained):
    params = trained[0]
    denoise = jax.jit(idm.denoise)
    x = jax.random.normal(jax.random.key(3), (3, _A))
    t = jnp.array([0, 50, 99])
    obs = jax.random.normal(jax.random.key(4), (3, idm.config.dim))
    out = denoise(params, x, t, obs)
    assert out.shape == (3, _A)
    # The conditioning vector changes the output, row by row.
    moved = denoise(params, x, t, obs + 1.0)
    assert np.all(np.abs(np.asarray(moved - out)).max(-1) > 1e-4)
    # With every FiLM projection at zero (scale = shift = 0) the denoiser is the plain MLP
    # Dense -> SiLU -> ... -> Dense of its fc layers, whatever the conditioning.
    den = jax.tree.map(lambda v: v, params["denoiser"])
    for i in range(idm.config.denoiser_layers - 1):
        den[f"film{i}"] = jax.tree.map(jnp.zeros_like, den[f"film{i}"])
    zeroed = {**params, "denoiser": den}
    h = x
    for i in range(idm.config.denoiser_layers):
        h = h @ den[f"fc{i}"]["kernel"] + den[f"fc{i}"]["bias"]
        if i < idm.config.denoiser_layers - 1:
            h = nn.silu(h)
    np.testing.assert_allclose(denoise(zeroed, x, t, obs), h, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(denoise(zeroed, x, t, -obs), h, rtol=1e-5, atol=1e-6)


def test_tiny_idm_learns_the_token_shift_task(idm, trained):
    params, losses = trained
    first, last = losses[:50].mean(), losses[-50:].mean()
    assert last < 0.2 * first, (first, last)  # measured ~1.4 -> ~0.03
    test = _task(jax.random.key(99), 256)
    predict = jax.jit(idm.predict, static_argnames="steps")
    true = np.asarray(test["action"])
    for steps in (20, None):  # respaced 20 steps and all T = 100
        pred = np.asarray(predict(params, test["tokens"], jax.random.key(5), steps=steps))
        assert pred.shape == (256, _A) and np.all(np.abs(pred) <= _BOUND + 1e-6)  # clipped
        metrics = action_metrics(pred, true)
        assert metrics["r2"] > _R2_MIN, (steps, metrics)


def test_place_embedding_and_the_encoder_variants():
    # N = 16 is a 4 x 4 grid: 2-D sine-cosine (rows, then columns); N = 6 is not: 1-D; both
    # at the learned rows' init scale (RMS 0.02), not the raw sine-cosine's 1/sqrt(2).
    scale = 0.02 * np.sqrt(2.0)
    grid = token_place_embed(8, 16)
    np.testing.assert_allclose(grid, sincos_2d_pos_embed(8, 4, 4) * scale, rtol=1e-6)
    np.testing.assert_allclose(np.sqrt(np.mean(grid**2)), 0.02, rtol=1e-6)
    np.testing.assert_allclose(grid[5, :4], grid[6, :4])  # same row -> same row half
    np.testing.assert_allclose(
        token_place_embed(8, 6), sincos_1d_pos_embed(8, np.arange(6)) * scale, rtol=1e-6
    )
    tokens = _task(jax.random.key(3), 5)["tokens"]
    shapes = {}
    for pos, fusion in (("learned", "sequence"), ("sincos", "channels")):
        model = InverseDynamics(_config(pos_embed=pos, frame_fusion=fusion))
        params = jax.jit(model.init)(jax.random.key(0))
        shapes[pos] = {k: v.shape for k, v in params["encoder"].items() if k.endswith("_embed")}
        obs = model.encode(params, tokens)
        assert obs.shape == (5, 32) and bool(jnp.all(jnp.isfinite(obs)))
        if fusion == "channels":  # one projection of the two frames' concatenated embeddings
            assert params["encoder"]["fuse"]["kernel"].shape == (64, 32)
            # swapping the frames changes the code: the fusion knows which frame is which
            swapped = model.encode(params, tokens[:, ::-1])
            assert float(jnp.abs(swapped - obs).max()) > 1e-4
    # the default keeps its learned (frame, token) table (checkpoints restore unchanged);
    # sincos learns only a row per frame
    assert shapes["learned"]["pos_embed"] == (2, _N, 32) and "frame_embed" not in shapes["learned"]
    assert shapes["sincos"]["frame_embed"] == (2, 1, 32) and "pos_embed" not in shapes["sincos"]


def test_action_metrics_by_hand():
    true = np.array([[0.0, 1.0], [2.0, 1.0], [4.0, 1.0]])
    pred = np.array([[1.0, 1.0], [2.0, 1.0], [3.0, 2.0]])
    # dim 0: SS_res = 2, SS_tot = 8 -> R^2 0.75; dim 1 has no variance (left out).
    assert action_metrics(pred, true) == {"l1": pytest.approx(3 / 6), "r2": pytest.approx(0.75)}


@pytest.mark.slow
def test_train_idm_runs_reloads_and_evaluates(tmp_path_factory, capsys):
    # Reuses the session's tiny dataset + tokenizer (tests/data/test_tokens.py), built once per
    # test process (~45 s on 2 cores when this test happens to be the first to need it).
    from tests.data.test_tokens import ACTION_DIM, tiny_world

    world = tiny_world(tmp_path_factory)
    out = tmp_path_factory.mktemp("idm") / "run"
    run = IDMRun(
        preset="tiny",
        overrides=(("diffusion_steps", 20), ("token_embed", "digits")),
        batch_size=8,
        steps=4,
        lr=1e-3,
        warmup_steps=1,
        log_every=2,
        ckpt_every=2,
    )
    idm, params, history = train_idm(world.tokenizer, world.data, str(out), run, progress=False)
    assert [r["step"] for r in history] == [2, 4]
    assert all(np.isfinite(r["loss"]) for r in history)
    config = json.loads((out / "config.json").read_text())
    assert config["idm"]["action_dim"] == ACTION_DIM == idm.action_dim
    assert config["idm"]["action_low"] == [-1.0] * ACTION_DIM
    # the tokenizer's FSQ levels travel in the config: "digits" embeds ids by them
    from wmplan.train.tokenizer import load_tokenizer

    tok, _ = load_tokenizer(world.tokenizer)
    assert tuple(config["idm"]["levels"]) == tuple(tok.fsq.levels) == idm.config.levels
    assert int(np.prod(idm.config.levels)) == idm.config.vocab_size
    assert set(params["encoder"]["embed"]) == {"digits"}
    loaded, loaded_params = load_idm(out)
    assert loaded.config == idm.config
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(loaded_params), strict=True):
        np.testing.assert_array_equal(a, b)
    metrics = evaluate_idm(out, world.heldout, steps=5, batch_size=16)
    assert np.isfinite(metrics["l1"]) and np.isfinite(metrics["r2"]) and metrics["pairs"] > 0

    # `wmplan eval idm`: the same numbers (same seed), in idm_eval.json; a folder that is not
    # an IDM run is an error that names the argument
    from wmplan import cli

    report_dir = tmp_path_factory.mktemp("idm_eval")
    argv = ["eval", "idm", str(out), "--data", str(world.heldout), "--out", str(report_dir)]
    assert cli.main([*argv, "--steps", "5", "--batch-size", "16"]) == 0
    (row,) = json.loads((report_dir / "idm_eval.json").read_text())["results"]
    assert row["l1"] == pytest.approx(metrics["l1"]) and row["r2"] == pytest.approx(metrics["r2"])
    assert row["pairs"] == metrics["pairs"] and row["num_tokens"] == idm.config.num_tokens
    assert not list(report_dir.glob("*.tmp"))
    not_a_run = [str(report_dir), "--data", str(world.heldout), "--out", str(report_dir)]
    assert cli.main(["eval", "idm", *not_a_run]) == 2
    assert "run_dir: no config.json" in capsys.readouterr().err
