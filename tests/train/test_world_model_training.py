"""World-model training on tokens end to end: runs train, reload matched to the tokenizer and
resume exactly; batches are a function of the step; to_batch slices windows right.

`trained_run` (the tiny nav and manip runs) is shared with the eval tests: trained once per
session under pytest's base temp folder.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import jax
import numpy as np
import pytest

from tests.data.test_tokens import ACTION_DIM, EPISODES, FRAMES, tiny_world
from wmplan.data.loader import WindowLoader
from wmplan.data.tokens import TOKENS_KEY
from wmplan.tokenizers import registry as tok_registry
from wmplan.train.world_model import (
    WorldModelRun,
    _batches,
    load_world_model,
    to_batch,
    train_world_model,
)
from wmplan.world_models import registry as wm_registry

# The tiny presets at depth 1 (half the compile time; depth is not what is tested here).
# 8-frame episodes hold 4 windows of 5 frames (nav: tau 4 + 1; manip: tau 2 + H 3), so
# 16 windows, 4 batches of 4 per epoch: manip's 6 steps cross into epoch 1 and its pause
# at step 3 resumes mid-epoch.
RUNS = {
    "nav": WorldModelRun(
        kind="nav",
        preset="tiny",
        overrides=(("depth", 1),),
        batch_size=4,
        steps=4,
        lr=1e-3,
        warmup_steps=1,
        log_every=2,
        ckpt_every=2,
    ),
    "manip": WorldModelRun(
        kind="manip",
        preset="tiny",
        overrides=(("depth", 1), ("horizon", 3)),  # H 3 (of the preset's 4) fits the episodes
        batch_size=4,
        steps=6,
        lr=1e-3,
        warmup_steps=1,
        log_every=2,
        ckpt_every=3,
    ),
}


def trained_run(tmp_path_factory, kind: str) -> pathlib.Path:
    """The session's tiny `kind` run of RUNS[kind], trained on first use."""
    world = tiny_world(tmp_path_factory)
    out = tmp_path_factory.getbasetemp() / "tiny_world" / f"wm-{kind}"
    if not (out / "done").exists():
        train_world_model(world.tokenizer, world.data, str(out), RUNS[kind], progress=False)
        (out / "done").touch()
    return out


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tiny_world(tmp_path_factory)


@pytest.fixture(scope="module")
def nav_run(tmp_path_factory):
    return trained_run(tmp_path_factory, "nav")


@pytest.fixture(scope="module")
def manip_run(tmp_path_factory):
    return trained_run(tmp_path_factory, "manip")


@pytest.fixture(scope="module")
def manip_loaded(manip_run):
    return load_world_model(manip_run)


def _history(run_dir) -> list[dict]:
    lines = (pathlib.Path(run_dir) / "metrics.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines]


def _checkpoints(run_dir) -> list[int]:
    return sorted(int(p.name) for p in (pathlib.Path(run_dir) / "checkpoints").glob("[0-9]*"))


def test_nav_run_trains_and_reloads_matched_to_the_tokenizer(tiny, nav_run):
    history = _history(nav_run)
    assert [r["step"] for r in history] == [2, 4]
    assert all(np.isfinite(r["loss"]) and r["loss"] > 0 for r in history)
    assert _checkpoints(nav_run) == [2, 4]
    config = json.loads((nav_run / "config.json").read_text())
    # The data's actions lie in [-1, 1] (tests/data/test_tokens.py): a scale of 1 per channel.
    assert config["world_model"] == {
        "kind": "nav", "preset": "tiny", "overrides": [["depth", 1]], "action_scale": [1.0] * 3
    }  # fmt: skip
    assert config["tokenizer_run"] == tiny.tokenizer
    assert config["data"]["action_dim"] == ACTION_DIM
    assert config["data"]["windows"] == EPISODES * (FRAMES - 4)  # 4 windows of 5 per episode
    assert pathlib.Path(config["data"]["tokens"]).parent == pathlib.Path(tiny.tokenizer) / "tokens"
    assert config["run"]["lr"] == 1e-3 and config["fit"]["optim"]["total_steps"] == 4

    wm, params, tok, _ = load_world_model(nav_run)
    assert wm.config.action_scale == (1.0, 1.0, 1.0)
    assert (wm.num_tokens, wm.vocab_size) == (tok.num_tokens, tok.vocab_size) == (64, 1000)
    assert wm.config.levels == tuple(tok.fsq.levels) and wm.action_dim == ACTION_DIM
    assert wm.config.depth == 1 and wm.context == 4
    shapes = jax.eval_shape(wm.init, jax.random.key(0))
    assert jax.tree.structure(shapes) == jax.tree.structure(params)
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(params))
    init = jax.jit(wm.init)(jax.random.split(jax.random.key(0))[0])  # fit's init key, seed 0
    moved = [
        not np.array_equal(a, b)
        for a, b in zip(jax.tree.leaves(init), jax.tree.leaves(params), strict=True)
    ]
    assert np.mean(moved) > 0.9  # trained weights, not a fresh init


