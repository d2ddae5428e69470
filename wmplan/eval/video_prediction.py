"""Action-conditioned video prediction, compact vs target tokens (CompACT Fig. 10), on
held-out `push` (or `manipulator`) episodes.

`compare_video_prediction(runs, data, out)` takes the same held-out windows (tau context
frames + H future frames and the H true actions between them) for every manip world-model
run, encodes the true context with the run's tokenizer, rolls the world model open loop with
the true actions (its own predictions feed back), decodes, and reports per horizon step:

* PSNR of the predicted frames, next to the tokenizer's own reconstruction PSNR (ceiling);
* on `push`, the end-effector error: the pusher's table position estimated from the pixels
  of the predicted frame (`wmplan.eval.end_effector.PusherLocator`, blue-blob centroid
  back-projected through the env's camera; its plane height fitted on the true frames of the
  same windows) against the simulator's ground truth (`obs["pose"][:2]`, the pusher), in
  metres; the pixel distance between the blob centroids of the predicted and the true frame;
  the fraction of frames whose pusher is found, and the fraction "correct" (found and
  within `correct_within`, Fig. 10's green boxes). The same numbers for the tokenizer's
  reconstruction of the true frames, and for the true frames themselves (the estimator's own
  error, the floor), separate world-model from tokenizer and estimator error.

Writes `video_prediction.json` and `video_prediction.png`: per window a ground-truth row,
then one row per run, boxes at the estimated pusher position (green: correct, red: wrong).
"""

from __future__ import annotations

import json
import os
import pathlib
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wmplan.data.format import Dataset
from wmplan.data.loader import WindowLoader
from wmplan.eval.end_effector import PusherLocator
from wmplan.eval.metrics import psnr
from wmplan.eval.plots import save_image_grid

_CAMERA_FIELDS = ("image_size", "fovy", "camera_elevation", "camera_distance")
_GREEN, _RED = np.array([40, 220, 60], np.uint8), np.array([235, 30, 30], np.uint8)


def _windows(ds: Dataset, context: int, horizon: int, count: int, seed: int):
    kw = dict(context=context, horizon=horizon, seed=seed, keys=("image", "pose"), prefetch=0)
    n = min(count, WindowLoader(ds, batch_size=1, **kw).num_windows)
    if n < 1:
        raise ValueError(
            f"data: {ds.path} has no window of {context + horizon} frames; collect longer "
            f"episodes or lower the horizon"
        )
    return next(iter(WindowLoader(ds, batch_size=n, drop_remainder=False, **kw).epoch(0)))


def push_locator(ds: Dataset) -> PusherLocator:
    """The `PusherLocator` of the camera a push dataset was collected with."""
    from wmplan.envs import registry as env_registry

    config = ds.metadata.get("config", {})
    fields = {k: config[k] for k in _CAMERA_FIELDS if k in config}
    return PusherLocator.for_env(env_registry.make("push", **fields))


def _predict(loaded, images: np.ndarray, actions: np.ndarray, tau_max: int, h: int,
             key: jax.Array, decode_steps: int | None):  # fmt: skip
    """(predicted frames u8 [B, H, S, S, 3], tokenizer reconstructions u8 [B, H, ...]) of one
    loaded run `(wm, params, tok, tok_params)` from the true context."""
    wm, params, tok, tok_params = loaded
    b, n_frames = images.shape[:2]
    tau = wm.context
    flat = jnp.asarray(images.reshape(-1, *images.shape[2:]))
    tokens = jax.jit(tok.encode)(tok_params, flat).reshape(b, n_frames, -1)  # i32 [B, L, N]
    context = tokens[:, tau_max - tau : tau_max]
    acts = jnp.asarray(actions[:, tau_max - 1 : tau_max - 1 + h])  # f32 [B, H, A]
    k_roll, k_dec = jax.random.split(key)
    pred = jax.jit(wm.rollout)(params, context, acts, k_roll)  # i32 [B, H, N]
    both = jnp.concatenate([pred, tokens[:, tau_max:]]).reshape(-1, tokens.shape[-1])
    if "compact" in tok_params:
        steps = decode_steps
        decoded = jax.jit(lambda p, t, k: tok.decode(p, t, k, steps=steps))(tok_params, both, k_dec)
    else:
        decoded = jax.jit(tok.decode)(tok_params, both, k_dec)
    decoded = np.asarray(decoded).reshape(2, b, h, *images.shape[2:])
    return decoded[0], decoded[1]


