"""Can the IDM read a displacement off a token grid, and does it carry over to new pairs?

A synthetic stand-in for push's target tokens (docs/idm.md, "On CPU the options did not
separate the question"): a G x G grid of ids over one of `--backgrounds` fixed random
scenes; a 2 x 2-token "pusher" whose ids code its half-cell phase (and, with
`--place-ids`, its cell too, as a tokenizer's ids depend on what is behind the object);
the second frame moves it by the action, up to 1.5 cells a step, and resamples a fraction
`--flicker` of its background ids. Held-out pairs are new positions on the same scenes.
Prints R² on training and held-out pairs (one 50-step DDPM sample a pair) as it trains.

  python benchmarks/idm_synthetic.py --set pos_embed=sincos --set frame_fusion=channels
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np
import optax

from wmplan.config import parse_key_values
from wmplan.policies.idm import InverseDynamics, preset
from wmplan.train.idm import action_metrics

VOCAB, MAX_CELLS, BOUND = 1000, 1.5, 0.05


def make_pairs(rng, n, grid, backgrounds, flicker, place_ids):
    """-> tokens i32 [n, 2, grid * grid], action f32 [n, 2] (in +-BOUND)."""
    scenes = np.random.default_rng(123).integers(8, VOCAB, size=(backgrounds, grid * grid))
    pusher_ids = np.random.default_rng(77).integers(8, VOCAB, size=(grid, grid, 4, 2, 2))
    p0 = rng.uniform(2, grid - 3, size=(n, 2))  # pusher cell (row, col), continuous
    move = rng.uniform(-MAX_CELLS, MAX_CELLS, size=(n, 2))
    tokens = np.repeat(scenes[rng.integers(0, backgrounds, size=n)][:, None], 2, axis=1)
    rows = np.arange(n)
    for frame, p in enumerate((p0, p0 + move)):
        cell = np.floor(p).astype(int)
        phase = ((p - cell) >= 0.5).astype(int) @ np.array([2, 1])  # [n] in 0..3
        for dy in (0, 1):
            for dx in (0, 1):
                if place_ids:
                    ids = pusher_ids[cell[:, 0], cell[:, 1], phase, dy, dx]
                else:
                    ids = (phase * 2 + dy + dx) % 8
                tokens[rows, frame, (cell[:, 0] + dy) * grid + cell[:, 1] + dx] = ids
    resample = rng.random((n, grid * grid)) < flicker
    tokens[:, 1] = np.where(resample, rng.integers(8, VOCAB, size=(n, grid * grid)), tokens[:, 1])
    return tokens.astype(np.int32), (move / MAX_CELLS * BOUND).astype(np.float32)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=int, default=4096, help="training pairs")
    p.add_argument("--grid", type=int, default=8)
    p.add_argument("--backgrounds", type=int, default=4)
    p.add_argument("--flicker", type=float, default=0.05)
    p.add_argument("--place-ids", action="store_true", help="pusher ids depend on its cell")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", help="IDMConfig fields")
    args = p.parse_args(argv)
    if args.grid < 6:
        raise SystemExit(f"--grid must be >= 6 (the pusher moves up to 1.5 cells); got {args.grid}")

    x_train, y_train = make_pairs(np.random.default_rng(0), args.pairs, args.grid,
                                  args.backgrounds, args.flicker, args.place_ids)  # fmt: skip
    x_test, y_test = make_pairs(np.random.default_rng(1), 512, args.grid,
                                args.backgrounds, args.flicker, args.place_ids)  # fmt: skip
    widened = dict(dim=64, depth=2, mlp_dim=128, denoiser_hidden=128)  # docs/idm.md's A/B IDM
    config = preset("tiny", num_tokens=args.grid**2, vocab_size=VOCAB, action_dim=2,
                    action_low=(-BOUND,) * 2, action_high=(BOUND,) * 2,
                    **{**widened, **parse_key_values(args.set, "--set")})  # fmt: skip
    idm = InverseDynamics(config)
    params = idm.init(jax.random.key(0))
    tx = optax.adamw(args.lr)
    opt = tx.init(params)

    @jax.jit
    def step(params, opt, key, tokens, action):
        grads, _ = jax.grad(idm.loss, has_aux=True)(
            params, {"tokens": tokens, "action": action}, key
        )
        updates, opt = tx.update(grads, opt, params)
        return optax.apply_updates(params, updates), opt

    predict = jax.jit(lambda params, tokens, key: idm.predict(params, tokens, key, steps=50))
    key, start = jax.random.key(1), time.perf_counter()
    for i in range(1, args.steps + 1):
        key, k_batch, k_loss = jax.random.split(key, 3)
        b = np.asarray(jax.random.randint(k_batch, (64,), 0, args.pairs))
        params, opt = step(params, opt, k_loss, x_train[b], y_train[b])
        if i % max(1, args.steps // 5) == 0:
            fit = action_metrics(np.asarray(predict(params, x_train[:512], key)), y_train[:512])
            held = action_metrics(np.asarray(predict(params, x_test, key)), y_test)
            print(f"step {i}: R² training pairs {fit['r2']:.3f}, held-out {held['r2']:.3f} "
                  f"({time.perf_counter() - start:.0f} s)", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
