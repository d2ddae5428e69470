"""Pictures of datasets: rollout strips of a few episodes (frames over time, one row each)."""

from __future__ import annotations

import os

import numpy as np

from wmplan.data.format import Dataset
from wmplan.eval.plots import save_image_grid


def episode_strips(
    dataset: Dataset, *, num_episodes: int = 4, num_frames: int = 8, key: str = "image"
) -> np.ndarray:
    """Frames evenly spaced in time from the first episodes: u8 [R, C, H, W, 3].

    With a "topdown" observation in the dataset, each row ends with the episode's last
    top-down frame (resized to the image size by nearest-neighbour sampling).
    """
    if key not in dataset.obs_keys:
        raise ValueError(f"key must be one of {list(dataset.obs_keys)}, got {key!r}")
    n = min(num_episodes, dataset.num_episodes)
    rows = []
    for e in range(n):
        ep = dataset.episode(e)
        frames = ep["obs"][key]
        idx = np.linspace(0, len(frames) - 1, min(num_frames, len(frames))).round().astype(int)
        row = [frames[i] for i in idx]
        if "topdown" in ep["obs"] and key != "topdown":
            top = ep["obs"]["topdown"][-1]
            h, w = frames.shape[1:3]
            yi = np.arange(h) * top.shape[0] // h
            xi = np.arange(w) * top.shape[1] // w
            row.append(top[yi][:, xi])
        rows.append(np.stack(row))
    width = max(len(r) for r in rows)
    rows = [np.concatenate([r, np.zeros((width - len(r), *r.shape[1:]), r.dtype)]) for r in rows]
    return np.stack(rows)


def save_dataset_preview(
    dataset: Dataset,
    path: str | os.PathLike,
    *,
    num_episodes: int = 4,
    num_frames: int = 8,
    scale: int = 2,
) -> str:
    """Writes a PNG of `episode_strips` and returns its path."""
    grid = episode_strips(dataset, num_episodes=num_episodes, num_frames=num_frames)
    save_image_grid(grid, path, scale=scale)
    return str(path)
