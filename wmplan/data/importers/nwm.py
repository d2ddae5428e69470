"""Importer for NWM-format navigation data: RECON, SCAND, HuRoN/SACSoN, TartanDrive, GO Stanford.

The layout is the one visualnav-transformer's `process_*.py` scripts write and Navigation
World Models (Bar et al., CVPR 2025; facebookresearch/nwm `datasets.py`) trains on::

    <src>/<trajectory>/0.jpg ... (T-1).jpg
    <src>/<trajectory>/traj_data.pkl      pickled {"position": float [T, 2], "yaw": float [T]}

Frames are sampled at 4 Hz (`process_bags.py --sample-rate 4.0`; NWM's `target_fps: 4`).

Each trajectory becomes one episode: `obs/image` u8 [T, H, W, 3] (centre-cropped to the target
aspect ratio, then bilinear-resized with PIL), `obs/pose` f32 [T, 3] = (x, y, yaw) as stored,
and `action` f32 [T - 1, 3] in NWM's units: the step from frame t to t + 1 in the robot frame
of pose t (world delta rotated by -yaw_t), translation divided by the dataset's
`metric_waypoint_spacing`, yaw delta wrapped to [-pi, pi) and not normalised.

Only import data you trust: `traj_data.pkl` is a pickle, and unpickling can run code.
"""

from __future__ import annotations

import concurrent.futures
import math
import os
import pathlib
import pickle
import warnings
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np
from PIL import Image
from tqdm.auto import tqdm

from wmplan.data.format import (
    Dataset,
    complete_shards,
    create_dataset,
    empty_shard,
    pack_episodes,
    write_shard,
)

# Metres between consecutive frames, per dataset: robodhruv/visualnav-transformer
# train/vint_train/data/data_config.yaml, the same values as facebookresearch/nwm
# config/data_config.yaml (HuRoN is published under the name "sacson").
METRIC_WAYPOINT_SPACING: dict[str, float] = dict(
    sorted(
        {
            "go_stanford": 0.12,
            "recon": 0.25,
            "sacson": 0.255,
            "scand": 0.38,
            "tartan_drive": 0.72,
        }.items()
    )
)
_ALIASES = {"huron": "sacson", "tartan": "tartan_drive", "gostanford": "go_stanford"}
DT = 0.25  # seconds per frame (4 Hz)
# Bounds of (dx, dy) in waypoint units from NWM's action_stats (config/data_config.yaml), and
# the yaw wrap; they describe the data, actions are not clipped to them.
ACTION_LOW = (-2.5, -4.0, -math.pi)
ACTION_HIGH = (5.0, 4.0, math.pi)
ACTION_NAMES = ("dx", "dy", "dyaw")
_MAX_LISTED = 50


def wrap_angle(angle: Any) -> np.ndarray:
    """Angles wrapped to [-pi, pi) (NWM's `angle_difference` convention)."""
    angle = np.asarray(angle, np.float64)
    return angle - 2 * np.pi * np.floor((angle + np.pi) / (2 * np.pi))


def _rotate(xy: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotates f [..., 2] by `angle` f [...] (counter-clockwise)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], axis=-1)