def _nanmean(x: np.ndarray, axis=None):
    """nanmean without the all-NaN warning; None (or Nones) where nothing is finite."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        m = np.nanmean(x, axis=axis)
    if axis is None:
        return None if np.isnan(m) else float(m)
    return [None if np.isnan(v) else float(v) for v in m]


def _ee_metrics(locator, frames, true_xy, true_uv, correct_within) -> dict[str, Any]:
    """End-effector metrics of frames u8 [B, H, S, S, 3] against the simulator's pusher
    positions true_xy [B, H, 2] and the true frames' blob centroids true_uv [B, H, 2]."""
    xy, found = locator.locate(frames)
    uv, _ = locator.centroid(frames)
    err = np.linalg.norm(xy - true_xy, axis=-1)  # NaN where not found
    px = np.linalg.norm(uv - true_uv, axis=-1)
    correct = found & (np.nan_to_num(err, nan=np.inf) < correct_within)
    return {
        "ee_error_m": _nanmean(err, 0),
        "ee_pixel_error": _nanmean(px, 0),
        "found": [float(v) for v in found.mean(0)],
        "correct": [float(v) for v in correct.mean(0)],
        "mean_ee_error_m": _nanmean(err),
        "mean_ee_pixel_error": _nanmean(px),
        "mean_correct": float(correct.mean()),
        "mean_found": float(found.mean()),
        "_correct": correct,
        "_uv": uv,
    }


