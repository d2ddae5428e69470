"""World-model evaluation on held-out data (CompACT Sec. G): token accuracy, code distance,
and multi-step rollout quality after decoding.

`evaluate_world_models(runs, data, out)` loads trained world-model runs and, on the same
held-out windows for every run (τ context frames + H future frames with their actions):

* one step, teacher forced: predict frame t+1 from the true history; next-frame token accuracy
  and the FSQ-code distance (CompACT Eq. 3, L1) to the true tokens;
* rollout: predict H frames from the true context and the true actions (the model's own
  predictions feed back), decode each predicted frame with the tokenizer and compute PSNR
  against the true frame per horizon step, next to the tokenizer's own reconstruction PSNR of
  the true frames (the ceiling a perfect world model would reach);
* action use: the same rollout (same key) with each window's actions taken from the next
  window; the fraction of predicted tokens that stay the same (1.0: the model ignores its
  actions, and a planner has nothing to rank candidates by) and the token accuracy then
  (it should drop below the rollout's with the true actions);
* the reference to beat: "copy the last context frame" for every future frame (its token
  accuracy, code distance and decoded PSNR per horizon step; consecutive frames are alike,
  so a world model that has not learned the dynamics scores below it);
* writes `world_model_eval.json` and `rollouts.png` (per run: true frames | tokenizer
  reconstruction | predicted rollout, for a few windows).
"""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wmplan.data.format import Dataset
from wmplan.data.loader import WindowLoader
from wmplan.data.tokens import TOKENS_KEY, encode_dataset
from wmplan.eval.metrics import psnr
from wmplan.eval.plots import save_image_grid
from wmplan.train.world_model import load_world_model


def _windows(data: Dataset, tokens: Dataset, context: int, horizon: int, count: int, seed: int):
    """The first `count` windows of epoch 0 from both datasets (identical episode layout)."""
    kw = dict(context=context, horizon=horizon, seed=seed, drop_remainder=False, prefetch=0)
    n = min(count, WindowLoader(tokens, batch_size=1, keys=(TOKENS_KEY,), **kw).num_windows)
    tok_batch = next(iter(WindowLoader(tokens, batch_size=n, keys=(TOKENS_KEY,), **kw).epoch(0)))
    img_batch = next(iter(WindowLoader(data, batch_size=n, keys=("image",), **kw).epoch(0)))
    if not (
        np.array_equal(tok_batch["episode_id"], img_batch["episode_id"])
        and np.array_equal(tok_batch["start"], img_batch["start"])
    ):
        raise ValueError(f"the token cache {tokens.path} does not match {data.path}")
    return tok_batch, img_batch


def _decode(tok, params, tokens: jax.Array, key: jax.Array, steps: int | None) -> np.ndarray:
    """tokens i32 [B, N] -> u8 [B, H, W, 3] (compact: MaskGIT decoding with `steps`)."""
    if "compact" in params:
        return np.asarray(
            jax.jit(lambda p, t, k: tok.decode(p, t, k, steps=steps))(params, tokens, key)
        )
    return np.asarray(jax.jit(tok.decode)(params, tokens, key))


