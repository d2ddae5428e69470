"""Shared training infrastructure: train state, optimizer, checkpoints, metric logs, `fit`.

Used by the tokenizer, world-model and IDM trainers::

    from wmplan.train import OptimConfig, fit

    state, history = fit(
        init_fn=lambda key: model.init(key, sample)["params"],
        loss_fn=lambda params, batch, key: (loss, {"acc": acc}),
        batches=lambda step: make_batch(step),   # a function of the step: exact resume
        optim=OptimConfig(lr=3e-4, warmup_steps=500, total_steps=20_000),
        steps=20_000, out="runs/tok", config=cfg_dict, seed=0,
        log_every=50, ckpt_every=1000,
    )

See `loop` for the resume guarantees and where sharding will plug in.
"""

from wmplan.train.checkpoint import CheckpointManager, config_diff, normalize_config
from wmplan.train.logging import MetricsLog, read_metrics, tensorboard_writer
from wmplan.train.loop import fit, train_step
from wmplan.train.optim import OptimConfig, decay_mask, make_optimizer, make_schedule
from wmplan.train.state import TrainState

__all__ = [
    "CheckpointManager",
    "MetricsLog",
    "OptimConfig",
    "TrainState",
    "config_diff",
    "decay_mask",
    "fit",
    "make_optimizer",
    "make_schedule",
    "normalize_config",
    "read_metrics",
    "tensorboard_writer",
    "train_step",
]
