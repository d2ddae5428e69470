"""Training windows from an on-disk dataset: shuffled batches of consecutive frames + actions.

A window is `L = context + horizon` frames of one episode, `frame_skip` apart (so it spans
`(L - 1) * frame_skip + 1` frames), with the actions between them. Windows start at every
frame where they fit, so they never cross an episode boundary. With `frame_skip > 1` the
actions of the skipped steps are summed: exact for additive actions (world-frame deltas,
yaw deltas before wrapping), approximate for robot-frame translations while the robot turns;
recompute such actions from `pose` when that matters (`wmplan.data.importers.nwm
.relative_actions` does it for NWM's convention).

Two shuffling modes, both a pure function of `(seed, epoch)`:

* in memory (`shuffle_buffer_shards=None`): this host's shards are loaded once (only the
  requested keys) and each epoch is a global permutation of all windows;
* streaming (`shuffle_buffer_shards=k`): shard order is permuted per epoch and at least `k`
  shards are resident; each load re-permutes the pool of not-yet-used windows, batches are
  taken from its front, and a shard is dropped once all its windows are used. Every window is
  still used exactly once per epoch; memory is bounded by about `k` shards.

A background thread builds up to `prefetch` batches ahead; the order does not depend on it.
"""

from __future__ import annotations

import itertools
import math
import os
import queue
import threading
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from wmplan.data.format import OBS_PREFIX, Dataset

_RESERVED = ("action", "episode_id", "start")