def relative_actions(pose: Any, spacing: float, *, reference: str = "step") -> np.ndarray:
    """NWM-style actions between consecutive poses.

    Args:
      pose: f [..., T, 3] (x, y, yaw), e.g. a loader batch's `pose` [B, L, 3].
      spacing: metres per waypoint unit (`METRIC_WAYPOINT_SPACING[name]`).
      reference: "step" (what the importer stores): step t in the robot frame of pose t.
        "first": NWM's training target (`_compute_actions` + `get_delta_np`): waypoints in the
        frame of pose 0, then consecutive differences; with this the steps of a window with
        frame_skip > 1 are exact, where summed "step" actions are not once the robot turns.

    Returns:
      f32 [..., T - 1, 3]: (dx, dy) / spacing and the yaw change wrapped to [-pi, pi) ("first":
      differences of wrapped yaws relative to pose 0, as NWM computes them).
    """
    pose = np.asarray(pose, np.float64)
    if pose.ndim < 2 or pose.shape[-1] != 3:
        raise ValueError(f"pose must have shape [..., T, 3], got {pose.shape}")
    xy, yaw = pose[..., :2], pose[..., 2]
    if reference == "step":
        local = _rotate(xy[..., 1:, :] - xy[..., :-1, :], -yaw[..., :-1])
        dyaw = wrap_angle(yaw[..., 1:] - yaw[..., :-1])
    elif reference == "first":
        waypoints = _rotate(xy - xy[..., :1, :], -yaw[..., :1])  # [..., T, 2]
        rel_yaw = wrap_angle(yaw - yaw[..., :1])  # [..., T]
        local = waypoints[..., 1:, :] - waypoints[..., :-1, :]
        dyaw = rel_yaw[..., 1:] - rel_yaw[..., :-1]
    else:
        raise ValueError(f"reference must be 'step' or 'first', got {reference!r}")
    return np.concatenate([local / spacing, dyaw[..., None]], axis=-1).astype(np.float32)


class _Skip(Exception):
    """A trajectory that cannot be imported (reason in the message); it is left out."""