def test_manip_run_trains_with_overrides(manip_run, manip_loaded):
    history = _history(manip_run)
    assert [r["step"] for r in history] == [2, 4, 6]
    assert all(np.isfinite(r["loss"]) for r in history)
    assert _checkpoints(manip_run) == [3, 6]
    config = json.loads((manip_run / "config.json").read_text())
    assert config["world_model"]["overrides"] == [["depth", 1], ["horizon", 3]]
    assert config["world_model"]["action_scale"] == [1.0] * ACTION_DIM
    assert config["data"]["windows"] == EPISODES * (FRAMES - 4)  # tau 2 + H 3 = 5 frames
    wm, _, _, _ = manip_loaded
    assert wm.config.action_scale == (1.0,) * ACTION_DIM
    assert (wm.horizon, wm.context, wm.num_tokens, wm.vocab_size) == (3, 2, 64, 1000)
    # The FSQ levels come from the tokenizer, as for nav (the factorised head needs them).
    assert wm.action_dim == ACTION_DIM and wm.config.levels == (8, 5, 5, 5)


def test_pause_and_resume_equals_an_uninterrupted_run(tiny, manip_loaded, tmp_path):
    run = RUNS["manip"]
    out = str(tmp_path / "paused")
    train_world_model(tiny.tokenizer, tiny.data, out, run, progress=False, stop_at=3)
    assert [r["step"] for r in _history(out)] == [2, 3] and _checkpoints(out) == [3]
    _, resumed, history = train_world_model(tiny.tokenizer, tiny.data, out, run, progress=False)
    assert [r["step"] for r in history] == [2, 3, 4, 6]
    _, params, _, _ = manip_loaded  # the uninterrupted 6 steps
    leaves_a, leaves_b = jax.tree.leaves(params), jax.tree.leaves(resumed)
    assert all(np.array_equal(a, b) for a, b in zip(leaves_a, leaves_b, strict=True))


def test_for_tokenizer_refuses_contradicting_overrides():
    tok = tok_registry.make_tokenizer("target", "tiny")  # 64 tokens, vocab 1000, (8, 5, 5, 5)
    wm = wm_registry.for_tokenizer("nav", "tiny", tok, 3, num_tokens=64, levels=[8, 5, 5, 5])
    assert (wm.num_tokens, wm.vocab_size, wm.action_dim) == (64, 1000, 3)
    with pytest.raises(ValueError, match="num_tokens=16 disagrees.*num_tokens=64"):
        wm_registry.for_tokenizer("nav", "tiny", tok, 3, num_tokens=16)
    with pytest.raises(ValueError, match="vocab_size"):
        wm_registry.for_tokenizer("manip", "tiny", tok, 3, vocab_size=64000)
    with pytest.raises(ValueError, match="levels"):
        wm_registry.for_tokenizer("nav", "tiny", tok, 3, levels=(8, 8, 8, 5, 5, 5))
    with pytest.raises(ValueError, match="action_dim"):  # as `--set action_dim=2` passes it
        wm_registry.for_tokenizer("manip", "tiny", tok, 3, **{"action_dim": 2})
    manip = wm_registry.for_tokenizer("manip", "tiny", tok, 2, depth=1)
    assert (manip.num_tokens, manip.action_dim, manip.config.depth) == (64, 2, 1)


def test_to_batch_slices_windows():
    tok = tok_registry.make_tokenizer("target", "tiny")
    b, n, a = 2, tok.num_tokens, ACTION_DIM
    # frame t of window w holds token 10 w + t; action t is (t, w, 0)
    t = np.arange(5)
    window = {
        TOKENS_KEY: np.broadcast_to(10 * np.arange(b)[:, None, None] + t[:, None], (b, 5, n)),
        "action": np.stack(
            np.broadcast_arrays(t[None, :4], np.arange(b)[:, None], np.zeros((1, 1))), -1
        ).astype(np.float32),
    }
    assert window["action"].shape == (b, 4, a)
    nav = wm_registry.for_tokenizer("nav", "tiny", tok, a)  # tau 4, one next frame
    batch = to_batch(nav, window)
    assert {k: v.shape for k, v in batch.items()} == {
        "history": (b, 4, n),
        "action": (b, a),
        "next": (b, n),
    }
    np.testing.assert_array_equal(batch["history"][1, :, 0], [10, 11, 12, 13])
    np.testing.assert_array_equal(batch["next"][:, 0], [4, 14])
    np.testing.assert_array_equal(batch["action"][:, 0], [3, 3])  # from frame 3 to frame 4
    manip = wm_registry.for_tokenizer("manip", "tiny", tok, a, horizon=3)  # tau 2, H 3
    batch = to_batch(manip, window)
    assert {k: v.shape for k, v in batch.items()} == {
        "context": (b, 2, n),
        "actions": (b, 3, a),
        "future": (b, 3, n),
    }
    np.testing.assert_array_equal(batch["context"][1, :, 0], [10, 11])
    np.testing.assert_array_equal(batch["future"][1, :, 0], [12, 13, 14])
    np.testing.assert_array_equal(batch["actions"][0, :, 0], [1, 2, 3])  # a_1 leads to frame 2


