"""fit, train_step and the optimizer: learning, exact resume, logs, schedule, decay mask."""

import importlib.util
import json
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmplan.train import (
    OptimConfig,
    TrainState,
    decay_mask,
    fit,
    make_optimizer,
    make_schedule,
    read_metrics,
    train_step,
)

# The fit tests train linear regression (it compiles in a fraction of the time an MLP takes on
# a busy 2-core CPU); the weight-decay mask is checked on a real flax MLP's tree.
_B, _D, _W = 16, 4, 8  # batch, input dim, MLP hidden width
_W_TRUE = np.array([[1.0], [-2.0], [0.5], [3.0]], np.float32)  # [D, 1]


class _MLP(nn.Module):
    @nn.compact
    def __call__(self, x):  # f32 [B, D] -> f32 [B, 1]
        x = nn.LayerNorm()(nn.Dense(_W)(x))
        return nn.Dense(1)(jnp.tanh(x))


def _init(key):
    return {"w": jax.random.normal(key, (_D, 1)), "b": jnp.zeros((1,))}  # f32 [D, 1], [1]


def _batch(step):
    """The batch of update `step`: a function of the step only (exact resume)."""
    x = np.random.default_rng(1000 + step).normal(size=(_B, _D)).astype(np.float32)
    return {"x": x, "y": x @ _W_TRUE + 0.5}


def _loss(params, batch, key):
    # The key jitters the inputs, so a resume that drew other keys would not match bit for bit.
    x = batch["x"] + 1e-2 * jax.random.normal(key, batch["x"].shape)
    err = x @ params["w"] + params["b"] - batch["y"]  # f32 [B, 1]
    mse = jnp.mean(err**2)
    return mse, {"mse": mse, "max_err": jnp.max(jnp.abs(err))}


def _fit(out, steps=None, **kw):
    args = dict(
        init_fn=_init,
        loss_fn=_loss,
        batches=_batch,
        optim=OptimConfig(lr=1e-1, warmup_steps=2, total_steps=60, weight_decay=1e-4),
        steps=steps,
        out=out,
        config={"model": {"width": _W}, "data": {"batch": _B}},
        seed=0,
        log_every=2,
        ckpt_every=3,
        progress=False,
        tensorboard=False,
    )
    args.update(kw)
    return fit(**args)


def _leaves_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb, strict=True))


def test_loss_goes_down(tmp_path):
    state, history = _fit(tmp_path / "run", 60, log_every=20, ckpt_every=60)
    eval_batch = _batch(10_000)
    key = jax.random.key(0)
    initial = float(_loss(_init(jax.random.split(jax.random.key(0))[0]), eval_batch, key)[0])
    final = float(_loss(state.params, eval_batch, key)[0])
    assert int(state.step) == 60
    assert final < 0.2 * initial, (initial, final)
    assert [r["step"] for r in history] == [20, 40, 60]


def test_exact_resume_after_interruption(tmp_path):
    ref_state, ref_hist = _fit(tmp_path / "ref", 10)

    # Interruption 1 at a checkpoint boundary: fit(steps=6), later fit(steps=10).
    out = tmp_path / "resumed"
    _fit(out, 6)

    # Interruption 2 mid-way, after a record that the checkpoint does not cover: the second
    # call restores step 6, does updates 6 and 7 (records 8), then dies asking for batch 8.
    class Interrupted(Exception):
        pass

    asked = []

    def crashing(step):
        asked.append(step)
        if step == 8:
            raise Interrupted
        return _batch(step)

    with pytest.raises(Interrupted):
        _fit(out, 10, batches=crashing)
    assert asked == [6, 7, 8]  # it really resumed from the step-6 checkpoint
    assert [r["step"] for r in read_metrics(out / "metrics.jsonl")] == [2, 4, 6, 8]

    asked.clear()

    def recording(step):
        asked.append(step)
        return _batch(step)

    state, hist = _fit(out, 10, batches=recording)
    assert asked == [6, 7, 8, 9]
    assert int(state.step) == 10
    assert _leaves_equal(state.params, ref_state.params)  # bit-identical
    assert _leaves_equal(state.opt_state, ref_state.opt_state)

    steps = [r["step"] for r in read_metrics(out / "metrics.jsonl")]
    assert steps == [2, 4, 6, 8, 10]  # the dead call's step-8 record was replaced, not repeated
    assert [r["step"] for r in hist] == steps
    assert [r["loss"] for r in hist] == [r["loss"] for r in ref_hist]

    # A finished run returns its state without training.
    state2, _ = _fit(out, 10, batches=lambda s: pytest.fail("no batch should be drawn"))
    assert _leaves_equal(state2.params, ref_state.params)
    with pytest.raises(ValueError, match=r"^steps: 6 is behind"):
        _fit(out, 6)


