"""Training and evaluating the inverse dynamics model on pre-encoded tokens (CompACT Sec. F).

`train_idm(tokenizer_run, data, out, run)`:

1. encodes every frame of `data` with the trained tokenizer once (`wmplan.data.tokens`,
   cached on disk beside the tokenizer run);
2. builds the IDM matched to the tokenizer (token count, vocabulary) and to the dataset's
   actions (size, and the `action_low` / `action_high` bounds that normalise them to [-1, 1]);
3. trains it with `wmplan.train.loop.fit` (AdamW lr 1e-4, betas (0.9, 0.999), orbax
   checkpoints, exact resume) on frame pairs served by the `WindowLoader` (context 1,
   horizon 1): tokens i32 [B, 2, N] and the action f32 [B, A] between them.

Batches are a pure function of (seed, step), as in `wmplan.train.world_model`, so a resumed
run sees exactly the batches an uninterrupted one would; sharding (`mesh=`, `fsdp=`) and
several processes work as there.

`evaluate_idm(run_dir, data)` predicts the action of every frame pair of a held-out dataset
and reports the paper's metrics: the mean L1 error and R^2 = 1 - SS_res / SS_tot per action
dimension, averaged over dimensions (for the push env the action is the end-effector
displacement (dx, dy), so these are the paper's end-effector metrics).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wmplan.data.format import Dataset
from wmplan.data.loader import WindowLoader
from wmplan.data.tokens import TOKENS_KEY, encode_dataset
from wmplan.policies.idm import PRESETS, InverseDynamics, preset
from wmplan.train.loop import fit
from wmplan.train.runs import StepBatches, check_positive_ints, optim_config, restore_params
from wmplan.train.sharding import is_primary, process_slice
from wmplan.train.tokenizer import load_tokenizer
from wmplan.train.world_model import encode_tokens


@dataclasses.dataclass(frozen=True)
class IDMRun:
    """What `train_idm` needs besides the data (saved into the run's config.json).

    Defaults follow CompACT Sec. F: AdamW lr 1e-4, betas (0.9, 0.999), batch 128 (the paper
    trains 100K steps).
    """

    preset: str = "small"
    overrides: tuple = ()  # ((IDMConfig field, value), ...) applied to the preset
    normalize_actions: bool = True  # use the dataset's action bounds (IDMConfig.action_low)
    batch_size: int = 128
    steps: int = 10_000
    lr: float = 1e-4
    warmup_steps: int = 500
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    frame_skip: int = 1
    seed: int = 0
    log_every: int = 100
    ckpt_every: int = 1000

    def validate(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {list(PRESETS)}, got {self.preset!r}")
        check_positive_ints(self, ("batch_size", "steps", "log_every", "ckpt_every", "frame_skip"))
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")


def to_batch(window: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A pair window (tokens i32 [B, 2, N], action f32 [B, 1, A]) -> the IDM's batch."""
    return {"tokens": window[TOKENS_KEY], "action": window["action"][:, 0]}


def _idm_config(spec: dict[str, Any]):
    """The IDMConfig of a run's "idm" config entry."""
    overrides = dict(spec["overrides"])
    for name in ("action_low", "action_high", "levels"):  # runs before 12-23 have no levels
        if spec.get(name) is not None:
            overrides[name] = tuple(spec[name])
    return preset(
        spec["preset"],
        num_tokens=spec["num_tokens"],
        vocab_size=spec["vocab_size"],
        action_dim=spec["action_dim"],
        **overrides,
    )


def load_idm(run_dir: str | pathlib.Path) -> tuple[InverseDynamics, dict[str, Any]]:
    """Rebuilds a trained IDM: `(idm, params)` (EMA parameters when the run kept them).

    Raises:
      FileNotFoundError: no config.json / checkpoint in `run_dir`.
      ValueError: `run_dir` is not an IDM run.
    """
    run_dir = pathlib.Path(run_dir)
    if not (run_dir / "config.json").is_file():
        raise FileNotFoundError(f"run_dir: no config.json in {run_dir} (not an IDM run)")
    config = json.loads((run_dir / "config.json").read_text())
    if "idm" not in config:
        raise ValueError(f"run_dir: {run_dir} is not an IDM run (no 'idm' config)")
    idm = InverseDynamics(_idm_config(config["idm"]))
    return idm, restore_params(run_dir, idm.init)


def train_idm(
    tokenizer_run: str,
    data: str,
    out: str,
    run: IDMRun,
    *,
    tokens_dir: str | None = None,
    progress: bool = True,
    stop_at: int | None = None,
    mesh: jax.sharding.Mesh | None = None,
    fsdp: bool = False,
):
    """Trains an IDM on the frame pairs of `data`'s tokens; resumes from `out` if present.

    Args:
      tokenizer_run: a trained tokenizer run directory.
      data: a frame dataset (images + actions).
      out: the run directory.
      run: the hyperparameters.
      tokens_dir: where the token cache lives (default: inside the tokenizer run).
      progress: show tqdm bars.
      stop_at: pause after that many steps (a checkpoint is written); a later call without it
        continues exactly.
      mesh, fsdp: train data parallel (FSDP) over the mesh's devices (`fit`); `batch_size`
        is then the global batch. Not part of the saved config.

    Returns:
      `(idm, params, history)`.
    """
    run.validate()
    progress = progress and is_primary()
    tok, tok_params = load_tokenizer(tokenizer_run)
    source = Dataset(data)
    low = [float(v) for v in source.metadata["action_low"]]
    high = [float(v) for v in source.metadata["action_high"]]
    bounded = run.normalize_actions and all(lo < hi for lo, hi in zip(low, high, strict=True))
    spec = {
        "preset": run.preset,
        "overrides": [list(kv) for kv in run.overrides],
        "num_tokens": int(tok.num_tokens),
        "vocab_size": int(tok.vocab_size),
        "action_dim": len(low),
        "action_low": low if bounded else None,
        "action_high": high if bounded else None,
        "levels": [int(v) for v in tok.fsq.levels],
    }
    idm = InverseDynamics(_idm_config(spec))
    tokens = encode_tokens(source, tokenizer_run, tokens_dir, (tok, tok_params), progress)
    loader = WindowLoader(
        tokens,
        context=1,
        horizon=1,
        batch_size=run.batch_size,
        seed=run.seed,
        keys=(TOKENS_KEY,),
        frame_skip=run.frame_skip,
    )
    config = {
        "idm": spec,
        "tokenizer_run": str(tokenizer_run),
        "data": {"path": str(data), "tokens": str(tokens.path), "pairs": loader.num_windows},
        "run": {
            k: v
            for k, v in dataclasses.asdict(run).items()
            if k not in ("preset", "overrides", "normalize_actions")
        },
    }
    state, history = fit(
        init_fn=idm.init,
        loss_fn=idm.loss,
        batches=StepBatches(loader, lambda window: process_slice(to_batch(window))),
        optim=optim_config(run),
        steps=run.steps if stop_at is None else min(stop_at, run.steps),
        out=out,
        config=config,
        seed=run.seed,
        log_every=run.log_every,
        ckpt_every=run.ckpt_every,
        progress=progress,
        # idm.levels: the tokenizer's, fixed by tokenizer_run; runs before 12-23 lack it
        allow_config_diff=("run.log_every", "idm.levels"),
        mesh=mesh,
        fsdp=fsdp,
    )
    params = state.ema_params if state.ema_params is not None else state.params
    return idm, params, history


def action_metrics(pred: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """{"l1": mean |pred - true|, "r2": mean over dims of 1 - SS_res / SS_tot}; pred, true f32
    [M, A]. Dimensions with no variance in `true` (SS_tot = 0) are left out of the R^2 mean
    (NaN if all are)."""
    pred, true = np.asarray(pred, np.float64), np.asarray(true, np.float64)
    if pred.shape != true.shape or pred.ndim != 2:
        raise ValueError(f"pred and true must both be [M, A]; got {pred.shape} and {true.shape}")
    ss_res = np.sum((pred - true) ** 2, axis=0)
    ss_tot = np.sum((true - true.mean(0)) ** 2, axis=0)
    ok = ss_tot > 0
    r2 = float(np.mean(1.0 - ss_res[ok] / ss_tot[ok])) if ok.any() else float("nan")
    return {"l1": float(np.mean(np.abs(pred - true))), "r2": r2}


def evaluate_idm(
    run_dir: str | pathlib.Path,
    data: str | pathlib.Path,
    *,
    steps: int | None = None,
    batch_size: int = 256,
    seed: int = 0,
    tokens_dir: str | None = None,
    progress: bool = False,
) -> dict[str, float]:
    """L1 error and R^2 of the IDM's predicted actions on every frame pair of `data`.

    Args:
      run_dir: an IDM run (`train_idm`'s `out`).
      data: a held-out frame dataset, same action space as the training data.
      steps: sampling steps (None: the config's `num_sample_steps`).
      batch_size: pairs per predict call (the last batch is padded: one compile).
      seed: seeds the sampler (batch i uses `fold_in(key(seed), i)`).
      tokens_dir: where its token cache lives (default: inside the tokenizer run).
      progress: show the encoding bar.

    Returns:
      {"l1", "r2", "pairs"} (see `action_metrics`; "pairs" is the number evaluated).
    """
    run_dir = pathlib.Path(run_dir)
    idm, params = load_idm(run_dir)
    config = json.loads((run_dir / "config.json").read_text())
    tokenizer_run = config["tokenizer_run"]
    frame_skip = int(config["run"].get("frame_skip", 1))
    source = Dataset(data)
    if len(source.metadata["action_low"]) != idm.action_dim:
        raise ValueError(
            f"data: actions of {data} have {len(source.metadata['action_low'])} dimensions, "
            f"the IDM predicts {idm.action_dim}"
        )
    tokens = encode_dataset(source, tokenizer_run, tokens_dir, progress=progress)
    loader = WindowLoader(
        tokens,
        context=1,
        horizon=1,
        batch_size=batch_size,
        seed=0,
        keys=(TOKENS_KEY,),
        frame_skip=frame_skip,
        drop_remainder=False,
        prefetch=0,
    )
    predict = jax.jit(idm.predict, static_argnames="steps")
    key = jax.random.key(seed)
    preds, trues = [], []
    for i, window in enumerate(loader.epoch(0)):
        batch = to_batch(window)
        n = len(batch["action"])
        pad = batch_size - n
        toks = batch["tokens"]
        if pad > 0:
            toks = np.concatenate([toks, np.repeat(toks[-1:], pad, 0)])
        out = predict(params, jnp.asarray(toks), jax.random.fold_in(key, i), steps=steps)
        preds.append(np.asarray(out)[:n])
        trues.append(batch["action"])
    metrics = action_metrics(np.concatenate(preds), np.concatenate(trues))
    metrics["pairs"] = int(sum(len(t) for t in trues))
    return metrics
