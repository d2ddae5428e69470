"""Pre-encoded token datasets: a frame dataset turned into tokenizer tokens once, on disk.

World models train on tokens only (CompACT Sec. G), so every frame of a dataset is encoded once
with a trained tokenizer and stored as an ordinary wmplan dataset (docs/data_format.md) whose
observation `tokens` is i32 [N] per frame. Shards map one to one onto the source's shards; the
other observation keys except images (`pose`, `proprio`, ...) and the actions are copied, so
the `WindowLoader` serves token windows exactly as it serves image windows.

The cache is keyed by the source dataset and the tokenizer checkpoint: `encode_dataset` writes
into `<tokenizer_run>/tokens/<source name>-<hash>/` by default, where the hash covers the
source's path and metadata and the tokenizer's config and checkpoint step. A rerun finds the
shards already written and skips them (shard writes are atomic, so an interrupted encoding
resumes); a retrained tokenizer gets a new hash, hence a new folder.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from wmplan.data.format import (
    OBS_PREFIX,
    Dataset,
    complete_shards,
    create_dataset,
    write_shard,
)

TOKENS_KEY = "tokens"
_IMAGE_KEYS = ("image", "topdown")


def _latest_step(run_dir: pathlib.Path) -> int:
    steps = [int(p.name) for p in (run_dir / "checkpoints").glob("[0-9]*") if p.name.isdigit()]
    if not steps:
        raise FileNotFoundError(f"tokenizer: no checkpoint in {run_dir / 'checkpoints'}")
    return max(steps)


def cache_key(data: Dataset, tokenizer_run: str | os.PathLike, image_key: str = "image") -> str:
    """A 12-hex-digit id of (source dataset, tokenizer config + checkpoint step, image key)."""
    run = pathlib.Path(tokenizer_run).resolve()
    config = json.loads((run / "config.json").read_text())
    ident = {
        "data": str(data.path.resolve()),
        "metadata": {k: v for k, v in data.metadata.items() if k not in ("created", "notes")},
        "tokenizer": config.get("tokenizer"),
        "step": _latest_step(run),
        "image_key": image_key,
    }
    blob = json.dumps(ident, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:12]


def default_cache_dir(
    data: Dataset, tokenizer_run: str | os.PathLike, image_key: str
) -> pathlib.Path:
    name = data.path.resolve().name or "data"
    key = cache_key(data, tokenizer_run, image_key)
    return pathlib.Path(tokenizer_run) / "tokens" / f"{name}-{key}"


def encode_dataset(
    data: str | os.PathLike | Dataset,
    tokenizer_run: str | os.PathLike,
    out: str | os.PathLike | None = None,
    *,
    image_key: str = "image",
    batch_size: int = 256,
    progress: bool = True,
    tokenizer: Any = None,
) -> Dataset:
    """Encodes every frame of `data` with the tokenizer trained in `tokenizer_run`.

    Args:
      data: a frame dataset (path or `Dataset`) with observation `image_key` u8 [H, W, 3].
      tokenizer_run: a tokenizer run directory (`wmplan train tokenizer --out`).
      out: where to write the token dataset (default: the cache folder above).
      image_key: the observation to encode.
      batch_size: frames per encode call (the last batch is padded, so one compile).
      progress: show a tqdm bar over shards.
      tokenizer: optional `(tokenizer, params)` already loaded from `tokenizer_run`.

    Returns:
      The token `Dataset`: obs `tokens` i32 [N] plus the source's non-image observations, the
      same actions, episode ids and layout ids.

    Raises:
      ValueError: `image_key` missing or of the wrong shape for the tokenizer, or an existing
        `out` written from other data / another tokenizer.
    """
    from wmplan.train.tokenizer import load_tokenizer

    src = data if isinstance(data, Dataset) else Dataset(data)
    if image_key not in src.obs_keys:
        raise ValueError(f"image_key: {image_key!r} is not in {src.path}; it has {src.obs_keys}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    tok, params = tokenizer if tokenizer is not None else load_tokenizer(tokenizer_run)
    shape = tuple(src.metadata["obs"][image_key]["shape"])
    if shape != (tok.image_size, tok.image_size, 3):
        raise ValueError(
            f"data: {image_key!r} frames are {shape}, the tokenizer of {tokenizer_run} encodes "
            f"({tok.image_size}, {tok.image_size}, 3)"
        )
    key = cache_key(src, tokenizer_run, image_key)
    out = pathlib.Path(out) if out is not None else default_cache_dir(src, tokenizer_run, image_key)
    keep = [k for k in src.obs_keys if k not in _IMAGE_KEYS and k != image_key]
    md = dict(src.metadata)
    md.pop("created", None)
    md.pop("format_version", None)
    md["source"] = "import:tokens"
    md["obs"] = {
        TOKENS_KEY: {"shape": [tok.num_tokens], "dtype": "int32"},
        **{k: src.metadata["obs"][k] for k in keep},
    }
    md["extra"] = {
        **src.metadata.get("extra", {}),
        "tokens": {
            "cache_key": key,
            "source": str(src.path.resolve()),
            "tokenizer_run": str(pathlib.Path(tokenizer_run).resolve()),
            "num_tokens": int(tok.num_tokens),
            "vocab_size": int(tok.vocab_size),
            "image_key": image_key,
        },
    }
    md["notes"] = {}
    create_dataset(out, md)
    done = set(complete_shards(out))
    todo = [i for i in src.shard_indices if i not in done]
    encode = jax.jit(tok.encode)
    for index in tqdm(todo, desc="encode tokens", disable=not progress or not todo):
        arrays = src.shard(index, [image_key, *keep])
        frames = arrays.pop(OBS_PREFIX + image_key)  # u8 [F, H, W, 3]
        arrays[OBS_PREFIX + TOKENS_KEY] = _encode_frames(encode, params, frames, batch_size)
        write_shard(out, index, arrays)
    return Dataset(out)


def _encode_frames(encode, params, frames: np.ndarray, batch: int) -> np.ndarray:
    """u8 [F, H, W, 3] -> i32 [F, N] in fixed-size batches (the tail padded by repetition)."""
    n = len(frames)
    if n == 0:  # a shard with no episodes (e.g. an import that skipped them all)
        probe = jax.eval_shape(encode, params, jnp.zeros((1, *frames.shape[1:]), frames.dtype))
        return np.zeros((0, probe.shape[-1]), np.int32)
    batch = min(batch, n)
    pad = (-n) % batch
    padded = np.concatenate([frames, np.repeat(frames[-1:], pad, 0)]) if pad else frames
    parts = [
        np.asarray(encode(params, jnp.asarray(padded[i : i + batch])))
        for i in range(0, len(padded), batch)
    ]
    return np.concatenate(parts)[:n].astype(np.int32)