def test_batches_are_a_function_of_the_step(nav_run):
    tokens = json.loads((nav_run / "config.json").read_text())["data"]["tokens"]
    tok = tok_registry.make_tokenizer("target", "tiny")
    wm = wm_registry.for_tokenizer("nav", "tiny", tok, ACTION_DIM)
    loader = WindowLoader(tokens, context=4, horizon=1, batch_size=4, seed=0, keys=(TOKENS_KEY,))
    assert loader.batches_per_epoch == 4
    sequential = _batches(loader, wm)
    seen = [sequential(s) for s in range(6)]
    for s in (5, 2, 4, 0):  # random access, as on resume: each step gets the same batch
        fresh = _batches(loader, wm)(s)
        for k in seen[s]:
            np.testing.assert_array_equal(fresh[k], seen[s][k], err_msg=f"step {s} {k}")
    epoch1 = list(loader.epoch(1))
    np.testing.assert_array_equal(seen[5]["next"], epoch1[1][TOKENS_KEY][:, -1])
    assert not np.array_equal(seen[0]["next"], seen[4]["next"])  # epochs are reshuffled


def test_run_validation():
    with pytest.raises(ValueError, match="kind"):
        WorldModelRun(kind="car").validate()
    with pytest.raises(ValueError, match="steps"):
        WorldModelRun(kind="nav", steps=0).validate()
    with pytest.raises(ValueError, match="lr"):
        WorldModelRun(kind="nav", lr=0.0).validate()


def test_agent_from_run_picks_the_planner_for_the_run(tiny, nav_run, manip_run, tmp_path):
    import shutil

    from wmplan.data.format import Dataset
    from wmplan.planning.agent import Agent, AgentConfig

    assert Agent.from_run(str(nav_run)).config == AgentConfig()  # nav: the paper's planner
    agent = Agent.from_run(str(manip_run))
    high = tuple(float(v) for v in Dataset(tiny.data).metadata["action_high"])
    cfg = agent.config
    assert cfg.parametrization == "free" and cfg.max_step == high
    assert cfg.horizon == agent.world_model.horizon == 3  # min(8, the trained horizon)
    # Without the dataset the bounds are unknown: a clear error asking for a config.
    moved = tmp_path / "wm"
    shutil.copytree(manip_run, moved)
    run = json.loads((moved / "config.json").read_text())
    run["data"]["path"] = str(tmp_path / "gone")
    (moved / "config.json").write_text(json.dumps(run))
    with pytest.raises(ValueError, match="config: .* pass an AgentConfig"):
        Agent.from_run(str(moved))
    assert Agent.from_run(str(moved), AgentConfig(max_step=(0.1,) * ACTION_DIM)) is not None


def test_action_scale_comes_from_the_data_unless_the_run_sets_it(tiny):
    """The scale is the data's largest |action| per channel; an override (None: raw actions)
    wins; a run saved before the scale existed (no key) rebuilds with raw actions."""
    from wmplan.train.world_model import _model_overrides, data_action_scale

    meta = {"action_low": [-0.3, -0.15, -0.6], "action_high": [0.3, 0.1, 0.5]}
    assert data_action_scale(RUNS["nav"], meta) == [0.3, 0.15, 0.6]
    raw = dataclasses.replace(RUNS["nav"], overrides=(("action_scale", None),))
    assert data_action_scale(raw, meta) is None
    zero = {"action_low": [0.0] * 3, "action_high": [0.0] * 3}
    assert data_action_scale(RUNS["nav"], zero) is None
    old = {"kind": "nav", "preset": "tiny", "overrides": [["depth", 1]]}
    assert _model_overrides(old) == {"depth": 1}
    scaled = {**old, "action_scale": [2.0] * 3}
    assert _model_overrides(scaled) == {"depth": 1, "action_scale": [2.0] * 3}
