"""Tests of the NWM-format importer on a tiny dataset written in that layout."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
from PIL import Image

from wmplan.data import format as fmt
from wmplan.data.importers import nwm

_PI = math.pi
# traj_a: facing +y (yaw pi/2) it moves +y by 0.5, then -x by 0.25 while turning to yaw pi,
# then forward (-x) by 0.5 while yaw goes pi -> -pi + 0.1 (a +0.1 turn across the wrap).
_TRAJ_A = (
    np.array([[1.0, 2.0], [1.0, 2.5], [0.75, 2.5], [0.25, 2.5]]),
    np.array([_PI / 2, _PI / 2, _PI, -_PI + 0.1]),
)
# Hand-computed actions for recon (spacing 0.25): (dx, dy) in the frame of pose t / 0.25.
#  t=0: world (0, 0.5) at yaw pi/2 -> local (0.5, 0) -> (2, 0), dyaw 0
#  t=1: world (-0.25, 0) at yaw pi/2 -> local (0, 0.25) (to the robot's left) -> (0, 1), pi/2
#  t=2: world (-0.5, 0) at yaw pi -> local (0.5, 0) -> (2, 0), dyaw wrap(-2 pi + 0.1) = 0.1
_ACTIONS_A = np.array([[2.0, 0.0, 0.0], [0.0, 1.0, _PI / 2], [2.0, 0.0, 0.1]])
_TRAJ_B = (np.array([[0.0, 0.0], [0.25, 0.0], [0.5, 0.0]]), np.array([0.0, 0.0, 0.0]))
_TRAJ_C = (np.cumsum(np.full((5, 2), 0.1), axis=0), np.linspace(-3.0, 3.0, 5)[:, None])


def _write_image(file, rng, width=40, height=30):
    """Blue centre with 5-px red borders left and right; a centre crop to 1:1 drops the red."""
    img = np.zeros((height, width, 3), np.uint8)
    img[:, :5] = img[:, -5:] = (255, 0, 0)
    img[:, 5:-5] = (0, 0, 255)
    img[: height // 2, width // 2 :, 1] = rng.integers(0, 40)
    Image.fromarray(img).save(file, quality=95, subsampling=0)  # no chroma bleed


def _write_traj(root, name, position, yaw, rng, num_images=None, extra=None):
    folder = root / name
    folder.mkdir(parents=True)
    data = {"position": position, "yaw": yaw, **(extra or {})}
    with open(folder / "traj_data.pkl", "wb") as f:
        pickle.dump(data, f)
    for t in range(len(position) if num_images is None else num_images):
        _write_image(folder / f"{t}.jpg", rng)
    return folder


@pytest.fixture
def src(tmp_path):
    rng = np.random.default_rng(0)
    root = tmp_path / "recon"
    _write_traj(root, "traj_a", *_TRAJ_A, rng)
    _write_traj(root, "traj_b", *_TRAJ_B, rng)
    _write_traj(root, "traj_c", *_TRAJ_C, rng)  # yaw stored as [T, 1]
    _write_traj(root, "traj_d", np.zeros((1, 2)), np.zeros(1), rng)  # short: 1 frame
    _write_traj(root, "traj_e", np.zeros((3, 2)), np.zeros(3), rng, num_images=2)  # 2.jpg missing
    return root


def _import(src, out, **kwargs):
    kwargs = {"dataset": "recon", "episodes_per_shard": 2, "progress": False} | kwargs
    with pytest.warns(UserWarning, match="skipped 2 trajectories") as record:
        ds = nwm.import_nwm(src, out, **kwargs)
    return ds, str(record[0].message)


def test_import_actions_poses_images(src, tmp_path):
    ds, message = _import(src, tmp_path / "out")
    assert "traj_d (short: 1 frames < min_length=2)" in message
    assert "traj_e (missing 1 of 3 images, e.g. 2.jpg)" in message
    # sorted folders a..e; shard k holds folders 2k, 2k + 1; d and e are left out
    assert ds.shard_indices == [0, 1, 2]
    np.testing.assert_array_equal(ds.shard(0)["episode_id"], [0, 1])
    np.testing.assert_array_equal(ds.shard(1)["episode_id"], [2])
    assert ds.shard(2)["episode_id"].size == 0
    assert ds.num_episodes == 3 and ds.metadata["num_episodes"] == 5
    np.testing.assert_array_equal(ds.episode_lengths(), [4, 3, 5])
    assert ds.metadata["source"] == "import:nwm"
    assert ds.metadata["extra"]["trajectories"] == [
        "traj_a",
        "traj_b",
        "traj_c",
        "traj_d",
        "traj_e",
    ]
    assert ds.metadata["action_names"] == ["dx", "dy", "dyaw"]
    ds.validate()

    a = ds.episode(0)
    assert a["episode_id"] == 0 and a["layout_id"] == 0
    np.testing.assert_allclose(a["action"], _ACTIONS_A, atol=1e-6)
    np.testing.assert_allclose(a["obs"]["pose"][:, :2], _TRAJ_A[0], atol=1e-6)
    np.testing.assert_allclose(a["obs"]["pose"][:, 2], _TRAJ_A[1], atol=1e-6)
    # traj_b moves +x by 0.25 per step facing +x: (1, 0, 0) per step
    np.testing.assert_allclose(ds.episode(1)["action"], [[1, 0, 0], [1, 0, 0]], atol=1e-6)
    c = ds.episode(2)
    assert c["action"].shape == (4, 3)
    np.testing.assert_allclose(c["action"][:, 2], 1.5, atol=1e-6)  # linspace step, no wrap
    image = a["obs"]["image"]
    assert image.shape == (4, 64, 64, 3) and image.dtype == np.uint8
    # centre-cropped to square before resizing: the red side borders are gone
    assert image[..., 0].max() < 60 and image[..., 2].min() > 180


def test_hand_example_from_spec(tmp_path):
    """A robot at yaw=pi/2 moving +y by 0.5 with spacing 0.25 has action (2, 0, 0)."""
    pose = np.array([[0.0, 0.0, _PI / 2], [0.0, 0.5, _PI / 2]])
    np.testing.assert_allclose(nwm.relative_actions(pose, 0.25), [[2.0, 0.0, 0.0]], atol=1e-6)


def test_relative_actions_reference_first():
    # (0,0,0) -> (1,0,pi/2) -> (1,1,pi/2); spacing 1
    pose = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, _PI / 2], [1.0, 1.0, _PI / 2]])
    # step frame: the second step is "forward" for a robot facing +y
    np.testing.assert_allclose(
        nwm.relative_actions(pose, 1.0), [[1, 0, _PI / 2], [1, 0, 0]], atol=1e-6
    )
    # frame of pose 0 (NWM's target): the second step is +y
    np.testing.assert_allclose(
        nwm.relative_actions(pose, 1.0, reference="first"), [[1, 0, _PI / 2], [0, 1, 0]], atol=1e-6
    )
    with pytest.raises(ValueError, match="reference"):
        nwm.relative_actions(pose, 1.0, reference="last")


def test_waypoint_spacing_override_and_aspect(src, tmp_path):
    ds, _ = _import(src, tmp_path / "out", waypoint_spacing=0.5, image_size=(32, 48))
    np.testing.assert_allclose(ds.episode(0)["action"][0], [1.0, 0.0, 0.0], atol=1e-6)
    assert ds.metadata["config"]["waypoint_spacing"] == 0.5
    assert ds.metadata["obs"]["image"]["shape"] == [32, 48, 3]
    image = ds.episode(1)["obs"]["image"]
    assert image.shape == (3, 32, 48, 3)
    # crop to 3:2 from 4:3 cuts height only, so the red borders (1/8 of the width) remain
    assert image[:, :, :3, 0].mean() > 200


def test_resume_rewrites_only_missing_shards(src, tmp_path, monkeypatch):
    out = tmp_path / "out"
    ds, _ = _import(src, out)
    before = {i: ds.shard(i) for i in ds.shard_indices}
    (out / "shards" / "shard-00001.npz").unlink()
    leftover = out / "shards" / "shard-00001.npz.tmp"
    leftover.write_bytes(b"half a shard")

    written = []
    write_shard = nwm.write_shard
    monkeypatch.setattr(
        nwm, "write_shard", lambda p, k, a: written.append(k) or write_shard(p, k, a)
    )
    with pytest.warns(UserWarning, match="skipped 1 trajectories: traj_d"):
        again = nwm.import_nwm(src, out, dataset="recon", episodes_per_shard=2, progress=False)
    assert written == [1]
    assert again.shard_indices == [0, 1, 2]
    for i, arrays in before.items():
        got = again.shard(i)
        assert sorted(got) == sorted(arrays)
        for k in arrays:
            np.testing.assert_array_equal(got[k], arrays[k])


def test_rerun_with_other_settings_fails(src, tmp_path):
    _import(src, tmp_path / "out")
    with pytest.raises(ValueError, match="config.image_size"):
        nwm.import_nwm(
            src, tmp_path / "out", dataset="recon", episodes_per_shard=2, image_size=(32, 32)
        )
    (src / "traj_f").mkdir()
    (src / "traj_a").rename(src / "traj_z")
    with (
        pytest.warns(UserWarning, match=r"ignoring 1 folders .* \['traj_f'\]"),
        pytest.raises(ValueError, match="different 'extra.trajectories'"),
    ):
        nwm.import_nwm(src, tmp_path / "out", dataset="recon", episodes_per_shard=2)


def test_missing_key_names_file_and_key(tmp_path):
    rng = np.random.default_rng(1)
    root = tmp_path / "src"
    _write_traj(root, "traj_a", *_TRAJ_B, rng)
    bad = root / "traj_b"
    bad.mkdir()
    with open(bad / "traj_data.pkl", "wb") as f:
        pickle.dump({"position": _TRAJ_B[0]}, f)
    with pytest.raises(ValueError, match=r"traj_b/traj_data.pkl.*missing key 'yaw'"):
        nwm.import_nwm(root, tmp_path / "out", dataset="scand", progress=False)


def test_unreadable_pickle_and_image_are_skipped(tmp_path):
    rng = np.random.default_rng(2)
    root = tmp_path / "src"
    _write_traj(root, "traj_a", *_TRAJ_B, rng)
    (_write_traj(root, "traj_b", *_TRAJ_B, rng) / "traj_data.pkl").write_bytes(b"not a pickle")
    (_write_traj(root, "traj_c", *_TRAJ_B, rng) / "1.jpg").write_bytes(b"not a jpeg")
    with pytest.warns(UserWarning, match="skipped 2") as record:
        ds = nwm.import_nwm(root, tmp_path / "out", dataset="huron", progress=False)
    message = str(record[0].message)
    assert "traj_b (unreadable traj_data.pkl" in message
    assert "traj_c (unreadable image" in message
    assert ds.num_episodes == 1 and ds.metadata["config"]["waypoint_spacing"] == 0.255


def test_src_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        nwm.import_nwm(tmp_path / "missing", tmp_path / "out", dataset="recon")
    (tmp_path / "src" / "not_a_traj").mkdir(parents=True)
    with pytest.raises(ValueError, match="no trajectory folders"):
        nwm.import_nwm(tmp_path / "src", tmp_path / "out", dataset="recon")
    with pytest.raises(ValueError, match="waypoint_spacing"):
        nwm.import_nwm(tmp_path / "src", tmp_path / "out", dataset="my_robot")
    assert not (tmp_path / "out").exists()


def test_spacing_table():
    assert nwm.METRIC_WAYPOINT_SPACING == {
        "go_stanford": 0.12,
        "recon": 0.25,
        "sacson": 0.255,
        "scand": 0.38,
        "tartan_drive": 0.72,
    }
    assert list(nwm.METRIC_WAYPOINT_SPACING) == sorted(nwm.METRIC_WAYPOINT_SPACING)


def test_imported_dataset_feeds_loader(src, tmp_path):
    from wmplan.data.loader import WindowLoader

    ds, _ = _import(src, tmp_path / "out")
    loader = WindowLoader(ds, context=2, horizon=1, batch_size=2, seed=0, drop_remainder=False)
    batches = list(loader.epoch(0))
    # windows of 3 frames: 2 in traj_a (4 frames), 1 in traj_b, 3 in traj_c
    assert loader.num_windows == 6 == sum(b["start"].size for b in batches)
    assert fmt.Dataset(tmp_path / "out").num_frames == 12
