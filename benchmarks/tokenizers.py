"""Tokenizer speed: encode throughput and decode latency (CompACT Sec. E sizes).

For the target tokenizer and the CompACT tokenizer at each token count it times, compile
excluded (reported separately), medians over `--repeats` after a warm-up:

* encode: images/s at batch `--encode-batch` (1024 by default);
* decode: latency of decoding one frame (the compact tokenizer: `--steps` MaskGIT steps, 16 by
  default, then the target decoder; the target tokenizer: its conv decoder).

Weights are random (speed does not depend on them), so no trained run is needed.

    python -m benchmarks.tokenizers --preset small --out benchmarks/results/tokenizers.json
"""

from __future__ import annotations

import argparse

from wmplan import runtime

runtime.configure()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from benchmarks.common import report_header, time_fn, write_report  # noqa: E402
from wmplan.tokenizers import registry  # noqa: E402


def bench(kind: str, preset: str, tokens: int | None, encode_batch: int, steps: int, repeats: int):
    over = {"num_tokens": tokens} if tokens else {}
    tok = registry.make_tokenizer(kind, preset, **over)
    size = tok.image_size
    key = jax.random.key(0)
    images = jax.random.randint(key, (encode_batch, size, size, 3), 0, 256).astype(jnp.uint8)
    params = jax.jit(tok.init)(key, images[:1])
    encode = jax.jit(tok.encode)
    enc = time_fn(encode, params, images, repeats=repeats)
    enc.update(batch=encode_batch, images_per_s=encode_batch / enc["median_s"])
    out = {
        "kind": kind,
        "preset": preset,
        "num_tokens": tok.num_tokens,
        "image_size": size,
        "encode": enc,
    }
    one = encode(params, images[:1])
    if kind == "compact":
        decode = jax.jit(lambda p, t, k: tok.decode(p, t, k, steps=steps))
    else:
        decode = jax.jit(tok.decode)
    out["decode"] = time_fn(decode, params, one, key, repeats=repeats)
    out["decode"].update(batch=1, steps=steps if kind == "compact" else None)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="small", choices=["tiny", "small", "paper"])
    p.add_argument("--tokens", nargs="+", type=int, default=[8, 16])
    p.add_argument("--encode-batch", type=int, default=1024)
    p.add_argument("--steps", type=int, default=16)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    report = {**report_header(), "results": []}
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind}, jax {jax.__version__}, preset {args.preset}")
    print(
        f"{'tokenizer':12s} {'tokens':>6s} {'encode img/s':>13s} {'decode ms':>10s} "
        f"{'compile s':>10s}"
    )
    configs = [("target", None)] + [("compact", n) for n in args.tokens]
    for kind, n in configs:
        r = bench(kind, args.preset, n, args.encode_batch, args.steps, args.repeats)
        report["results"].append(r)
        print(
            f"{kind:12s} {r['num_tokens']:6d} {r['encode']['images_per_s']:13,.0f} "
            f"{1000 * r['decode']['median_s']:10.2f} "
            f"{r['encode']['compile_s'] + r['decode']['compile_s']:10.1f}",
            flush=True,
        )
    write_report(report, args.out)
    return report


if __name__ == "__main__":
    main()