def test_metrics_records(tmp_path):
    # Also covers: an iterator of batches, the EMA, TensorBoard when tensorboardX imports.
    cfg = OptimConfig(lr=1e-1, warmup_steps=2, total_steps=60, weight_decay=1e-4, ema_decay=0.5)
    evals = []

    def eval_fn(state):
        evals.append(int(state.step))
        return {"mse": _loss(state.params, _batch(-1), jax.random.key(0))[0]}

    state, hist = _fit(
        tmp_path / "m",
        7,
        optim=cfg,
        batches=iter([_batch(s) for s in range(7)]),
        log_every=3,
        eval_fn=eval_fn,
        eval_every=2,
        tensorboard=True,
    )
    assert state.ema_params is not None
    assert not _leaves_equal(state.ema_params, state.params)
    if importlib.util.find_spec("tensorboardX") is not None:
        assert any(p.name.startswith("events.") for p in (tmp_path / "m" / "tb").iterdir())
    lines = (tmp_path / "m" / "metrics.jsonl").read_text().splitlines()
    recs = [json.loads(line) for line in lines]
    assert recs == hist
    assert [r["step"] for r in recs] == [2, 3, 4, 6, 7]  # eval steps, log steps, the last step
    assert evals == [2, 4, 6, 7]
    schedule = make_schedule(cfg)
    for r in recs:
        assert {"step", "time", "loss", "lr", "grad_norm", "throughput", "mse", "max_err"} <= set(r)
        assert r["lr"] == pytest.approx(float(schedule(r["step"] - 1)), rel=1e-6)
        assert r["throughput"] > 0 and r["grad_norm"] > 0
        assert ("eval/mse" in r) == (r["step"] in evals)
    assert "compile_time" in recs[0] and "compile_time" not in recs[1]
    saved = json.loads((tmp_path / "m" / "config.json").read_text())
    assert saved["model"] == {"width": _W} and saved["fit"]["seed"] == 0
    assert saved["fit"]["optim"]["lr"] == 1e-1


def test_resume_with_other_config_raises_naming_the_field(tmp_path):
    out = tmp_path / "c"
    _fit(out, 3)
    with pytest.raises(ValueError, match=r"model\.width"):
        _fit(out, 6, config={"model": {"width": 32}, "data": {"batch": _B}})
    with pytest.raises(ValueError, match=r"fit\.optim\.lr"):
        _fit(out, 6, optim=OptimConfig(lr=1e-3, warmup_steps=2, total_steps=60, weight_decay=1e-4))
    extra = {"model": {"width": _W}, "data": {"batch": _B}, "log": {"every": 5}}
    with pytest.raises(ValueError, match=r"'log'"):
        _fit(out, 6, config=extra)
    state, _ = _fit(out, 6, config=extra, allow_config_diff={"log"})
    assert int(state.step) == 6


@pytest.mark.parametrize(
    "kw, name",
    [
        ({"steps": 0}, "steps"),
        ({"log_every": 0}, "log_every"),
        ({"ckpt_every": 1.5}, "ckpt_every"),
        ({"batches": {"x": np.zeros(2)}}, "batches"),
        ({"batches": 3}, "batches"),
        ({"optim": {"lr": 1.0}}, "optim"),
        ({"eval_fn": lambda s: {}}, "eval_every"),
        ({"config": {"fit": 1}}, "config"),
        ({"config": {"a": object()}}, "config"),
        ({"init_fn": None}, "init_fn"),
    ],
)
def test_bad_arguments_name_the_argument(tmp_path, kw, name):
    with pytest.raises(ValueError, match=rf"^{name}"):
        _fit(tmp_path / "bad", **{"steps": 2, **kw})


