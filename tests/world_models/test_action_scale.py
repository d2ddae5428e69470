"""Action scaling (wmplan/world_models/action_scale.py): the checks, the scale from bounds,
and that a scaled model given a is exactly the unscaled model given a / scale (nav: the
adaLN conditioning; manip: the block-causal logits)."""

import dataclasses

import jax
import numpy as np
import pytest

from tests.world_models.test_nav import _perturb
from wmplan.world_models import manip, nav
from wmplan.world_models.action_scale import check_action_scale, from_bounds


def test_check_and_from_bounds():
    assert check_action_scale("X", None, 3) is None
    assert check_action_scale("X", [0.3, 1, 2.5], 3) == (0.3, 1.0, 2.5)
    for bad in ([1.0, 2.0], [1.0, 0.0, 1.0], [1.0, -1.0, 1.0], [1.0, float("inf"), 1.0],
                [True, 1.0, 1.0], 1.0, "abc"):  # fmt: skip
        with pytest.raises(ValueError, match=r"X\.action_scale must be None or 3 positive"):
            check_action_scale("X", bad, 3)
    assert from_bounds([-0.3, -0.15, -0.6], [0.3, 0.15, 0.6]) == (0.3, 0.15, 0.6)
    assert from_bounds([-1.0, 0.0], [0.5, 2.0]) == (1.0, 2.0)
    assert from_bounds([0.0, -1.0], [0.0, 1.0]) is None  # a channel with nothing to divide by
    assert from_bounds([-np.inf], [1.0]) is None
    with pytest.raises(ValueError, match="different lengths"):
        from_bounds([-1.0], [1.0, 1.0])


def test_configs_validate_the_scale():
    cfg = nav.preset("tiny", action_scale=[0.3, 0.15, 0.6])
    assert cfg.action_scale == (0.3, 0.15, 0.6)  # a JSON list becomes a tuple
    with pytest.raises(ValueError, match="NavConfig.action_scale"):
        nav.preset("tiny", action_scale=(1.0, 1.0))
    with pytest.raises(ValueError, match="ManipConfig.action_scale"):
        dataclasses.replace(manip.preset("tiny"), action_scale=(1.0, -2.0))


def test_nav_scaled_condition_is_the_raw_one_of_the_scaled_action():
    scale = (0.3, 0.15, 0.6)
    raw = nav.NavWorldModel(nav.preset("tiny"))
    scaled = nav.NavWorldModel(nav.preset("tiny", action_scale=scale))
    params = _perturb(jax.jit(raw.init)(jax.random.key(0)), 1)
    action = np.random.default_rng(0).uniform(-1, 1, (4, 3)).astype(np.float32) * scale
    a = jax.jit(scaled.condition)(params, action)
    b = jax.jit(raw.condition)(params, action / np.asarray(scale, np.float32))
    c = jax.jit(raw.condition)(params, action)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    pairs = zip(jax.tree.leaves(a), jax.tree.leaves(c), strict=True)
    assert not all(np.allclose(x, y) for x, y in pairs)  # the scale does change the model


def test_manip_scaled_logits_are_the_raw_ones_of_the_scaled_actions():
    cfg = dataclasses.replace(manip.preset("tiny"), depth=1)
    scale = (0.05,) * cfg.action_dim
    raw = manip.ManipWorldModel(cfg)
    scaled = manip.ManipWorldModel(dataclasses.replace(cfg, action_scale=scale))
    params = _perturb(jax.jit(raw.init)(jax.random.key(0)), 1)
    rng = np.random.default_rng(0)
    b, h = 2, cfg.horizon
    context = rng.integers(0, cfg.vocab_size, (b, cfg.context, cfg.num_tokens)).astype(np.int32)
    future = np.full((b, h, cfg.num_tokens), cfg.vocab_size, np.int32)  # all masked
    actions = (rng.uniform(-1, 1, (b, h, cfg.action_dim)) * 0.05).astype(np.float32)
    logits = jax.jit(raw.logits)
    a = jax.jit(scaled.logits)(params, context, actions, future)
    b_ = logits(params, context, actions / 0.05, future)
    np.testing.assert_allclose(a, b_, rtol=1e-4, atol=1e-4)  # fusion-order rounding
    assert not np.allclose(a, logits(params, context, actions, future), atol=1e-2)
