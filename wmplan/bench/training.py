"""Training throughput: the jitted train step of the tokenizers and the nav world model.

The step is the trainers' own (`wmplan.train.loop.train_step` bound to the model's loss and
the AdamW + schedule of `wmplan.train.runs.optim_config` of a default `TokenizerRun` /
`WorldModelRun`, train state donated, as `fit` jits it), compiled ahead of time for one
batch of random data at `--batch-size` and timed after compile (median and spread over
`--repeats` steps, each under `block_until_ready`):

* `target`: the target tokenizer's reconstruction loss on u8 images: images/s;
* `compact`: the CompACT tokenizer's MaskGIT loss on images + precomputed target tokens,
  updating `params["compact"]` only (frozen backbone masked, as `train_tokenizer` does):
  images/s;
* `world-model`: the nav world model's masked-token loss on (history, action, next): frames/s
  and predicted tokens/s.

FLOPs per step are 3x the forward pass counted from the shapes (`wmplan.bench.flops`; the
backward pass costs about twice the forward), except that a frozen ViT backbone is counted
once (no backward through it); the achieved TFLOP/s is set against the measured ceiling.
Bytes per step are XLA's "bytes accessed" of the compiled step (no loops in it, so the count
is the whole step's), set against the measured memory bandwidth (`memory_floor`), with the
largest tensors the step's kernels write (`written`, `wmplan.bench.xla.hlo_written_bytes`):
a step far from its FLOP floor but near its memory floor is bound by traffic, not matmuls.

    wmplan bench train --what target compact world-model --preset small --batch-size 64
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wmplan.bench import flops as flops_lib
from wmplan.bench import timing, xla
from wmplan.bench.ceiling import against_bandwidth, against_floor, ceiling_gbps, ceiling_tflops
from wmplan.bench.models import (
    WM_SIZES,
    ModelSpec,
    build_world_model,
    random_params,
    tokenizer_spec,
)
from wmplan.tokenizers import registry as tok_registry
from wmplan.train.loop import train_step
from wmplan.train.optim import make_optimizer
from wmplan.train.runs import optim_config
from wmplan.train.state import TrainState
from wmplan.train.tokenizer import TokenizerRun
from wmplan.train.world_model import WorldModelRun


def _loss_and_batch(what: str, tok, wm, batch: int, rng: np.random.Generator):
    """(init_fn, loss_fn, trainable, batch, forward FLOPs, examples' unit) of `what`."""
    size = tok.image_size
    images = jnp.asarray(rng.integers(0, 256, (batch, size, size, 3), dtype=np.uint8))
    sample = np.zeros((1, size, size, 3), np.uint8)  # fixes only the shapes
    if what == "target":
        fwd = flops_lib.target_encode(tok.config, batch) + flops_lib.target_decode(
            tok.config, batch
        )
        return (lambda k: tok.init(k, sample)), tok.loss, None, {"image": images}, 3 * fwd
    if what == "compact":
        cfg = tok.config
        m = tok.num_target_tokens
        targets = jnp.asarray(rng.integers(0, tok.target.vocab_size, (batch, m)), jnp.int32)
        backbone = flops_lib.vit(cfg.encoder, batch) if cfg.features == "vit" else 0.0
        rest = flops_lib.compact_encode(cfg, batch) - backbone
        rest += flops_lib.compact_decoder_pass(cfg, batch)
        train = (1 if cfg.encoder.frozen else 3) * backbone + 3 * rest
        trainable = None
        if cfg.encoder.frozen:
            trainable = lambda p: tok.trainable_mask({"compact": p})["compact"]  # noqa: E731

        def loss(p, b, k):
            return tok.loss({"compact": p, "target": None}, b, k)

        init = lambda k: tok.init(k, sample)["compact"]  # noqa: E731
        return init, loss, trainable, {"image": images, "target_tokens": targets}, train
    cfg = wm.config
    n, tau = cfg.num_tokens, cfg.context
    data = {
        "history": jnp.asarray(rng.integers(0, wm.vocab_size, (batch, tau, n)), jnp.int32),
        "action": jnp.asarray(rng.uniform(-0.3, 0.3, (batch, cfg.action_dim)), jnp.float32),
        "next": jnp.asarray(rng.integers(0, wm.vocab_size, (batch, n)), jnp.int32),
    }
    fwd = flops_lib.nav_frame(cfg, batch) + sum(flops_lib.nav_iteration(cfg, batch).values())
    return wm.init, wm.loss, None, data, 3 * fwd


def bench_train(
    what: str,
    size: str,
    tokens: int,
    head: str,
    dtype: str,
    batch: int,
    *,
    attention: str = "xla",
    repeats: int,
    budget_s: float,
    options,
    ceiling,
    seed: int = 0,
) -> dict:
    """One row: the compiled step's time, throughput, FLOPs, floor and memory. `attention`
    ("xla" | "cudnn") is the compact tokenizer's or the world model's (the conv target
    tokenizer has none)."""
    spec = ModelSpec(size=size, tokens=tokens, head=head, dtype=dtype, attention=attention)
    if what == "target":  # the preset's own target tokenizer (its grid, its token count)
        kind, tok = "target", tok_registry.make_tokenizer("target", spec.tok_preset, dtype=dtype)
    else:
        kind, overrides = tokenizer_spec(spec.tok_preset, tokens, dtype)
        if what == "compact":
            if kind != "compact":
                raise ValueError(f"tokens {tokens}: CompACT tokenizers have at most 16 tokens")
            overrides["attention"] = attention
        tok = tok_registry.make_tokenizer(kind, spec.tok_preset, **overrides)
    wm = build_world_model(spec, tok) if what == "world-model" else None
    rng = np.random.default_rng(seed)
    init, loss, trainable, data, step_flops = _loss_and_batch(what, tok, wm, batch, rng)
    if what == "world-model":
        run = WorldModelRun(kind="nav", preset=WM_SIZES[size][0], batch_size=batch)
    else:
        run = TokenizerRun(kind=what, preset=spec.tok_preset, batch_size=batch)
    optim = optim_config(run)
    tx = make_optimizer(optim, trainable)
    params = random_params(init, seed, jax.random.key(seed))
    n_params = int(sum(x.size for x in jax.tree.leaves(params)))  # before donation
    state = TrainState.create(params, tx, jax.random.key(seed), ema=optim.ema_decay is not None)
    step = functools.partial(
        train_step,
        tx=tx,
        loss_fn=loss,
        ema_decay=optim.ema_decay if optim.ema_decay is not None else 0.0,
    )
    compiled, info = timing.compile_program(step, state, data, options=options, donate_argnums=0)
    step_bytes = xla.bytes_accessed(compiled)
    written = xla.hlo_written_bytes(compiled.as_text())
    holder = [state]

    def call():
        holder[0], metrics = compiled(holder[0], data)
        return metrics

    t = {**timing.time_calls(call, repeats=repeats, budget_s=budget_s), **info}
    per_s = 1e3 / t["median_ms"]
    row: dict[str, Any] = {
        "what": what,
        "size": size,
        "tokenizer_preset": spec.tok_preset,
        "tokenizer": kind,
        "tokens": tokens if what != "target" else int(tok.num_tokens),
        "head": head if what == "world-model" else None,
        "dtype": dtype,
        "attention": attention if what != "target" else None,
        "batch": batch,
        "params": n_params,
        "step": t,
        "examples_per_s": batch * per_s,  # images/s (tokenizers) or frames/s (world model)
        "tokens_per_s": batch * wm.num_tokens * per_s if wm is not None else None,
        "flops_per_step": step_flops,
        "floor": against_floor(step_flops, t["median_ms"], ceiling_tflops(ceiling, dtype)),
        "bytes_per_step": step_bytes,
        "memory_floor": against_bandwidth(step_bytes, t["median_ms"], ceiling_gbps(ceiling)),
        "written": written,
        "device_peak_after": timing.device_peak_bytes(),
        "error": None,
    }
    return row


def run(args) -> dict:
    """`wmplan bench train`: a row per (what, preset, tokens, head); JSON `train.json`."""
    from wmplan.bench.planning import measure_ceiling

    json_path, _ = timing.output_paths(args.out, "train")
    report = {**timing.report_header(), "args": timing.arguments(args), "results": []}
    print(f"device: {report['device']} ({report['platform']}), jax {report['jax']}", flush=True)
    report["ceiling"] = ceiling = measure_ceiling(args)
    options = timing.compiler_options(args.xla_backend_opt_level)
    print(
        f"{'what':12s} {'size':6s} {'tok':>4s} {'head':10s} {'batch':>5s} {'step ms':>9s} "
        f"{'p10-p90':>15s} {'ex/s':>9s} {'tokens/s':>10s} {'TFLOP/s':>8s} {'% ceil':>6s} "
        f"{'GB/step':>8s} {'% bw':>5s} {'compile s':>9s}"
    )
    for what in args.what:
        for size in args.presets:
            tokens_list = args.tokens if what != "target" else [0]  # 0: the preset's
            heads = args.heads if what == "world-model" else ["full"]
            for tokens in tokens_list:
                for head in heads:
                    try:
                        r = bench_train(
                            what,
                            size,
                            tokens,
                            head,
                            args.dtype,
                            args.batch_size,
                            attention=args.attention,
                            repeats=args.repeats,
                            budget_s=args.budget_s,
                            options=options,
                            ceiling=ceiling,
                            seed=args.seed,
                        )
                        s, fl = r["step"], r["floor"]
                        pct = f"{fl['fraction'] * 100:6.1f}" if fl["fraction"] else f"{'-':>6s}"
                        mf, gb = r["memory_floor"], r["bytes_per_step"]
                        bw = f"{mf['fraction'] * 100:5.1f}" if mf["fraction"] else f"{'-':>5s}"
                        gbs = f"{gb / 1e9:8.2f}" if gb else f"{'-':>8s}"
                        tps = f"{r['tokens_per_s']:10.0f}" if r["tokens_per_s"] else f"{'-':>10s}"
                        label = what + ("+cudnn" if r["attention"] == "cudnn" else "")
                        print(
                            f"{label:12s} {size:6s} {r['tokens']:4d} {str(r['head']):10s} "
                            f"{r['batch']:5d} {s['median_ms']:9.2f} "
                            f"{s['p10_ms']:7.2f}-{s['p90_ms']:<7.2f} "
                            f"{r['examples_per_s']:9.1f} {tps} "
                            f"{fl['achieved_tflops']:8.2f} {pct} {gbs} {bw} "
                            f"{s['compile_s']:9.1f}",
                            flush=True,
                        )
                    except Exception as e:  # e.g. out of memory
                        r = {
                            "what": what,
                            "size": size,
                            "tokens": tokens,
                            "head": head,
                            "error": f"{type(e).__name__}: {str(e)[:800]}",
                        }
                        print(f"{what:12s} {size:6s} {tokens:4d} error: {r['error'][:200]}")
                    report["results"].append(r)
                    timing.write_json(report, json_path)
                    jax.clear_caches()
    if json_path:
        print("wrote", json_path)
    return report


def main(argv=None) -> dict:
    from wmplan.bench import cli

    return run(cli.parser("train").parse_args(argv))
