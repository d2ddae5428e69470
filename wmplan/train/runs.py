"""Pieces every trainer shares (tokenizer, world model, IDM): the optimizer config of a run,
step-indexed batches over a `WindowLoader`, and restoring trained parameters."""

from __future__ import annotations

import json
import pathlib
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from wmplan.data.loader import WindowLoader
from wmplan.train.checkpoint import CheckpointManager
from wmplan.train.optim import OptimConfig, make_optimizer
from wmplan.train.state import TrainState


def optim_config(run: Any) -> OptimConfig:
    """AdamW + warm-up/cosine of a run dataclass with lr, weight_decay, grad_clip,
    warmup_steps and steps (the warm-up is capped at a tenth of the run)."""
    return OptimConfig(
        lr=run.lr,
        weight_decay=run.weight_decay,
        grad_clip=run.grad_clip,
        warmup_steps=min(run.warmup_steps, run.steps // 10 + 1),
        total_steps=run.steps,
    )


def check_positive_ints(run: Any, names: tuple[str, ...]) -> None:
    """ValueError naming the first of `names` that is not an int >= 1 (bools refused)."""
    for name in names:
        value = getattr(run, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an int >= 1, got {value!r}")


class StepBatches:
    """`batches(step)` over a WindowLoader: batch `step % E` of epoch `step // E` (E batches
    per epoch), turned into a model batch by `to_batch`. Reading in order costs one batch a
    step; a jump (a resumed run) restarts that epoch and skips ahead, so the batch of a step
    never depends on how it was reached."""

    def __init__(self, loader: WindowLoader, to_batch: Callable[[dict], dict[str, np.ndarray]]):
        self.loader, self.to_batch = loader, to_batch
        self._epoch, self._next, self._it = None, 0, None

    def __call__(self, step: int) -> dict[str, np.ndarray]:
        epoch, index = divmod(step, self.loader.batches_per_epoch)
        if epoch != self._epoch or index != self._next:
            self._epoch, self._next, self._it = epoch, 0, iter(self.loader.epoch(epoch))
        while self._next < index:  # only on resume: skip the batches already trained on
            next(self._it)
            self._next += 1
        window = next(self._it)
        self._next += 1
        return self.to_batch(window)


def restore_params(
    run_dir: str | pathlib.Path, init_fn: Callable[[jax.Array], Any], trainable=None
) -> Any:
    """The trained parameters of `run_dir` (its EMA parameters when the run kept them).

    `init_fn` (key -> params) gives the parameter shapes (traced only, never run) and
    `trainable` the optimizer mask the run was trained with, so the restored optimizer state
    has the checkpoint's structure.

    Raises:
      FileNotFoundError: no config.json or no checkpoint in `run_dir`.
    """
    run_dir = pathlib.Path(run_dir)
    config = json.loads((run_dir / "config.json").read_text())
    optim = OptimConfig(**config["fit"]["optim"])
    tx = make_optimizer(optim, trainable)
    k1, k2 = jax.random.split(jax.random.key(0))
    abstract = jax.eval_shape(
        lambda a, b: TrainState.create(init_fn(a), tx, b, ema=optim.ema_decay is not None), k1, k2
    )
    with CheckpointManager(run_dir / "checkpoints", create=False) as ckpt:
        state = ckpt.restore(abstract)
    return state.ema_params if state.ema_params is not None else state.params