def test_batch_with_other_shape_raises(tmp_path):
    def batches(step):
        b = _batch(step)
        return b if step == 0 else {k: v[:-1] for k, v in b.items()}

    with pytest.raises(ValueError, match=r"^batches: the batch of step 1"):
        _fit(tmp_path / "s", 3, batches=batches)


def test_train_step_key_and_step():
    tx = make_optimizer(OptimConfig(lr=0.1, total_steps=10))
    params = {"w": jnp.ones((3, 2))}
    state = TrainState.create(params, tx, jax.random.key(7))

    def loss_fn(p, batch, key):
        return jnp.sum(p["w"] * batch), {"u": jax.random.uniform(key)}

    step = jax.jit(lambda s, b: train_step(s, b, tx, loss_fn), donate_argnums=0)
    state, m1 = step(state, jnp.ones((3, 2)))
    state, m2 = step(state, jnp.ones((3, 2)))
    assert int(state.step) == 2
    expected = [float(jax.random.uniform(jax.random.fold_in(jax.random.key(7), s))) for s in (0, 1)]
    assert [float(m1["u"]), float(m2["u"])] == expected
    assert float(m1["grad_norm"]) == pytest.approx(math.sqrt(6.0))  # grads are all ones, 3x2


def test_schedule_matches_hand_computed_values():
    cos = OptimConfig(lr=1.0, warmup_steps=4, total_steps=12, min_lr_ratio=0.1)
    f = make_schedule(cos)
    # warmup: (s + 1) / 4; cosine over s in [4, 12]: 0.1 + 0.9 * (1 + cos(pi * (s - 4) / 8)) / 2
    hand = {0: 0.25, 1: 0.5, 3: 1.0, 4: 1.0, 6: 0.1 + 0.45 * (1 + math.cos(math.pi / 4))}
    hand.update({8: 0.55, 12: 0.1, 20: 0.1})
    for s, v in hand.items():
        assert float(f(s)) == pytest.approx(v, abs=1e-6), s
    const = make_schedule(OptimConfig(lr=2.0, warmup_steps=4, total_steps=12, schedule="constant"))
    assert [float(const(s)) for s in (0, 3, 4, 11, 50)] == pytest.approx([0.5, 2.0, 2.0, 2.0, 2.0])


def test_weight_decay_skips_1d_params():
    params = _MLP().init(jax.random.key(0), jnp.zeros((1, _D)))["params"]
    mask = decay_mask(params)
    assert mask["Dense_0"] == {"kernel": True, "bias": False}
    assert mask["LayerNorm_0"] == {"scale": False, "bias": False}
    # One step with zero gradients moves only what decays: kernel * (1 - lr(0) * wd), where
    # lr(0) = lr / warmup_steps = 0.05; Adam's own update of a zero gradient is exactly 0.
    cfg = OptimConfig(lr=0.1, weight_decay=0.5, warmup_steps=2, total_steps=10)
    tx = make_optimizer(cfg)
    state = TrainState.create(params, tx, jax.random.key(0))
    new = jax.jit(lambda s, g: s.apply_gradients(g, tx))(
        state, jax.tree.map(jnp.zeros_like, params)
    )
    for (path, old), upd in zip(
        jax.tree_util.tree_flatten_with_path(params)[0], jax.tree.leaves(new.params), strict=True
    ):
        if old.ndim >= 2:
            np.testing.assert_allclose(upd, old * (1 - 0.05 * 0.5), rtol=1e-6, err_msg=str(path))
            assert not np.array_equal(upd, old)
        else:
            assert np.array_equal(upd, old), path


def test_ema_follows_the_formula():
    tx = make_optimizer(OptimConfig(lr=0.1, weight_decay=0.0, total_steps=10, schedule="constant"))
    params = {"w": jnp.zeros((2, 2))}
    state = TrainState.create(params, tx, jax.random.key(0), ema=True)
    new = state.apply_gradients({"w": jnp.ones((2, 2))}, tx, ema_decay=0.9)
    # ema = 0.9 * 0 + 0.1 * new_w
    np.testing.assert_allclose(new.ema_params["w"], 0.1 * new.params["w"], rtol=1e-6)
    assert not np.allclose(new.params["w"], 0.0)
    assert TrainState.create(params, tx, jax.random.key(0)).ema_params is None