def _boxed(frame: np.ndarray, uv: np.ndarray, ok: bool, scale: int, half: int) -> np.ndarray:
    """The frame upscaled by `scale` with a box of half-size `half` (upscaled px) at uv."""
    img = frame.repeat(scale, 0).repeat(scale, 1).copy()
    if np.any(np.isnan(uv)):
        return img
    s = img.shape[0]
    c, r = (np.asarray(uv) * scale).round().astype(int)
    c0, c1, r0, r1 = (np.clip(v, 0, s - 1) for v in (c - half, c + half, r - half, r + half))
    colour = _GREEN if ok else _RED
    w = max(1, scale // 3)  # line width
    img[r0 : r0 + w, c0 : c1 + 1] = img[max(r1 - w + 1, 0) : r1 + 1, c0 : c1 + 1] = colour
    img[r0 : r1 + 1, c0 : c0 + w] = img[r0 : r1 + 1, max(c1 - w + 1, 0) : c1 + 1] = colour
    return img


def compare_video_prediction(
    runs: dict[str, str],
    data: str,
    out: str | None = None,
    *,
    horizon: int | None = None,
    windows: int = 32,
    strip_windows: int = 3,
    correct_within: float = 0.02,
    decode_steps: int | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """Open-loop rollouts of every run from the same true contexts with the true actions.

    Args:
      runs: {name: manip world-model run}, e.g. {"target": ..., "compact16": ...}.
      data: held-out frames with `image`, `pose` and actions (a push or manipulator dataset).
      out: folder for video_prediction.json / .png (None: no files).
      horizon: H predicted frames (default: the smallest trained horizon among the runs).
      windows: windows evaluated (the first of the loader's epoch 0 for `seed`).
      strip_windows: windows drawn.
      correct_within: metres; a found pusher this close to the truth is "correct".
      decode_steps: MaskGIT steps of compact decoders (None: the tokenizer's default).
      seed: window choice and sampling keys.

    Returns:
      {"data", "task", "device", "horizon", "windows", "locator" (push: fitted height),
      "truth" (push: the estimator's error on true frames), "results": [per run {"name",
      "run", "num_tokens", "psnr", "tokenizer_psnr" (per step), and on push "ee" (predicted
      frames) and "ee_tokenizer" (reconstructions): `ee_error_m`, `ee_pixel_error`, `found`,
      `correct` per step and their means}]}.
    """
    from wmplan.train.world_model import load_world_model

    if not runs:
        raise ValueError("runs: give at least one world-model run")
    ds = Dataset(data)
    task = ds.metadata.get("task")
    loaded = {name: load_world_model(run_dir) for name, run_dir in runs.items()}
    for name, (wm, *_) in loaded.items():
        if not hasattr(wm.config, "horizon"):
            raise ValueError(f"runs: {runs[name]} is not a manip world model")
    tau_max = max(int(wm.context) for wm, *_ in loaded.values())
    h = min(int(wm.config.horizon) for wm, *_ in loaded.values()) if horizon is None else horizon
    w = _windows(ds, tau_max, h, windows, seed)
    images, poses, actions = w["image"], w["pose"], w["action"]
    b = images.shape[0]
    gt = images[:, tau_max:]  # u8 [B, H, S, S, 3]
    report: dict[str, Any] = {
        "data": str(data), "task": task, "device": jax.devices()[0].device_kind,
        "horizon": h, "windows": int(b), "correct_within": correct_within, "locator": None,
        "truth": None, "results": [],
    }  # fmt: skip
    locator = None
    if task == "push":
        locator = push_locator(ds).fit(images.reshape(-1, *images.shape[2:]),
                                       poses[..., :2].reshape(-1, 2))  # fmt: skip
        true_xy = poses[:, tau_max:, :2]
        true_uv, _ = locator.centroid(gt)
        truth = _ee_metrics(locator, gt, true_xy, true_uv, correct_within)
        report["locator"] = {"height": locator.height, "threshold": locator.threshold}
        report["truth"] = {k: v for k, v in truth.items() if not k.startswith("_")}
    key = jax.random.key(seed)
    preds = {}
    for i, (name, run_dir) in enumerate(runs.items()):
        pred, recon = _predict(
            loaded[name], images, actions, tau_max, h, jax.random.fold_in(key, i), decode_steps
        )
        result = {
            "name": name, "run": str(run_dir), "num_tokens": int(loaded[name][0].num_tokens),
            "psnr": [float(x) for x in np.asarray(psnr(pred, gt)).mean(0)],
            "tokenizer_psnr": [float(x) for x in np.asarray(psnr(recon, gt)).mean(0)],
        }  # fmt: skip
        marks = None
        if locator is not None:
            ee = _ee_metrics(locator, pred, true_xy, true_uv, correct_within)
            ee_tok = _ee_metrics(locator, recon, true_xy, true_uv, correct_within)
            marks = (ee["_uv"], ee["_correct"])
            result["ee"] = {k: v for k, v in ee.items() if not k.startswith("_")}
            result["ee_tokenizer"] = {k: v for k, v in ee_tok.items() if not k.startswith("_")}
        report["results"].append(result)
        preds[name] = (pred, marks)

    if out is not None:
        out_dir = pathlib.Path(out)
        out_dir.mkdir(parents=True, exist_ok=True)
        tmp = out_dir / "video_prediction.json.tmp"
        tmp.write_text(json.dumps(report, indent=1))
        os.replace(tmp, out_dir / "video_prediction.json")
        s = images.shape[2]
        scale = max(2, 192 // s)
        half = max(3, round(0.07 * s)) * scale // 2
        rows, labels = [], []
        for k in range(min(strip_windows, b)):
            rows.append([f.repeat(scale, 0).repeat(scale, 1) for f in images[k]])
            labels += ["ground truth"] + [f"ctx {t}" for t in range(1, tau_max)]
            labels += [f"t+{t}" for t in range(1, h + 1)]
            for name, (pred, marks) in preds.items():
                blank = np.zeros_like(rows[-1][0])
                frames = []
                for t in range(h):
                    if marks is None:
                        frames.append(pred[k, t].repeat(scale, 0).repeat(scale, 1))
                    else:
                        uv, ok = marks
                        frames.append(_boxed(pred[k, t], uv[k, t], bool(ok[k, t]), scale, half))
                rows.append([blank] * tau_max + frames)
                labels += [name] + [""] * (tau_max - 1 + h)
        save_image_grid(np.stack([np.stack(r) for r in rows]), out_dir / "video_prediction.png",
                        labels=labels)  # fmt: skip
    return report
