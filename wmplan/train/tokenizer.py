"""Training and loading image tokenizers (CompACT Sec. E; Tab. 3 optimiser settings).

`train_tokenizer` trains the target tokenizer (reconstruction) or the CompACT tokenizer
(MaskGIT objective of its decoder toward a trained, frozen target tokenizer's tokens) on the
frames of a wmplan dataset, through the shared `wmplan.train.fit` loop: AdamW (0.9, 0.999,
weight decay 0.01), lr 1e-4 with warmup and cosine decay, gradient clipping, orbax
checkpoints with the config beside them, exact resume, JSONL metrics.

Frames are held in host memory (u8); the batch of step `s` is drawn with
`numpy.random.default_rng((seed, s))`, so it depends on the step alone and a resumed run sees
exactly the batches an uninterrupted one would. For the compact tokenizer the target tokens
of every frame are computed once, up front, with the frozen target tokenizer, so training
runs the target encoder never and only `params["compact"]` is optimised.

Sharded (`mesh=`, `fsdp=`; docs/scaling.md): `batch_size` is the global batch; on several
processes each draws the same global indices and keeps its own block of them
(`sharding.process_slice`), so the global batch is the one-process batch.

A run directory holds `config.json` (`{"tokenizer": {kind, preset, overrides}, "data": ...,
"fit": ...}`), `checkpoints/`, `metrics.jsonl`; `load_tokenizer(run)` rebuilds the tokenizer
and restores its parameters (for a compact run, the target run's parameters too).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from wmplan.data.format import Dataset
from wmplan.tokenizers import registry as tok_registry
from wmplan.train.checkpoint import CheckpointManager
from wmplan.train.loop import fit
from wmplan.train.runs import check_positive_ints, optim_config, restore_params
from wmplan.train.sharding import is_primary, process_slice


def load_frames(path: str | pathlib.Path, *, key: str = "image", max_frames: int | None = None):
    """All frames `obs[key]` of a dataset, concatenated: u8 [F, H, W, 3]."""
    ds = Dataset(path)
    if key not in ds.obs_keys:
        raise ValueError(f"key must be one of {list(ds.obs_keys)} of {path}, got {key!r}")
    chunks, total = [], 0
    for index in ds.shard_indices:
        frames = ds.shard(index, obs_keys=[key])[f"obs/{key}"]
        chunks.append(frames)
        total += len(frames)
        if max_frames is not None and total >= max_frames:
            break
    frames = np.concatenate(chunks)
    return frames[:max_frames] if max_frames is not None else frames


def _encode_all(
    fn, params, frames: np.ndarray, batch: int = 256, desc: str = "encode", progress: bool = True
):
    """Applies a jitted `fn(params, images [b, ...]) -> [b, ...]` over frames in batches."""
    out = []
    n = len(frames)
    pad = (-n) % batch
    padded = np.concatenate([frames, np.repeat(frames[-1:], pad, 0)]) if pad else frames
    for i in tqdm(range(0, len(padded), batch), desc=desc, leave=False, disable=not progress):
        out.append(np.asarray(fn(params, padded[i : i + batch])))
    return np.concatenate(out)[:n]


@dataclasses.dataclass(frozen=True)
class TokenizerRun:
    """What `train_tokenizer` needs besides the data (saved into the run's config.json)."""

    kind: str  # "target" | "compact"
    preset: str = "small"
    overrides: tuple = ()  # ((field, value), ...) applied to the preset
    target_run: str | None = None  # compact: the trained target tokenizer's run directory
    batch_size: int = 64
    steps: int = 10_000
    lr: float = 1e-4
    warmup_steps: int = 500
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    seed: int = 0
    log_every: int = 100
    ckpt_every: int = 1000

    def validate(self) -> None:
        if self.kind not in tok_registry.ALL_TOKENIZERS:
            raise ValueError(
                f"kind must be one of {list(tok_registry.ALL_TOKENIZERS)}, got {self.kind!r}"
            )
        if self.kind == "compact" and not self.target_run:
            raise ValueError(
                "target_run: the compact tokenizer needs a trained target tokenizer run directory"
            )
        check_positive_ints(self, ("batch_size", "steps", "log_every", "ckpt_every"))


def make_from_config(config: dict[str, Any]):
    """The tokenizer object described by a run's config.json."""
    spec = config["tokenizer"]
    return tok_registry.make_tokenizer(spec["kind"], spec["preset"], **dict(spec["overrides"]))


def _trainable(tok) -> Any:
    """The compact tokenizer's frozen-backbone mask over `params["compact"]` (else None)."""
    if not hasattr(tok, "trainable_mask") or not tok.config.encoder.frozen:
        return None
    return lambda p: tok.trainable_mask({"compact": p})["compact"]


def load_tokenizer(run_dir: str | pathlib.Path):
    """Rebuilds a trained tokenizer: returns `(tokenizer, params)` ready for encode/decode.

    Raises:
      FileNotFoundError: no config.json or no checkpoint in `run_dir`.
    """
    run_dir = pathlib.Path(run_dir)
    if not (run_dir / "config.json").is_file():
        raise FileNotFoundError(f"run_dir: no config.json in {run_dir} (not a tokenizer run)")
    config = json.loads((run_dir / "config.json").read_text())
    if "tokenizer" not in config:
        raise ValueError(f"run_dir: {run_dir} is not a tokenizer run (no 'tokenizer' config)")
    tok = make_from_config(config)
    size = tok.image_size
    sample = jnp.zeros((1, size, size, 3), jnp.uint8)
    if config["tokenizer"]["kind"] == "target":
        return tok, restore_params(run_dir, lambda k: tok.init(k, sample))
    target_tok, target_params = load_tokenizer(config["tokenizer"]["target_run"])
    if target_tok.config != tok.target.config:
        raise ValueError(
            f"target_run: the target tokenizer of {config['tokenizer']['target_run']} does "
            f"not match the compact tokenizer's target config"
        )
    compact = restore_params(run_dir, lambda k: tok.init(k, sample)["compact"], _trainable(tok))
    return tok, {"compact": compact, "target": target_params}


def _reached(out: str | pathlib.Path, steps: int) -> bool:
    """Whether the run in `out` has a checkpoint at `steps` or later."""
    ckpt_dir = pathlib.Path(out) / "checkpoints"
    if not ckpt_dir.is_dir():
        return False
    with CheckpointManager(ckpt_dir, create=False) as ckpt:
        latest = ckpt.latest_step()
    return latest is not None and latest >= steps


def train_tokenizer(
    data: str,
    out: str,
    run: TokenizerRun,
    *,
    progress: bool = True,
    stop_at: int | None = None,
    mesh: jax.sharding.Mesh | None = None,
    fsdp: bool = False,
):
    """Trains a tokenizer on the frames of dataset `data`; resumes from `out` if present.

    `stop_at` pauses the run after that many steps (a checkpoint is written there); calling
    again without it continues exactly as if never paused. `mesh` / `fsdp` go to `fit`
    (data parallel / FSDP over the mesh's devices; not part of the saved config, so a run
    may resume on another device count); `run.batch_size` is then the global batch.

    Returns:
      `(tokenizer, params, history)` with `params` as `load_tokenizer` returns them.
    """
    run.validate()
    progress = progress and is_primary()
    tok = tok_registry.make_tokenizer(run.kind, run.preset, **dict(run.overrides))
    frames = load_frames(data)
    if frames.shape[1:] != (tok.image_size, tok.image_size, 3):
        raise ValueError(
            f"data: frames of {data} are {frames.shape[1:]}, the {run.kind}/{run.preset} "
            f"tokenizer expects ({tok.image_size}, {tok.image_size}, 3); pass an image_size "
            f"override or collect at that size"
        )
    sample = jnp.asarray(frames[:1])
    config = {
        "tokenizer": {
            "kind": run.kind,
            "preset": run.preset,
            "overrides": [list(kv) for kv in run.overrides],
            "target_run": run.target_run,
        },
        "data": {"path": str(data), "frames": int(len(frames))},
        "run": {
            k: v
            for k, v in dataclasses.asdict(run).items()
            if k not in ("kind", "preset", "overrides", "target_run")
        },
    }
    targets = None
    target_params = None
    if run.kind == "compact":
        target_tok, target_params = load_tokenizer(run.target_run)
        if target_tok.config != tok.target.config:
            raise ValueError(
                f"target_run: {run.target_run} was trained with a different "
                f"target config than the compact preset's"
            )
        steps = run.steps if stop_at is None else min(stop_at, run.steps)
        if not _reached(out, steps):  # a finished run needs no target tokens to resume
            targets = _encode_all(
                jax.jit(target_tok.encode), target_params, frames, desc="target tokens",
                progress=progress,
            )  # fmt: skip

        def init_fn(key):
            return tok.init(key, sample, target_params=target_params)["compact"]

        def loss_fn(params, batch, key):
            return tok.loss({"compact": params, "target": None}, batch, key)
    else:

        def init_fn(key):
            return tok.init(key, sample)

        def loss_fn(params, batch, key):
            return tok.loss(params, batch, key)

    def batches(step: int) -> dict[str, np.ndarray]:
        idx = np.random.default_rng((run.seed, step)).integers(0, len(frames), run.batch_size)
        idx = process_slice(idx)  # this process's rows of the global batch
        batch = {"image": frames[idx]}
        if targets is not None:
            batch["target_tokens"] = targets[idx]
        return batch

    _, history = fit(
        init_fn=init_fn,
        loss_fn=loss_fn,
        batches=batches,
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
    tok_loaded, params = load_tokenizer(out)
    return tok_loaded, params, history
