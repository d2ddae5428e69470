"""Training a latent world model on pre-encoded tokens (CompACT Sec. G, Tab. 6).

`train_world_model(tokenizer_run, data, out, run)`:

1. encodes every frame of `data` with the trained tokenizer once (`wmplan.data.tokens`,
   cached on disk beside the tokenizer run);
2. builds the world model matched to the tokenizer (token count, vocabulary, FSQ levels) and
   to the dataset's action size (`world_models.registry.for_tokenizer`);
3. trains it with `wmplan.train.loop.fit` (AdamW, cosine schedule with warmup, gradient
   clipping, orbax checkpoints, exact resume, JSONL metrics, a progress bar) on token windows
   served by the `WindowLoader`: nav windows are τ history frames + 1 next frame with the
   action between the last two; manip windows are τ context frames + H future frames with
   the H actions that lead to them.

Batches are a pure function of (seed, step): step s is batch `s mod E` of epoch `s // E`
(E batches per epoch), so a resumed run sees exactly the batches an uninterrupted one would.

Sharded (`mesh=`, `fsdp=`; docs/scaling.md): `batch_size` is the global batch. On several
processes every one builds the same global batch from the whole token dataset and keeps its
own block of rows (`sharding.process_slice`), so the run trains on exactly the batches of a
one-process run; process 0 encodes the tokens, the others wait and then read its cache.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Any

import jax
import numpy as np

from wmplan.data.format import Dataset
from wmplan.data.loader import WindowLoader
from wmplan.data.tokens import TOKENS_KEY, encode_dataset
from wmplan.train.loop import fit
from wmplan.train.runs import StepBatches, check_positive_ints, optim_config, restore_params
from wmplan.train.sharding import barrier, is_primary, process_slice
from wmplan.train.tokenizer import load_tokenizer
from wmplan.world_models import registry as wm_registry
from wmplan.world_models.action_scale import from_bounds


@dataclasses.dataclass(frozen=True)
class WorldModelRun:
    """What `train_world_model` needs besides the data (saved into the run's config.json).

    Defaults follow CompACT Tab. 6: AdamW lr 1e-4, betas (0.9, 0.999), weight decay 0.01.
    """

    kind: str  # "nav" | "manip"
    preset: str = "small"
    overrides: tuple = ()  # ((field, value), ...) applied to the preset
    batch_size: int = 64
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
        if self.kind not in wm_registry.ALL_WORLD_MODELS:
            raise ValueError(
                f"kind must be one of {list(wm_registry.ALL_WORLD_MODELS)}, got {self.kind!r}"
            )
        if self.preset not in wm_registry.PRESETS:
            raise ValueError(
                f"preset must be one of {list(wm_registry.PRESETS)}, got {self.preset!r}"
            )
        check_positive_ints(self, ("batch_size", "steps", "log_every", "ckpt_every", "frame_skip"))
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")


def horizon_of(wm: Any) -> int:
    """Future frames per training window: 1 for nav, the trained horizon H for manip."""
    return int(getattr(wm.config, "horizon", 1))


def to_batch(wm: Any, window: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A loader window (tokens i32 [B, τ + H, N], action f32 [B, τ + H - 1, A]) -> the model's
    batch: nav {"history", "action", "next"}; manip {"context", "actions", "future"}."""
    tokens, actions = window[TOKENS_KEY], window["action"]
    tau = wm.context
    if not hasattr(wm.config, "horizon"):  # nav
        return {
            "history": tokens[:, :tau],  # i32 [B, τ, N]
            "action": actions[:, tau - 1],  # f32 [B, A]: from frame t to t + 1
            "next": tokens[:, tau],  # i32 [B, N]
        }
    return {
        "context": tokens[:, :tau],  # i32 [B, τ, N]
        "actions": actions[:, tau - 1 :],  # f32 [B, H, A]
        "future": tokens[:, tau:],  # i32 [B, H, N]
    }


def data_action_scale(run: WorldModelRun, metadata: dict[str, Any]) -> list[float] | None:
    """The action scale a run trains with: `action_scale.from_bounds` of the dataset's action
    bounds, or None where the run's overrides set ``action_scale`` themselves (None there
    keeps raw actions) or the bounds give none. Saved as config["world_model"]["action_scale"]."""
    if any(name == "action_scale" for name, _ in run.overrides):
        return None
    scale = from_bounds(metadata["action_low"], metadata["action_high"])
    return list(scale) if scale else None


def _model_overrides(spec: dict[str, Any]) -> dict[str, Any]:
    """A saved config["world_model"]'s overrides with its action scale (runs saved before the
    scale existed have none: raw actions, as they were trained)."""
    overrides = dict(spec["overrides"])
    if spec.get("action_scale") is not None:
        overrides["action_scale"] = spec["action_scale"]
    return overrides


def _batches(loader: WindowLoader, wm: Any) -> StepBatches:
    """Step-indexed model batches of `wm` over `loader` (exact resume); on several processes
    this process's rows of each (global) batch."""
    return StepBatches(loader, lambda window: process_slice(to_batch(wm, window)))


def encode_tokens(source: Dataset, tokenizer_run: str, tokens_dir, tokenizer, progress: bool):
    """`encode_dataset` run by process 0 first; the others wait for it, then find the cache
    complete and only open it (no two processes write the same shard)."""

    def encode(show: bool) -> Dataset:
        return encode_dataset(source, tokenizer_run, tokens_dir, tokenizer=tokenizer, progress=show)

    primary = is_primary()
    tokens = encode(progress) if primary else None
    barrier("wmplan.encode_tokens")
    return tokens if primary else encode(False)


def make_from_config(config: dict[str, Any], tokenizer: Any, action_dim: int):
    spec = config["world_model"]
    return wm_registry.for_tokenizer(
        spec["kind"], spec["preset"], tokenizer, action_dim, **_model_overrides(spec)
    )


def load_world_model(run_dir: str | pathlib.Path):
    """Rebuilds a trained world model: `(world_model, params, tokenizer, tokenizer_params)`.

    Raises:
      FileNotFoundError: no config.json / checkpoint in `run_dir`.
      ValueError: `run_dir` is not a world-model run.
    """
    run_dir = pathlib.Path(run_dir)
    if not (run_dir / "config.json").is_file():
        raise FileNotFoundError(f"run_dir: no config.json in {run_dir} (not a world-model run)")
    config = json.loads((run_dir / "config.json").read_text())
    if "world_model" not in config:
        raise ValueError(f"run_dir: {run_dir} is not a world-model run (no 'world_model' config)")
    tok, tok_params = load_tokenizer(config["tokenizer_run"])
    wm = make_from_config(config, tok, config["data"]["action_dim"])
    return wm, restore_params(run_dir, wm.init), tok, tok_params


def train_world_model(
    tokenizer_run: str,
    data: str,
    out: str,
    run: WorldModelRun,
    *,
    tokens_dir: str | None = None,
    progress: bool = True,
    stop_at: int | None = None,
    mesh: jax.sharding.Mesh | None = None,
    fsdp: bool = False,
):
    """Trains a world model on the tokens of `data`; resumes from `out` if present.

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
      `(world_model, params, history)` (on several processes with FSDP, `params` are global
      arrays split over the hosts).
    """
    run.validate()
    progress = progress and is_primary()
    tok, tok_params = load_tokenizer(tokenizer_run)
    source = Dataset(data)
    action_dim = len(source.metadata["action_low"])
    spec = {
        "kind": run.kind,
        "preset": run.preset,
        "overrides": [list(kv) for kv in run.overrides],
        "action_scale": data_action_scale(run, source.metadata),
    }
    wm = wm_registry.for_tokenizer(run.kind, run.preset, tok, action_dim, **_model_overrides(spec))
    tokens = encode_tokens(source, tokenizer_run, tokens_dir, (tok, tok_params), progress)
    loader = WindowLoader(
        tokens,
        context=wm.context,
        horizon=horizon_of(wm),
        batch_size=run.batch_size,
        seed=run.seed,
        keys=(TOKENS_KEY,),
        frame_skip=run.frame_skip,
    )
    config = {
        "world_model": spec,
        "tokenizer_run": str(tokenizer_run),
        "data": {
            "path": str(data),
            "tokens": str(tokens.path),
            "action_dim": action_dim,
            "windows": loader.num_windows,
        },
        "run": {
            k: v
            for k, v in dataclasses.asdict(run).items()
            if k not in ("kind", "preset", "overrides")
        },
    }
    state, history = fit(
        init_fn=wm.init,
        loss_fn=wm.loss,
        batches=_batches(loader, wm),
        optim=optim_config(run),
        steps=run.steps if stop_at is None else min(stop_at, run.steps),
        out=out,
        config=config,
        seed=run.seed,
        log_every=run.log_every,
        ckpt_every=run.ckpt_every,
        progress=progress,
        allow_config_diff=("run.log_every",),
        mesh=mesh,
        fsdp=fsdp,
    )
    # What `load_world_model(out)` would restore, without reading the tokenizer and the
    # checkpoint back from disk.
    params = state.ema_params if state.ema_params is not None else state.params
    return wm, params, history