def evaluate_run(
    run_dir: str,
    data: Dataset,
    *,
    horizon: int = 8,
    num_windows: int = 64,
    seed: int = 0,
    decode_steps: int | None = None,
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Metrics of one world-model run; returns (metrics, pictures {true, recon, pred})."""
    wm, params, tok, tok_params = load_world_model(run_dir)
    config = json.loads((pathlib.Path(run_dir) / "config.json").read_text())
    tokens = encode_dataset(data, config["tokenizer_run"], tokenizer=(tok, tok_params))
    tau = wm.context
    if hasattr(wm.config, "horizon"):
        horizon = min(horizon, wm.config.horizon)  # manip: within its trained horizon
    tb, ib = _windows(data, tokens, tau, horizon, num_windows, seed)
    z = jnp.asarray(tb[TOKENS_KEY])  # i32 [B, τ + H, N]
    actions = jnp.asarray(tb["action"])  # f32 [B, τ + H - 1, A]
    images = ib["image"]  # u8 [B, τ + H, h, w, 3]
    b, n = z.shape[0], z.shape[-1]
    k_step, k_roll, k_dec = jax.random.split(jax.random.key(seed), 3)

    step = jax.jit(wm.step)
    next_pred = step(params, z[:, :tau], actions[:, tau - 1], k_step)  # i32 [B, N]
    truth = z[:, tau]
    one_step_acc = float(jnp.mean(next_pred == truth))
    one_step_dist = float(jnp.mean(tok.fsq.distance(next_pred, truth)))

    rollout = jax.jit(wm.rollout)
    pred = rollout(params, z[:, :tau], actions[:, tau - 1 :], k_roll)  # i32 [B, H, N]
    future = z[:, tau:]
    acc_h = jnp.mean(pred == future, axis=(0, 2))  # f32 [H]
    dist_h = jnp.mean(tok.fsq.distance(pred, future), axis=0)  # f32 [H]

    # does the model use the actions? The same rollout (same key) with every window's actions
    # taken from the next window: a model that ignores them predicts the same tokens.
    other = jnp.roll(actions[:, tau - 1 :], 1, axis=0)  # f32 [B, H, A]
    pred_other = rollout(params, z[:, :tau], other, k_roll)  # i32 [B, H, N]
    same_h = jnp.mean(pred_other == pred, axis=(0, 2))  # f32 [H]
    other_acc_h = jnp.mean(pred_other == future, axis=(0, 2))  # f32 [H]

    # the reference a world model has to beat: every future frame = the last context frame
    last = z[:, tau - 1]  # i32 [B, N]
    copy_acc_h = jnp.mean(last[:, None] == future, axis=(0, 2))  # f32 [H]
    copy_dist_h = jnp.mean(
        tok.fsq.distance(jnp.broadcast_to(last[:, None], future.shape), future), 0
    )

    flat_pred = pred.reshape(b * horizon, n)
    flat_true = future.reshape(b * horizon, n)
    # one decode call (one compile) for predicted, true and last-context tokens: [(2 H + 1) B, N]
    decoded = _decode(
        tok, tok_params, jnp.concatenate([flat_pred, flat_true, last]), k_dec, decode_steps
    )
    dec_pred, dec_true = decoded[: b * horizon], decoded[b * horizon : 2 * b * horizon]
    dec_last = decoded[2 * b * horizon :]  # u8 [B, h, w, 3]
    gt = images[:, tau:].reshape(b * horizon, *images.shape[2:])
    psnr_pred = np.asarray(psnr(dec_pred, gt)).reshape(b, horizon).mean(0)
    psnr_recon = np.asarray(psnr(dec_true, gt)).reshape(b, horizon).mean(0)
    copies = np.repeat(dec_last[:, None], horizon, axis=1).reshape(dec_pred.shape)
    psnr_copy = np.asarray(psnr(copies, gt)).reshape(b, horizon).mean(0)
    metrics = {
        "run": str(run_dir),
        "kind": config["world_model"]["kind"],
        "tokenizer": config["tokenizer_run"],
        "num_tokens": int(wm.num_tokens),
        "vocab_size": int(wm.vocab_size),
        "windows": int(b),
        "horizon": int(horizon),
        "one_step_token_accuracy": one_step_acc,
        "one_step_code_distance": one_step_dist,
        "rollout_token_accuracy": [float(x) for x in acc_h],
        "rollout_code_distance": [float(x) for x in dist_h],
        "rollout_psnr": [float(x) for x in psnr_pred],
        "tokenizer_psnr": [float(x) for x in psnr_recon],
        "shuffled_action_same_tokens": [float(x) for x in same_h],
        "shuffled_action_token_accuracy": [float(x) for x in other_acc_h],
        "copy_last_token_accuracy": [float(x) for x in copy_acc_h],
        "copy_last_code_distance": [float(x) for x in copy_dist_h],
        "copy_last_psnr": [float(x) for x in psnr_copy],
    }
    shape = (b, horizon, *images.shape[2:])
    pictures = {
        "true": images,
        "recon": dec_true.reshape(shape),
        "pred": dec_pred.reshape(shape),
    }
    return metrics, pictures


def evaluate_world_models(
    runs: list[str],
    data: str,
    out: str,
    *,
    horizon: int = 8,
    num_windows: int = 64,
    strip_windows: int = 2,
    seed: int = 0,
    decode_steps: int | None = None,
) -> dict[str, Any]:
    """Evaluates every run on the same held-out windows of `data`; writes
    `out/world_model_eval.json` and `out/rollouts.png`. Returns the JSON content."""
    if not runs:
        raise ValueError("runs: give at least one world-model run directory")
    ds = Dataset(data)
    results, rows, labels = [], [], []
    for run in runs:
        m, pics = evaluate_run(
            run, ds, horizon=horizon, num_windows=num_windows, seed=seed, decode_steps=decode_steps
        )
        results.append(m)
        h = m["horizon"]
        tau = pics["true"].shape[1] - h
        for w in range(min(strip_windows, pics["true"].shape[0])):
            ctx = pics["true"][w, :tau]
            blank = np.zeros_like(ctx)
            rows.append(pics["true"][w])
            rows.append(np.concatenate([blank, pics["recon"][w]]))
            rows.append(np.concatenate([blank, pics["pred"][w]]))
            name = f"{m['kind']} {m['num_tokens']} tok"
            labels += [f"{name} true", "tokenizer", "world model"]
    width = max(r.shape[0] for r in rows)
    rows = [
        np.concatenate([r, np.zeros((width - r.shape[0], *r.shape[1:]), r.dtype)]) for r in rows
    ]
    out_dir = pathlib.Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    report = {
        "data": str(data),
        "device": jax.devices()[0].device_kind,
        "results": results,
    }
    tmp = out_dir / "world_model_eval.json.tmp"
    tmp.write_text(json.dumps(report, indent=1))
    os.replace(tmp, out_dir / "world_model_eval.json")
    grid_labels = [lab if c == 0 else "" for lab in labels for c in range(width)]
    save_image_grid(np.stack(rows), out_dir / "rollouts.png", scale=2, labels=grid_labels)
    return report