def _load_image(file: pathlib.Path, size: tuple[int, int], aspect: float) -> np.ndarray:
    """u8 [H, W, 3]: `file` centre-cropped to `aspect` (width / height), bilinear-resized."""
    height, width = size
    with Image.open(file) as im:
        im = im.convert("RGB")
        w, h = im.size
        if w / h > aspect:  # too wide: crop the sides
            cw = max(1, round(h * aspect))
            box = ((w - cw) // 2, 0, (w - cw) // 2 + cw, h)
        else:  # too tall: crop top and bottom
            ch = max(1, round(w / aspect))
            box = (0, (h - ch) // 2, w, (h - ch) // 2 + ch)
        # crop first: resize(box=...) would blend in pixels from outside the box at its edges
        im = im.crop(box).resize((width, height), Image.Resampling.BILINEAR)
        return np.asarray(im, np.uint8)


def _load_trajectory(
    folder: pathlib.Path,
    *,
    size: tuple[int, int],
    aspect: float,
    spacing: float,
    min_length: int,
    map_fn: Callable[[Callable[[pathlib.Path], np.ndarray], Iterable[pathlib.Path]], Iterable],
) -> dict[str, Any]:
    """One trajectory as a `pack_episodes` episode (without ids).

    Raises:
      ValueError: if traj_data.pkl is not a dict with 'position' and 'yaw' (a format error).
      _Skip: for an unreadable or short trajectory.
    """
    pkl = folder / "traj_data.pkl"
    try:
        with open(pkl, "rb") as f:
            data = pickle.load(f)
    except Exception as e:  # any unpickling failure means "unreadable"
        raise _Skip(f"unreadable traj_data.pkl ({type(e).__name__}: {e})") from e
    if not isinstance(data, Mapping):
        raise ValueError(f"{str(pkl)!r} must hold a dict, got {type(data).__name__}")
    for key in ("position", "yaw"):
        if key not in data:
            raise ValueError(
                f"{str(pkl)!r} is missing key {key!r}; NWM trajectories need 'position' "
                f"[T, 2] and 'yaw' [T], it has {sorted(map(str, data))}"
            )
    try:
        position = np.asarray(data["position"], np.float64)
        yaw = np.asarray(data["yaw"], np.float64)
    except (TypeError, ValueError) as e:
        raise _Skip(f"non-numeric position/yaw ({e})") from e
    if yaw.ndim == 2 and yaw.shape[1] == 1:  # some processed datasets store yaw as [T, 1]
        yaw = yaw[:, 0]
    if position.ndim != 2 or position.shape[1] < 2 or yaw.shape != (position.shape[0],):
        raise _Skip(f"position {position.shape} / yaw {yaw.shape} are not [T, 2] / [T]")
    position = position[:, :2]
    num_frames = position.shape[0]
    if num_frames < min_length:
        raise _Skip(f"short: {num_frames} frames < min_length={min_length}")
    if not (np.all(np.isfinite(position)) and np.all(np.isfinite(yaw))):
        raise _Skip("non-finite position/yaw")
    files = [folder / f"{t}.jpg" for t in range(num_frames)]
    missing = [f.name for f in files if not f.is_file()]
    if missing:
        raise _Skip(f"missing {len(missing)} of {num_frames} images, e.g. {missing[0]}")
    try:
        images = np.stack(list(map_fn(lambda f: _load_image(f, size, aspect), files)))
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:
        raise _Skip(f"unreadable image ({type(e).__name__}: {e})") from e
    pose = np.concatenate([position, yaw[:, None]], axis=1)
    return {
        "obs": {"image": images, "pose": pose.astype(np.float32)},
        "action": relative_actions(pose, spacing),
    }


def _check_size(image_size: Any) -> tuple[int, int]:
    try:
        h, w = (int(d) for d in image_size)
    except (TypeError, ValueError) as e:
        raise ValueError(f"image_size must be (height, width), got {image_size!r}") from e
    if h < 1 or w < 1:
        raise ValueError(f"image_size must be positive, got {image_size!r}")
    return h, w


def import_nwm(
    src: str | os.PathLike,
    out: str | os.PathLike,
    *,
    dataset: str,
    image_size: tuple[int, int] = (64, 64),
    episodes_per_shard: int = 64,
    min_length: int = 2,
    progress: bool = True,
    waypoint_spacing: float | None = None,
    crop_aspect: float | None = None,
    dt: float = DT,
    workers: int = 4,
) -> Dataset:
    """Converts an NWM-format dataset folder into a wmplan dataset (resumable).

    Trajectory folders are the subfolders of `src` holding a traj_data.pkl, sorted by name;
    shard k always covers folders k * episodes_per_shard ... (k + 1) * episodes_per_shard - 1,
    and a folder's episode_id (and layout_id) is its position in that sorted list. A rerun
    skips complete shards, so an interrupted import resumes where it stopped. Unreadable and
    short trajectories are left out (a shard may end up with fewer, even zero, episodes) and
    listed in one warning.

    Args:
      src: root of the NWM-format dataset.
      out: output dataset directory.
      dataset: which dataset (a key of `METRIC_WAYPOINT_SPACING`, or "huron"); with
        `waypoint_spacing` given, any name.
      image_size: (height, width) of the stored images.
      episodes_per_shard: trajectories per shard.
      min_length: fewest frames a trajectory needs (>= 2: one action).
      progress: show a tqdm progress bar.
      waypoint_spacing: metres per action unit, overriding the table.
      crop_aspect: width / height to centre-crop to before resizing; default the target's
        (NWM itself crops to 4 / 3, then resizes to a square).
      dt: seconds per frame.
      workers: threads decoding JPEGs (0 or 1 decodes on the calling thread).

    Returns:
      The imported `Dataset`.

    Raises:
      FileNotFoundError: if `src` is not a directory.
      ValueError: for a `src` without trajectory folders, a traj_data.pkl missing 'position'
        or 'yaw' (naming the file and key), an unknown dataset, bad arguments, or an `out`
        imported before from different folders or settings.
    """
    src = pathlib.Path(src)
    if not src.is_dir():
        raise FileNotFoundError(f"src {str(src)!r} is not a directory")
    name = _ALIASES.get(dataset.lower(), dataset.lower())
    if waypoint_spacing is None:
        if name not in METRIC_WAYPOINT_SPACING:
            raise ValueError(
                f"dataset {dataset!r} has no known metric_waypoint_spacing; pass "
                f"waypoint_spacing= or use one of {list(METRIC_WAYPOINT_SPACING)}"
            )
        waypoint_spacing = METRIC_WAYPOINT_SPACING[name]
    if not waypoint_spacing > 0:
        raise ValueError(f"waypoint_spacing must be > 0, got {waypoint_spacing!r}")
    size = _check_size(image_size)
    aspect = size[1] / size[0] if crop_aspect is None else float(crop_aspect)
    if not aspect > 0:
        raise ValueError(f"crop_aspect must be > 0, got {crop_aspect!r}")
    if isinstance(min_length, bool) or not isinstance(min_length, int) or min_length < 2:
        raise ValueError(f"min_length must be an int >= 2, got {min_length!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise ValueError(f"workers must be an int >= 0, got {workers!r}")

    folders = sorted(p for p in src.iterdir() if p.is_dir())
    trajs = [p.name for p in folders if (p / "traj_data.pkl").is_file()]
    if not trajs:
        raise ValueError(
            f"src {str(src)!r} has no trajectory folders (subfolders with traj_data.pkl)"
        )
    others = [p.name for p in folders if not (p / "traj_data.pkl").is_file()]
    if others:
        warnings.warn(
            f"import_nwm: ignoring {len(others)} folders of {str(src)!r} without "
            f"traj_data.pkl: {others[:_MAX_LISTED]}",
            stacklevel=2,
        )

    metadata = {
        "task": name,
        "source": "import:nwm",
        "config": {
            "dataset": name,
            "image_size": list(size),
            "crop_aspect": aspect,
            "waypoint_spacing": float(waypoint_spacing),
            "min_length": min_length,
            "actions": "step t in the robot frame of pose t, xy / waypoint_spacing, dyaw wrapped",
        },
        "dt": float(dt),
        "action_low": list(ACTION_LOW),
        "action_high": list(ACTION_HIGH),
        "action_names": list(ACTION_NAMES),
        "obs": {
            "image": {"shape": [*size, 3], "dtype": "uint8"},
            "pose": {"shape": [3], "dtype": "float32"},
        },
        "seed": 0,
        "episodes_per_shard": episodes_per_shard,
        "num_episodes": len(trajs),
        "extra": {"trajectories": trajs},
        "notes": {"src": str(src.resolve())},
    }
    # extra["trajectories"] takes part in the comparison, so a changed folder set is refused.
    on_disk = create_dataset(out, metadata)

    num_shards = math.ceil(len(trajs) / episodes_per_shard)
    done = set(complete_shards(out))
    todo = [k for k in range(num_shards) if k not in done]
    skipped: list[str] = []
    pool = concurrent.futures.ThreadPoolExecutor(workers) if workers > 1 else None
    map_fn = pool.map if pool is not None else map
    remaining = sum(min(episodes_per_shard, len(trajs) - k * episodes_per_shard) for k in todo)
    try:
        with tqdm(
            total=len(trajs),
            initial=len(trajs) - remaining,
            disable=not progress,
            desc=f"import {name}",
            unit="traj",
        ) as bar:
            for k in todo:
                episodes = []
                for i in range(
                    k * episodes_per_shard, min((k + 1) * episodes_per_shard, len(trajs))
                ):
                    try:
                        ep = _load_trajectory(
                            src / trajs[i],
                            size=size,
                            aspect=aspect,
                            spacing=float(waypoint_spacing),
                            min_length=min_length,
                            map_fn=map_fn,
                        )
                    except _Skip as e:
                        skipped.append(f"{trajs[i]} ({e})")
                    else:
                        episodes.append({**ep, "episode_id": i, "layout_id": i})
                    bar.update(1)
                arrays = (
                    pack_episodes(episodes) if episodes else empty_shard(on_disk, with_layout=True)
                )
                write_shard(out, k, arrays)
    finally:
        if pool is not None:
            pool.shutdown()
    if skipped:
        more = f" ... and {len(skipped) - _MAX_LISTED} more" if len(skipped) > _MAX_LISTED else ""
        warnings.warn(
            f"import_nwm: skipped {len(skipped)} trajectories: "
            + "; ".join(skipped[:_MAX_LISTED])
            + more,
            stacklevel=2,
        )
    return Dataset(out)
