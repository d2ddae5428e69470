"""render: camera rays, hits and colours on tiny hand-built scenes, cylinders, tiles, vmap.

Scene states come from MuJoCo's C `mj_forward` (+ `mjx.put_data`), so only the renderer is
compiled here. Expected colours follow from the shading rule: a surface with normal n and
colour c shows round(255 c (ambient + (1 - ambient) max(0, -l . n))), l the unit light.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from PIL import Image

from wmplan.envs import render
from wmplan.eval.plots import save_image_grid

_LIGHT = np.array([-0.3, 0.2, -1.0]) / np.linalg.norm([-0.3, 0.2, -1.0])
_AMBIENT = 0.35
# Brightness factor of an upward-facing surface under the default light: 0.35 + 0.65 * 0.941.
_UP = _AMBIENT + (1 - _AMBIENT) * -_LIGHT[2]

# A red box on a floor whose colour comes from its material (the geom keeps the default
# rgba), seen by a camera 2 m above looking straight down (image up = world +y).
_BOX_XML = """
<mujoco>
  <asset><material name="floor_mat" rgba="0.2 0.6 0.2 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.1" material="floor_mat"/>
    <body name="box" pos="0 0 0.1">
      <freejoint/>
      <geom type="box" size="0.2 0.2 0.1" rgba="1 0 0 1"/>
    </body>
    <camera name="top" pos="0 0 2" xyaxes="1 0 0 0 1 0"/>
  </worldbody>
</mujoco>
"""

# A red sphere 3 m in front of (below) a camera at the origin with the identity frame; the
# cylinder body stands far off to the side. No material and no floor.
_SPHERE_XML = """
<mujoco>
  <worldbody>
    <body name="ball" pos="0 0 -3">
      <freejoint/>
      <geom type="sphere" size="0.3" rgba="1 0 0 1"/>
    </body>
    <body name="post" pos="0 0 -3">
      <geom type="cylinder" size="0.25 0.5" pos="20 0 0" rgba="0 0 1 1"/>
    </body>
    <camera name="eye" pos="0 0 0"/>
  </worldbody>
</mujoco>
"""

# A yellow cylinder standing upright under a top camera, and one lying along y under a
# second camera; a free body (MJX needs a degree of freedom) sits out of view.
_CYLINDER_XML = """
<mujoco>
  <asset><material name="unused" rgba="1 1 1 1"/></asset>
  <worldbody>
    <geom type="cylinder" size="0.3 0.2" pos="0 0 0" rgba="1 1 0 1"/>
    <geom type="cylinder" size="0.2 0.6" pos="5 0 0" euler="90 0 0" rgba="0 1 1 1"/>
    <body pos="50 0 0"><freejoint/><geom type="sphere" size="0.1"/></body>
    <camera name="above" pos="0 0 2" xyaxes="1 0 0 0 1 0"/>
    <camera name="above_lying" pos="5 0 2" xyaxes="1 0 0 0 1 0"/>
  </worldbody>
</mujoco>
"""

# A plane (for the tile pattern) under a top camera; the free body sits out of view.
_TILE_XML = """
<mujoco>
  <worldbody>
    <geom type="plane" size="2 2 0.1"/>
    <body pos="50 0 0"><freejoint/><geom type="sphere" size="0.1"/></body>
    <camera name="above" pos="0 0 2" xyaxes="1 0 0 0 1 0"/>
  </worldbody>
</mujoco>
"""

# One geom of every analytic type mjx.ray supports, seen obliquely, to compare hits.
_MIXED_XML = """
<mujoco>
  <asset><material name="m" rgba="0.7 0.7 0.7 1"/></asset>
  <worldbody>
    <geom type="plane" size="3 3 0.1" material="m"/>
    <geom type="box" size="0.2 0.3 0.2" pos="-0.6 0 0.2" euler="0 0 30" rgba="1 0 0 1"/>
    <geom type="capsule" size="0.1 0.25" pos="0.6 0 0.3" euler="40 20 0" rgba="0 0 1 1"/>
    <geom type="ellipsoid" size="0.3 0.1 0.15" pos="0 -0.6 0.15" rgba="1 0 1 1"/>
    <body pos="0 0 0.2"><freejoint/><geom type="sphere" size="0.2" rgba="0 1 0 1"/></body>
    <camera name="oblique" pos="0 -2.2 1.6" xyaxes="1 0 0 0 0.6 0.8"/>
  </worldbody>
