"""World-model evaluation on held-out windows: the JSON report, its ranges and the tokenizer
ceiling recomputed by hand, the rollout strip, and refused inputs."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
from PIL import Image

from tests.data.test_tokens import FRAMES, HELDOUT_EPISODES, SIZE, tiny_world
from tests.train.test_world_model_training import trained_run
from wmplan.data import format as fmt
from wmplan.data.tokens import TOKENS_KEY, encode_dataset
from wmplan.eval.metrics import psnr
from wmplan.eval.plots import save_image_grid
from wmplan.eval.world_model import evaluate_run, evaluate_world_models
from wmplan.train.tokenizer import load_tokenizer

_HORIZON = 4  # nav (tau 4) rolls out 4 frames; manip (tau 2, trained H 3) is clamped to 3


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    world = tiny_world(tmp_path_factory)
    runs = [str(trained_run(tmp_path_factory, k)) for k in ("nav", "manip")]
    out = tmp_path_factory.mktemp("wm_eval")
    report = evaluate_world_models(runs, world.heldout, str(out), horizon=_HORIZON)
    return world, runs, out, report


def _heldout(world) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every held-out frame's tokens i32 [E, T, N], image and tokenizer reconstruction u8
    [E, T, S, S, 3]."""
    tok, params = load_tokenizer(world.tokenizer)
    tokens = encode_dataset(world.heldout, world.tokenizer, progress=False, tokenizer=(tok, params))
    z = np.stack([ep["obs"][TOKENS_KEY] for ep in tokens.iter_episodes()])  # [E, T, N]
    images = np.stack([ep["obs"]["image"] for ep in fmt.Dataset(world.heldout).iter_episodes()])
    e, t = z.shape[:2]
    recon = jax.jit(tok.decode)(params, z.reshape(e * t, -1), jax.random.key(0))
    return z, images, np.asarray(recon).reshape(images.shape)


def _psnr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """PSNR over the last three axes of two u8 image arrays [..., S, S, 3]."""
    lead = a.shape[:-3]
    flat = lambda x: x.reshape(-1, *x.shape[-3:])
    return np.asarray(psnr(flat(a), flat(b))).reshape(lead)


def test_report_contents_and_ranges(evaluated):
    world, runs, out, report = evaluated
    assert json.loads((out / "world_model_eval.json").read_text()) == report
    assert report["device"] == jax.devices()[0].device_kind and report["data"] == world.heldout
    assert [(m["kind"], m["run"]) for m in report["results"]] == [
        ("nav", runs[0]),
        ("manip", runs[1]),
    ]
    nav, manip = report["results"]
    # every window of the held-out episodes (fewer than the default 64): nav spans 4 + 4 frames,
    # one start per 8-frame episode; manip 2 + 3 frames, 4 starts per episode
    assert (nav["horizon"], nav["windows"]) == (_HORIZON, HELDOUT_EPISODES * 1)
    assert (manip["horizon"], manip["windows"]) == (3, HELDOUT_EPISODES * 4)
    z, images, recon = _heldout(world)
    recon_psnr = _psnr(recon, images)  # [E, T]
    for m, tau in ((nav, 4), (manip, 2)):
        h = m["horizon"]
        assert (m["num_tokens"], m["vocab_size"], m["tokenizer"]) == (64, 1000, world.tokenizer)
        for key in ("rollout_token_accuracy", "rollout_code_distance", "rollout_psnr"):
            assert len(m[key]) == h, key
        accs = [m["one_step_token_accuracy"], *m["rollout_token_accuracy"]]
        assert all(0.0 <= a <= 1.0 for a in accs)
        dists = [m["one_step_code_distance"], *m["rollout_code_distance"]]
        assert all(np.isfinite(d) and d >= 0.0 for d in dists)
        assert all(np.isfinite(p) and 0.0 < p < 100.0 for p in m["rollout_psnr"])
        # The ceiling by hand: frame tau + i of every window start s, averaged over windows.
        starts = range(FRAMES - (tau + h) + 1)
        want = [np.mean([recon_psnr[:, s + tau + i] for s in starts]) for i in range(h)]
        np.testing.assert_allclose(m["tokenizer_psnr"], want, rtol=1e-4)
        # The copy-the-last-frame reference by hand: frame s + tau - 1 for every future frame.
        last = tau - 1
        acc = [np.mean([z[:, s + last] == z[:, s + tau + i] for s in starts]) for i in range(h)]
        np.testing.assert_allclose(m["copy_last_token_accuracy"], acc, rtol=1e-6)
        copy = [
            np.mean([_psnr(recon[:, s + last], images[:, s + tau + i]) for s in starts])
            for i in range(h)
        ]
        np.testing.assert_allclose(m["copy_last_psnr"], copy, rtol=1e-4)
        assert all(np.isfinite(d) and d >= 0 for d in m["copy_last_code_distance"])
        for key in ("shuffled_action_same_tokens", "shuffled_action_token_accuracy"):
            assert len(m[key]) == h and all(0.0 <= a <= 1.0 for a in m[key]), key


def test_one_window_has_no_other_actions_to_take(tmp_path_factory):
    # with one window the "next window's" actions are its own: the same tokens come back
    world = tiny_world(tmp_path_factory)
    run = str(trained_run(tmp_path_factory, "nav"))
    m, _ = evaluate_run(run, fmt.Dataset(world.heldout), horizon=_HORIZON, num_windows=1)
    assert m["windows"] == 1
    assert m["shuffled_action_same_tokens"] == [1.0] * _HORIZON
    assert m["shuffled_action_token_accuracy"] == m["rollout_token_accuracy"]


def test_rollout_strip(evaluated, tmp_path):
    _, _, out, _ = evaluated
    # per run 2 windows x (true | tokenizer | world model); nav's 8-frame rows set the width
    rows, cols = 2 * 2 * 3, 4 + _HORIZON
    expected = save_image_grid(
        np.zeros((rows, cols, SIZE, SIZE, 3), np.uint8),
        tmp_path / "expected.png",
        scale=2,
        labels=["x"] * (rows * cols),
    )
    with Image.open(out / "rollouts.png") as got, Image.open(expected) as want:
        assert got.size == want.size
        assert np.asarray(got).std() > 0


def test_refused_inputs(tmp_path_factory, tmp_path):
    world = tiny_world(tmp_path_factory)
    with pytest.raises(ValueError, match="at least one"):
        evaluate_world_models([], world.heldout, str(tmp_path))
    with pytest.raises(ValueError, match="not a world-model run"):
        evaluate_world_models([world.tokenizer], world.heldout, str(tmp_path))
    with pytest.raises(FileNotFoundError, match="config.json"):
        evaluate_world_models([str(tmp_path / "missing")], world.heldout, str(tmp_path))
