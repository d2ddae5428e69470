"""CheckpointManager: eval_shape restore, config checks, retention, atomicity, errors."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmplan.train import CheckpointManager, OptimConfig, TrainState, config_diff, make_optimizer

_CFG = {"model": {"width": 8, "depth": 2}, "optim": {"lr": 1e-3, "total_steps": 100}, "log": 10}


def _make(key):
    k1, k2, k3 = jax.random.split(key, 3)
    params = {
        "dense": {"kernel": jax.random.normal(k1, (3, 4)), "bias": jnp.zeros((4,))},
        "embed": jax.random.normal(k2, (5, 2)).astype(jnp.bfloat16),
        "count": jnp.arange(3, dtype=jnp.int32),
    }
    tx = make_optimizer(OptimConfig(lr=1e-3, total_steps=10))
    float_params = {"dense": params["dense"]}  # the optimizer sees the float32 leaves only
    state = TrainState.create(float_params, tx, k3, ema=True)
    return state.replace(params={**params}, ema_params=float_params)


def _state():
    state = jax.jit(_make)(jax.random.key(0))
    return state.replace(step=jnp.asarray(7, jnp.int32))  # a step that a fresh state lacks


def _assert_same(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(la, lb, strict=True):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        assert np.array_equal(np.asarray(x), np.asarray(y))


def test_restore_into_eval_shape_tree(tmp_path):
    state = _state()
    mngr = CheckpointManager(tmp_path / "ck")
    mngr.save(7, state, config=_CFG, extra={"data_pos": 123})
    abstract = jax.eval_shape(_make, jax.random.key(1))
    assert isinstance(abstract.step, jax.ShapeDtypeStruct)
    restored = CheckpointManager(tmp_path / "ck").restore(abstract, config=_CFG)
    assert isinstance(restored, TrainState)
    assert restored.params["embed"].dtype == jnp.bfloat16
    assert restored.rng.dtype == state.rng.dtype  # a typed key again
    _assert_same(restored, state)
    assert mngr.extra(7) == {"data_pos": 123}
    assert mngr.config() == _CFG
    assert json.loads((tmp_path / "ck" / "config.json").read_text()) == _CFG


def test_config_mismatch_names_the_field(tmp_path):
    state = _state()
    mngr = CheckpointManager(tmp_path / "ck")
    mngr.save(1, state, config=_CFG)
    abstract = jax.eval_shape(_make, jax.random.key(1))
    wider = {**_CFG, "model": {"width": 16, "depth": 2}}
    with pytest.raises(ValueError, match=r"field 'model\.width'.*saved 8, current 16"):
        mngr.restore(abstract, config=wider)
    longer = {**_CFG, "optim": {"lr": 1e-3, "total_steps": 200}, "log": 50}
    with pytest.raises(ValueError, match=r"field 'log'"):
        mngr.restore(abstract, config=longer, allow_diff={"optim.total_steps"})
    # Allowed fields (a path allows what is under it) restore.
    _assert_same(mngr.restore(abstract, config=longer, allow_diff={"optim", "log"}), state)
    missing = {k: v for k, v in _CFG.items() if k != "log"}
    with pytest.raises(ValueError, match=r"field 'log'.*current <missing>"):
        mngr.restore(abstract, config=missing)


def test_config_diff():
    assert config_diff({"a": 1, "b": {"c": [1, 2]}}, {"a": 1.0, "b": {"c": [1, 2]}}) == []
    assert config_diff({"a": 1, "b": {"c": 2}}, {"a": 2, "b": {"c": 2, "d": 0}}) == ["a", "b.d"]
    assert config_diff({"a": True}, {"a": 1}) == ["a"]


def test_shape_or_dtype_mismatch_names_the_leaf(tmp_path):
    mngr = CheckpointManager(tmp_path / "ck")
    mngr.save(1, _state(), config=_CFG)
    abstract = jax.eval_shape(_make, jax.random.key(1))
    bigger = abstract.replace(
        params={**abstract.params, "count": jax.ShapeDtypeStruct((4,), jnp.int32)}
    )
    with pytest.raises(ValueError, match=r"leaf 'params\.count' is int32\[4\].*int32\[3\]"):
        mngr.restore(bigger)
    recast = abstract.replace(
        params={**abstract.params, "embed": jax.ShapeDtypeStruct((5, 2), jnp.float32)}
    )
    with pytest.raises(ValueError, match=r"leaf 'params\.embed' is float32"):
        mngr.restore(recast)


def test_retention_steps_and_atomic_layout(tmp_path):
    mngr = CheckpointManager(tmp_path / "ck", max_to_keep=2)
    assert mngr.latest_step() is None
    state = _state()
    for step in (1, 2, 3):
        mngr.save(step, state, config=_CFG)
    assert mngr.all_steps() == [2, 3] and mngr.latest_step() == 3
    with pytest.raises(ValueError, match=r"^step: a checkpoint for step 3 exists"):
        mngr.save(3, state, config=_CFG)
    # No temporary directory or file survives a completed save.
    names = sorted(p.name for p in (tmp_path / "ck").iterdir())
    assert names == ["2", "3", "config.json"]
    # A save that died before orbax's final rename leaves `<step>.orbax-checkpoint-tmp`: it is
    # never reported as a checkpoint.
    (tmp_path / "ck" / "4.orbax-checkpoint-tmp").mkdir()
    (tmp_path / "ck" / "4.orbax-checkpoint-tmp" / "junk").write_text("partial")
    assert CheckpointManager(tmp_path / "ck", max_to_keep=2).latest_step() == 3
    with pytest.raises(FileNotFoundError, match=r"step 1 .*have \[2, 3\]"):
        mngr.restore(jax.eval_shape(_make, jax.random.key(1)), step=1)


def test_missing_directory_and_empty_directory(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"^directory: .*nope does not exist"):
        CheckpointManager(tmp_path / "nope", create=False)
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match=r"^directory: .* not a directory"):
        CheckpointManager(tmp_path / "file")
    empty = CheckpointManager(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match=r"no checkpoint in .*empty"):
        empty.restore(jax.eval_shape(_make, jax.random.key(1)))
    with pytest.raises(ValueError, match=r"^config: must be JSON"):
        empty.save(1, _state(), config={"f": lambda: 0})
    assert empty.all_steps() == []