</mujoco>
"""


def _scene(xml: str, qpos=None):
    """(mj_model, mjx model, mjx data after forward kinematics)."""
    mj_model = mujoco.MjModel.from_xml_string(xml)
    mj_data = mujoco.MjData(mj_model)
    if qpos is not None:
        mj_data.qpos[:] = qpos
    mujoco.mj_forward(mj_model, mj_data)
    return mj_model, mjx.put_model(mj_model), mjx.put_data(mj_model, mj_data)


def _expected(rgb, factor=_UP):
    return np.round(255 * np.asarray(rgb) * factor)


@pytest.fixture(scope="module")
def box_scene():
    return _scene(_BOX_XML)


# camera, width, height and the keyword switches are static; everything else is traced.
_render = jax.jit(
    render.render,
    static_argnums=(2, 3, 4),
    static_argnames=("body_exclude", "fog_distance"),
)


def test_camera_rays_identity_frame():
    # 5x5, fovy 90: the centre pixel looks straight along -z; pixel centres of the top row
    # sit at v = 1 - 1/5 = 0.8 in units of tan(45 deg) = 1, i.e. direction (0, 0.8, -1)/|.|.
    origins, dirs = render.camera_rays(jnp.array([1.0, 2.0, 3.0]), jnp.eye(3), 90.0, 5, 5)
    origins, dirs = np.asarray(origins), np.asarray(dirs)
    assert origins.shape == dirs.shape == (25, 3)
    np.testing.assert_allclose(origins, np.tile([1.0, 2.0, 3.0], (25, 1)))
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(dirs[12], [0.0, 0.0, -1.0], atol=1e-7)
    np.testing.assert_allclose(dirs[2], np.array([0.0, 0.8, -1.0]) / np.hypot(0.8, 1), atol=1e-6)
    # row-major: index 10 is the left pixel of the middle row (x = -0.8, y = 0)
    np.testing.assert_allclose(dirs[10], np.array([-0.8, 0.0, -1.0]) / np.hypot(0.8, 1), atol=1e-6)


def test_camera_rays_follow_the_camera_frame():
    # A camera turned to look along world +x (its -z axis): columns are x_cam, y_cam, z_cam.
    xmat = jnp.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    _, dirs = render.camera_rays(jnp.zeros(3), xmat, 60.0, 3, 3)
    np.testing.assert_allclose(np.asarray(dirs)[4], [1.0, 0.0, 0.0], atol=1e-7)
    with pytest.raises(ValueError, match="cam_xmat"):
        render.camera_rays(jnp.zeros(3), jnp.eye(4), 60.0, 3, 3)


def test_box_on_floor_centre_red_corner_floor(box_scene):
    _, m, d = box_scene
    image = np.asarray(_render(m, d, 0, 32, 24))
    assert image.dtype == np.uint8 and image.shape == (24, 32, 3)
    # Centre: the box's top face (normal up). Corner: the floor, coloured by its material.
    np.testing.assert_allclose(image[12, 16], _expected([1, 0, 0]), atol=1)
    np.testing.assert_allclose(image[0, 0], _expected([0.2, 0.6, 0.2]), atol=1)


def test_body_exclude_hides_the_body(box_scene):
    mj_model, m, d = box_scene
    box = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, "box")
    image = np.asarray(_render(m, d, 0, 32, 24, body_exclude=box))
    np.testing.assert_allclose(image[12, 16], _expected([0.2, 0.6, 0.2]), atol=1)


def test_sphere_centred_and_moves_with_its_body():
    # Focal length in pixels: (24 / 2) / tan(22.5 deg) = 28.97; moving the sphere 0.5 m along
    # x at 3 m depth shifts its image by 28.97 * 0.5 / 3 = 4.83 columns to the right.
    qpos0 = np.array([0, 0, -3, 1, 0, 0, 0], np.float64)
    qpos1 = qpos0 + np.array([0.5, 0, 0, 0, 0, 0, 0])
    _, m, d0 = _scene(_SPHERE_XML, qpos0)
    _, _, d1 = _scene(_SPHERE_XML, qpos1)

    def column(image):
        mask = image[..., 0].astype(int) - image[..., 1] > 80  # red, not sky
        assert mask.sum() > 10
        return np.nonzero(mask)[1].mean(), np.nonzero(mask)[0].mean()

    col0, row0 = column(np.asarray(_render(m, d0, 0, 32, 24)))
    col1, row1 = column(np.asarray(_render(m, d1, 0, 32, 24)))
    assert abs(col0 - 15.5) < 0.3 and abs(row0 - 11.5) < 0.3
    assert abs(col1 - col0 - 4.83) < 0.6 and abs(row1 - row0) < 0.3


def test_cylinders_are_visible_with_lit_caps_and_sides():
    # 15x15 images: the middle pixel's ray is exactly the camera's -z, so it runs exactly
    # along the upright cylinder's axis (the kernel's parallel-ray branch).
    _, m, d = _scene(_CYLINDER_XML)
    top = np.asarray(_render(m, d, 0, 15, 15))
    # The upright cylinder's flat top cap faces up, lit like a floor.
    np.testing.assert_allclose(top[7, 7], _expected([1, 1, 0]), atol=1)
    np.testing.assert_allclose(top[7, 9], _expected([1, 1, 0]), atol=1)
    # Plain mjx.ray (MuJoCo 3.17) does not see it: this is why render has its own kernel.
    _, gid = mjx.ray(m, d, d.cam_xpos[0], jnp.array([0.0, 0.0, -1.0]))
    assert int(gid) == -1
    # Radius 0.3 at 1.8 m: the disk spans 2 * 0.3 / 1.8 / (2 tan(22.5 deg)) * 15 = 6.0 px.
    cap = np.abs(top.astype(int) - _expected([1, 1, 0])).max(axis=-1) <= 1
    assert 5 <= cap[7].sum() <= 7
    # The lying cylinder (axis along y) shows its round side from above; right under the
    # camera its normal points straight up, so that pixel is as bright as the cap.
    lying = np.asarray(_render(m, d, 1, 15, 15))
    np.testing.assert_allclose(lying[7, 7], _expected([0, 1, 1]), atol=1)
    # Off the axis the side tilts away from the viewer; towards +x it faces the light
    # (which travels towards -x) more, towards -x less.
    assert lying[7, 8, 1] > lying[7, 7, 1] > lying[7, 6, 1]
    # It is long along image columns (y: 1.2 m) and narrow along rows (x: 0.4 m).
    seen = lying[..., 0] < 100  # cyan, not sky
    assert seen[:, 7].sum() > 2 * seen[7, :].sum()


def test_floor_tiles_colour_the_plane():
    # 2x2 tiles over [-1, 1]^2; tile (i, j) from (x, y). The top camera (fovy 45, 2 m up)
    # sees x, y in [-0.83, 0.83]; image up is +y, right is +x.
    _, m, d = _scene(_TILE_XML)
    tiles = np.array([[[1, 0, 0], [0, 1, 0]], [[0, 0, 1], [1, 1, 0]]], np.float32)
    image = np.asarray(_render(m, d, 0, 15, 15, floor_tiles=jnp.asarray(tiles)))
    for (row, col), (i, j) in {
        (3, 3): (0, 1),
        (11, 11): (1, 0),
        (3, 11): (1, 1),
        (11, 3): (0, 0),
    }.items():
        np.testing.assert_allclose(image[row, col], _expected(tiles[i, j]), atol=1)
    # The middle column looks at x = 0 exactly, a tile edge, so it is a darker grid line.
    np.testing.assert_allclose(image[3, 7], _expected(tiles[1, 1], _UP * 0.8), atol=1)
    with pytest.raises(ValueError, match="floor_tiles"):
        _render(m, d, 0, 15, 15, floor_tiles=jnp.zeros((2, 3, 3)))


def test_traced_shading_arguments_do_not_recompile(box_scene):
    _, m, d = box_scene
    fn = jax.jit(
        lambda m, d, ambient, light: render.render(m, d, 0, 8, 8, ambient=ambient, light_dir=light)
    )
    dark = np.asarray(fn(m, d, 0.1, jnp.array([0.0, 0.0, 1.0])))
    bright = np.asarray(fn(m, d, 0.9, jnp.array([0.0, 0.0, -1.0])))
    assert fn._cache_size() == 1
    # Light from below leaves only the ambient term on the box top: 255 * 0.1 = 25.5.
    assert abs(int(dark[4, 4, 0]) - 26) <= 1 and int(bright[4, 4, 0]) == 255


def test_vmap_over_states_matches_single_calls():
    _, m, d0 = _scene(_SPHERE_XML, [0, 0, -3, 1, 0, 0, 0])
    _, _, d1 = _scene(_SPHERE_XML, [-0.6, 0.4, -2.5, 1, 0, 0, 0])
    batch = jax.tree.map(lambda a, b: jnp.stack([a, b]), d0, d1)
    images = np.asarray(jax.jit(jax.vmap(lambda d: render.render(m, d, 0, 16, 12)))(batch))
    assert images.shape == (2, 12, 16, 3) and images.dtype == np.uint8
    assert np.abs(images[0].astype(int) - images[1]).max() > 100  # the sphere moved
    for k, d in enumerate((d0, d1)):
        single = np.asarray(_render(m, d, 0, 16, 12))
        assert np.abs(images[k].astype(int) - single).max() <= 1


def test_hits_match_mjx_ray_on_every_analytic_type():
    _, m, d = _scene(_MIXED_XML)
    _, dirs = render.camera_rays(d.cam_xpos[0], d.cam_xmat[0], m.cam_fovy[0], 24, 24)
    ref_dist, ref_gid = jax.jit(jax.vmap(lambda v: mjx.ray(m, d, d.cam_xpos[0], v)))(dirs)
    dist, gid = jax.jit(lambda: render._cast(m, d, d.cam_xpos[0], dirs.T, -1))()
    ref_gid, gid = np.asarray(ref_gid), np.asarray(gid)
    assert len(set(ref_gid.tolist())) == 6  # sky, plane and all four objects are in view
    np.testing.assert_array_equal(gid, ref_gid)
    hit = gid >= 0
    np.testing.assert_allclose(np.asarray(dist)[hit], np.asarray(ref_dist)[hit], atol=1e-3)


def test_fog_and_bad_arguments(box_scene):
    _, m, d = box_scene
    clear = np.asarray(_render(m, d, 0, 8, 8)).astype(int)
    foggy = np.asarray(_render(m, d, 0, 8, 8, fog_distance=0.5)).astype(int)
    # 1.8 m away with fog distance 0.5 m: 1 - exp(-3.6) = 97% sky, so red fades to near grey.
    sky = np.round(255 * np.array(render._SKY_HORIZON))
    assert np.abs(foggy[4, 4] - sky).max() < 15 and np.abs(clear[4, 4] - sky).max() > 150
    with pytest.raises(ValueError, match="camera"):
        _render(m, d, 3, 8, 8)
    with pytest.raises(ValueError, match="body_exclude"):
        _render(m, d, 0, 8, 8, body_exclude=7)


def test_save_image_grid_layout_and_labels(tmp_path):
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (2, 3, 4, 5, 3), dtype=np.uint8)  # 2 rows, 3 columns
    path = save_image_grid(images, tmp_path / "sub" / "grid.png", scale=2, labels=["a", "b", "c"])
    grid = np.asarray(Image.open(path))
    # 3 tiles of 10 px + 4 gaps of 2 px wide; 2 tiles of 8 px + 3 gaps + one 12 px label band.
    assert grid.shape == (2 * 8 + 3 * 2 + 12, 3 * 10 + 4 * 2, 3)
    # Tile (1, 2) starts after the band, row 0 and three gaps; its pixels are upscaled 2x.
    y, x = 12 + 2 + 8 + 2, 2 + 2 * (10 + 2)
    np.testing.assert_array_equal(grid[y : y + 8 : 2, x : x + 10 : 2], images[1, 2])
    np.testing.assert_array_equal(grid[y + 1 : y + 8 : 2, x + 1 : x + 10 : 2], images[1, 2])
    assert (grid[:12] < 128).any()  # label text was drawn in the band
    assert not list(tmp_path.glob("sub/.tmp_*"))  # the temporary file was renamed away
    with pytest.raises(ValueError, match="labels"):
        save_image_grid(images, tmp_path / "x.png", labels=["a", "b"])
    with pytest.raises(ValueError, match="uint8"):
        save_image_grid(images.astype(np.float32), tmp_path / "x.png")


def test_save_image_grid_long_label_runs_over_empty_neighbours(tmp_path):
    images = np.full((1, 4, 8, 8, 3), 255, np.uint8)  # one row of 4 white 8 px tiles
    text = "a long caption"
    spill = np.asarray(
        Image.open(save_image_grid(images, tmp_path / "a.png", labels=[text, "", "", ""]))
    )
    cut = np.asarray(
        Image.open(save_image_grid(images, tmp_path / "b.png", labels=[text, "x", "", ""]))
    )
    ink = lambda grid, x0, x1: (grid[:12, x0:x1] < 128).any()  # noqa: E731
    second = slice(2 + 10, 2 + 10 + 8)  # the second tile's columns
    assert ink(spill, second.start, second.stop)  # the caption continues over the empty tile
    # With a caption of its own, the second tile shows only that ("x"), not the first's tail.
    np.testing.assert_array_equal(cut[:12, :10], spill[:12, :10])
    assert (cut[:12, second] != spill[:12, second]).any()