def _check_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name} must be an int, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def window_starts(episode_start: np.ndarray, span: int) -> tuple[np.ndarray, np.ndarray]:
    """Every window start of one shard.

    Args:
      episode_start: i64 [E + 1] frame offsets of the shard's episodes.
      span: frames one window covers, `(L - 1) * frame_skip + 1`.

    Returns:
      (frame, episode): i64 [N] first frame of each window (shard-relative) and i64 [N] the
      shard-local episode it lies in; episodes shorter than `span` contribute none.
    """
    lengths = np.diff(episode_start)
    counts = np.maximum(lengths - span + 1, 0)
    episode = np.repeat(np.arange(lengths.size, dtype=np.int64), counts)
    first = np.repeat(episode_start[:-1] - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    frame = first + np.arange(episode.size, dtype=np.int64)
    return frame.astype(np.int64), episode


class _Block:
    """Arrays of one or more loaded shards and the windows they hold."""

    def __init__(self, arrays: dict[str, np.ndarray], keys: Sequence[str], span: int):
        self.obs = {k: arrays[OBS_PREFIX + k] for k in keys}  # [F, ...]
        self.action = arrays["action"]  # f32 [F, A]
        starts = arrays["episode_start"]  # i64 [E + 1]
        self.frame, episode = window_starts(starts, span)  # i64 [N]
        self.episode_id = arrays["episode_id"][episode]  # i64 [N]
        self.start = self.frame - starts[episode]  # i64 [N] frame within the episode

    @property
    def num_windows(self) -> int:
        return int(self.frame.size)


def _concat_shards(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Concatenates shard arrays into one shard-like dict (episode offsets shifted)."""
    if len(parts) == 1:
        return parts[0]
    frames = np.cumsum([0] + [int(p["episode_start"][-1]) for p in parts])
    out = {
        k: np.concatenate([p[k] for p in parts])
        for k in parts[0]
        if k not in ("episode_start", "layout_id")
    }
    out["episode_start"] = np.concatenate(
        [[0]] + [p["episode_start"][1:] + f for p, f in zip(parts, frames, strict=False)]
    ).astype(np.int64)
    return out


class WindowLoader:
    """Shuffled batches of training windows.

    Each batch holds, for B windows of L = context + horizon frames:
      ``batch[key]``: [B, L, *obs_shape] for each of `keys` (the dataset's dtype);
      ``batch["action"]``: f32 [B, L - 1, A], the action from frame i to frame i + 1 of the
        window (summed over skipped steps when frame_skip > 1);
      ``batch["episode_id"]``: i64 [B];
      ``batch["start"]``: i64 [B], the window's first frame within its episode.

    Args:
      dataset: a `Dataset` or its directory.
      context: frames of context (>= 1).
      horizon: frames to predict after the context (>= 0).
      batch_size: windows per batch.
      seed: shuffling seed (>= 0); batches are a pure function of (seed, epoch).
      keys: observation keys to load.
      frame_skip: dataset frames between consecutive window frames.
      shard_index, shard_count: this host takes shards `shard_indices[shard_index::shard_count]`
        (hosts may then hold different numbers of windows; see `batches_per_epoch`).
      drop_remainder: drop the last partial batch of an epoch (else yield it, smaller).
      shuffle_buffer_shards: None = load this host's shards into memory and permute all
        windows; k = stream with about k shards resident (for datasets larger than RAM).
      prefetch: batches built ahead by a background thread (0 = build on the caller's thread).

    Raises:
      ValueError: naming the argument, for out-of-range values, unknown keys, no window that
        fits, or a batch_size larger than the windows available with drop_remainder.
    """

    def __init__(
        self,
        dataset: Dataset | str | os.PathLike,
        *,
        context: int,
        horizon: int,
        batch_size: int,
        seed: int,
        keys: tuple[str, ...] = ("image", "pose"),
        frame_skip: int = 1,
        shard_index: int = 0,
        shard_count: int = 1,
        drop_remainder: bool = True,
        shuffle_buffer_shards: int | None = None,
        prefetch: int = 2,
    ):
        self.dataset = dataset if isinstance(dataset, Dataset) else Dataset(dataset)
        self.context = _check_int("context", context, 1)
        self.horizon = _check_int("horizon", horizon, 0)
        self.batch_size = _check_int("batch_size", batch_size, 1)
        self.seed = _check_int("seed", seed, 0)
        self.frame_skip = _check_int("frame_skip", frame_skip, 1)
        self.shard_count = _check_int("shard_count", shard_count, 1)
        self.shard_index = _check_int("shard_index", shard_index, 0)
        self.prefetch = _check_int("prefetch", prefetch, 0)
        self.drop_remainder = bool(drop_remainder)
        if self.shard_index >= self.shard_count:
            raise ValueError(f"shard_index must be < shard_count={shard_count}, got {shard_index}")
        if shuffle_buffer_shards is not None:
            shuffle_buffer_shards = _check_int("shuffle_buffer_shards", shuffle_buffer_shards, 1)
        self.shuffle_buffer_shards = shuffle_buffer_shards
        if isinstance(keys, str):
            raise ValueError(f"keys must be a tuple of obs keys, got the str {keys!r}")
        self.keys = tuple(keys)
        available = self.dataset.obs_keys
        for k in self.keys:
            if k not in available:
                raise ValueError(f"keys: {k!r} is not in the dataset; it has {list(available)}")
            if k in _RESERVED:
                raise ValueError(f"keys: {k!r} collides with a batch field {list(_RESERVED)}")
        if len(set(self.keys)) != len(self.keys):
            raise ValueError(f"keys must be distinct, got {self.keys}")

        self.window = self.context + self.horizon
        self.span = (self.window - 1) * self.frame_skip + 1
        all_shards = self.dataset.shard_indices
        if self.shard_count > len(all_shards):
            raise ValueError(
                f"shard_count={shard_count} is larger than the {len(all_shards)} shards in "
                f"{str(self.dataset.path)!r}; every host needs at least one shard"
            )
        self.shards: list[int] = all_shards[self.shard_index :: self.shard_count]
        self._shard_windows = {
            i: window_starts(self.dataset.episode_starts(i), self.span)[0].size for i in self.shards
        }
        self.num_windows = int(sum(self._shard_windows.values()))
        if self.num_windows == 0:
            longest = int(self.dataset.episode_lengths().max(initial=0))
            raise ValueError(
                f"no window fits: context + horizon = {self.window} frames with frame_skip="
                f"{self.frame_skip} span {self.span} frames, but the longest episode has "
                f"{longest}"
            )
        if self.drop_remainder and self.batch_size > self.num_windows:
            raise ValueError(
                f"batch_size={batch_size} is larger than the {self.num_windows} windows "
                f"available (drop_remainder=True would yield no batch)"
            )
        full, rest = divmod(self.num_windows, self.batch_size)
        self.batches_per_epoch = full if self.drop_remainder or not rest else full + 1
        self._memory: _Block | None = None
        self._memory_lock = threading.Lock()

    # -- data -----------------------------------------------------------------------------------
    def _load_block(self, shards: Sequence[int]) -> _Block:
        parts = [self.dataset.shard(i, self.keys) for i in shards]
        return _Block(_concat_shards(parts), self.keys, self.span)

    def _in_memory(self) -> _Block:
        with self._memory_lock:
            if self._memory is None:
                self._memory = self._load_block(self.shards)
            return self._memory

    def _gather(self, parts: list[tuple[_Block, np.ndarray]]) -> dict[str, np.ndarray]:
        """One batch: windows `idx` i64 [b] of each block, block after block.

        Each array is written once, straight into the preallocated batch (`np.take(out=)`).
        """
        steps = np.arange(self.window, dtype=np.int64) * self.frame_skip  # [L]
        skips = np.arange(self.frame_skip, dtype=np.int64)  # [k]
        size = sum(idx.size for _, idx in parts)
        first_block = parts[0][0]
        out = {
            k: np.empty((size, self.window, *v.shape[1:]), v.dtype)
            for k, v in first_block.obs.items()
        }
        num_actions = first_block.action.shape[1]
        out["action"] = np.empty((size, self.window - 1, num_actions), np.float32)
        out["episode_id"] = np.empty((size,), np.int64)
        out["start"] = np.empty((size,), np.int64)
        lo = 0
        for block, idx in parts:
            hi = lo + idx.size
            frames = block.frame[idx][:, None] + steps[None, :]  # [b, L], in range by design
            for k in self.keys:
                np.take(block.obs[k], frames, axis=0, out=out[k][lo:hi], mode="clip")
            if self.frame_skip == 1:
                np.take(block.action, frames[:, :-1], axis=0, out=out["action"][lo:hi], mode="clip")
            else:
                acts = block.action[frames[:, :-1, None] + skips]  # [b, L - 1, k, A]
                acts.sum(axis=2, out=out["action"][lo:hi])
            out["episode_id"][lo:hi] = block.episode_id[idx]
            out["start"][lo:hi] = block.start[idx]
            lo = hi
        return out

    def _rng(self, epoch: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([self.seed, epoch]))

    def _batches_in_memory(self, epoch: int) -> Iterator[dict[str, np.ndarray]]:
        block = self._in_memory()
        perm = self._rng(epoch).permutation(block.num_windows)
        for b in range(self.batches_per_epoch):
            yield self._gather([(block, perm[b * self.batch_size : (b + 1) * self.batch_size])])

    def _batches_streaming(self, epoch: int) -> Iterator[dict[str, np.ndarray]]:
        rng = self._rng(epoch)
        order = [self.shards[i] for i in rng.permutation(len(self.shards))]
        order = [i for i in order if self._shard_windows[i] > 0]
        resident: dict[int, _Block] = {}  # slot (position in `order`) -> block
        pool_slot = np.zeros((0,), np.int64)  # [P] slot of each unused window
        pool_win = np.zeros((0,), np.int64)  # [P] window index within its block
        loaded = 0
        k, size = self.shuffle_buffer_shards, self.batch_size
        while True:
            while loaded < len(order) and (len(resident) < k or pool_slot.size < size):
                resident[loaded] = self._load_block([order[loaded]])
                n = resident[loaded].num_windows
                pool_slot = np.concatenate([pool_slot, np.full(n, loaded)])
                pool_win = np.concatenate([pool_win, np.arange(n)])
                perm = rng.permutation(pool_slot.size)
                pool_slot, pool_win = pool_slot[perm], pool_win[perm]
                loaded += 1
            if pool_slot.size == 0 or (pool_slot.size < size and self.drop_remainder):
                return
            take_slot, take_win = pool_slot[:size], pool_win[:size]
            pool_slot, pool_win = pool_slot[size:], pool_win[size:]
            # A batch is a uniform sample of the buffer; its rows come grouped by shard.
            parts = [(resident[int(s)], take_win[take_slot == s]) for s in np.unique(take_slot)]
            batch = self._gather(parts)
            del parts  # no reference may keep an evicted shard alive
            still_used = set(np.unique(pool_slot).tolist())
            for slot in [s for s in resident if s not in still_used]:
                del resident[slot]
            yield batch

    # -- public iteration -----------------------------------------------------------------------
    def epoch(self, epoch: int) -> Iterator[dict[str, np.ndarray]]:
        """The batches of epoch `epoch` (>= 0): `batches_per_epoch` dicts, see the class doc.

        The same (seed, epoch) gives the same batches, whatever `prefetch` is.
        """
        epoch = _check_int("epoch", epoch, 0)
        if self.shuffle_buffer_shards is None:
            batches = self._batches_in_memory(epoch)
        else:
            batches = self._batches_streaming(epoch)
        return batches if self.prefetch == 0 else _prefetched(batches, self.prefetch)

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        """Endless batches: epoch 0, then 1, 2, ..."""
        for e in itertools.count():
            yield from self.epoch(e)

    def __repr__(self) -> str:
        mode = "memory" if self.shuffle_buffer_shards is None else "streaming"
        return (
            f"WindowLoader({str(self.dataset.path)!r}, windows={self.num_windows}, "
            f"L={self.window}, B={self.batch_size}, shards={len(self.shards)}, {mode})"
        )

    @property
    def bytes_per_batch(self) -> int:
        """Bytes of one full batch (obs keys + action + episode_id + start)."""
        obs = self.dataset.metadata["obs"]
        per_window = sum(
            math.prod(obs[k]["shape"]) * np.dtype(obs[k]["dtype"]).itemsize * self.window
            for k in self.keys
        )
        per_window += 4 * (self.window - 1) * len(self.dataset.metadata["action_low"]) + 16
        return per_window * self.batch_size


def _prefetched(items: Iterator[Any], size: int) -> Iterator[Any]:
    """Runs `items` on a daemon thread, `size` items ahead; stops it when the consumer stops."""
    q: queue.Queue = queue.Queue(maxsize=size)
    stop = threading.Event()

    def put(msg: tuple[str, Any]) -> bool:
        while not stop.is_set():
            try:
                q.put(msg, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for item in items:
                if not put(("item", item)):
                    return
            put(("done", None))
        except BaseException as e:  # re-raised on the consumer's thread
            put(("error", e))

    def consume() -> Iterator[Any]:
        thread = threading.Thread(target=work, name="WindowLoader-prefetch", daemon=True)
        thread.start()
        try:
            while True:
                kind, item = q.get()
                if kind == "item":
                    yield item
                elif kind == "done":
                    return
                else:
                    raise item
        finally:
            stop.set()
            thread.join()
            if hasattr(items, "close"):
                items.close()

    return consume()
