"""Batched pure-JAX ray-cast renderer for MJX scenes.

Every pixel casts one primary ray from the camera; the nearest geom hit is coloured by its
rgba (or the floor's tile pattern) with Lambert shading from one directional light plus
ambient, and misses show a sky gradient. There is no rasteriser, no shadows, no textures.
Because it is plain JAX it runs inside the same jitted program as the MJX physics and is
vmapped over environments by the callers (`jax.vmap(render, in_axes=(None, 0, ...))`, or
with a batched `mjx.Model` for per-episode scenes).

Intersection. `mujoco.mjx.ray` casts one ray; vmapping it over 4096 rays works, but it
lays its per-geom work out as [rays, geoms] (the short geom axis innermost, so XLA's
vectorised loops run over ~10 elements) and it has no cylinder function in MuJoCo 3.17.
This module instead transforms all rays into all geom frames at once and runs its own
closed-form kernels on [geoms, rays] arrays (the long ray axis innermost), one kernel per
geom type. Planes, spheres, ellipsoids and boxes follow mjx.ray's semantics (an origin
inside a sphere, ellipsoid or box sees the inside of its surface); capsules and cylinders
use entry-point-only tests (Quilez's capsule: two square roots where mjx.ray takes
three), so a camera inside a capsule or cylinder sees through it. Hit attributes (pose,
size, colour, type) are fetched with one one-hot matmul per image instead of per-ray
gathers. Meshes fall back to mjx's private per-triangle `_ray_mesh`, which is slow;
heightfields are not rendered (mjx.ray does not support them either).

Measured on this project's CPU machine (2 cores, shared with other jobs at load 5-6, so
ranges over two sessions; jax 0.10.2 CPU, XLA_FLAGS=--xla_cpu_use_fusion_emitters=false),
`jit(vmap(render))` over 16 environments at 64x64, median of 15-21 runs after warm-up, ms
per batch of 16 (frames/s); "boxes" = floor + 9 boxes, "manipulator" = dm_control's, 21
geoms of which 10 capsules and a cylinder:

  ======================================  ======================  ======================
  renderer                                boxes                   manipulator
  ======================================  ======================  ======================
  vmap(mjx.ray) over rays + own cylinder  19-57 ms (280-840)      152-154 ms (~105)
  this module                             8.5-12 ms (1370-1880)   23-30 ms (530-710)
  this module + one mjx.step per frame    108 ms (150)            80 ms (200)
  ======================================  ======================  ======================

The first two rows share everything after the hit search, so they compare the casts alone.
With physics in the loop the MJX step (collisions, solver) dominates, not the renderer.

Callers must know:

* `camera`, `width`, `height`, `body_exclude` and whether `floor_tiles` / `fog_distance`
  are given are static (mark them `static_argnames` when jitting `render` directly);
  `light_dir`, `ambient`, `floor_extent`, `fog_distance` values and the tile colours are
  traced, so changing them does not recompile.
* Models without any `<material>` render fine here, but plain `mjx.ray` (MuJoCo 3.17)
  crashes on them (it indexes the empty `mat_rgba`); add a material if you also use
  `mjx.ray` directly, e.g. for range sensors.
* Geoms with alpha 0 (geom rgba, or material rgba when a material is set) are invisible;
  other alphas are drawn opaque.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import ray as mjx_ray

from wmplan.envs.ray_kernels import KERNELS

# Full f32 products: on GPUs the default precision rounds f32 matmul inputs to TF32 (10-bit
# mantissa), which moves metre-scale geom positions by millimetres and breaks hit tests.
_EXACT = jax.lax.Precision.HIGHEST

_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
_SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
_CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
_ELLIPSOID = int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)
_CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
_BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
_MESH = int(mujoco.mjtGeom.mjGEOM_MESH)
# Order of the type one-hot columns in the per-geom attribute table.
_TYPES = (_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _BOX, _CYLINDER, _MESH)

# Sky gradient by the ray direction's z: horizon colour at z <= 0, zenith colour at z = 1.
_SKY_HORIZON = (0.78, 0.84, 0.90)
_SKY_ZENITH = (0.32, 0.52, 0.82)
# MuJoCo's default geom rgba; a geom with a material and this rgba shows the material's.
_DEFAULT_RGBA = (0.5, 0.5, 0.5, 1.0)
# Floor grid: points within this fraction of a tile from a tile edge are darkened.
_GRID_WIDTH = 0.04
_GRID_DARKEN = 0.8
_MINVAL = mujoco.mjMINVAL


# -- rays -------------------------------------------------------------------------------
def _camera_dirs(cam_xmat: jax.Array, fovy_deg, width: int, height: int) -> jax.Array:
    """f32 [3, height * width] unit world directions through the pixel centres."""
    tan_y = jnp.tan(jnp.deg2rad(jnp.asarray(fovy_deg, jnp.float32)) / 2)
    tan_x = tan_y * (width / height)  # square pixels
    # Pixel centres in normalised device coordinates, u right and v up, row 0 on top.
    u = (np.arange(width, dtype=np.float32) + 0.5) / width * 2 - 1
    v = 1 - (np.arange(height, dtype=np.float32) + 0.5) / height * 2
    uu, vv = np.meshgrid(u, v)  # [H, W] each
    local = jnp.stack(
        [
            jnp.asarray(uu.reshape(-1)) * tan_x,
            jnp.asarray(vv.reshape(-1)) * tan_y,
            -jnp.ones(height * width, jnp.float32),
        ]
    )  # [3, R] in the camera frame, which looks along its -z
    dirs = jnp.matmul(cam_xmat, local, precision=_EXACT)
    return dirs / jnp.linalg.norm(dirs, axis=0, keepdims=True)


def camera_rays(
    cam_xpos: jax.Array, cam_xmat: jax.Array, fovy_deg, width: int, height: int
) -> tuple[jax.Array, jax.Array]:
    """World-frame rays through the pixel centres of a pinhole camera.

    Args:
      cam_xpos: f32 [3] camera position.
      cam_xmat: f32 [3, 3] camera orientation, columns = the camera's x (right), y (up) and
        z axes in world coordinates; the MuJoCo camera looks along its -z.
      fovy_deg: vertical field of view in degrees, float or f32 [].
      width: image width in pixels (static).
      height: image height in pixels (static).

    Returns:
      (origins f32 [height * width, 3], unit directions f32 [height * width, 3]), row-major
      with row 0 the top of the image.
    """
    cam_xpos = jnp.asarray(cam_xpos, jnp.float32)
    cam_xmat = jnp.asarray(cam_xmat, jnp.float32)
    if cam_xpos.shape != (3,):
        raise ValueError(f"cam_xpos must have shape [3], got {cam_xpos.shape}")
    if cam_xmat.shape != (3, 3):
        raise ValueError(f"cam_xmat must have shape [3, 3], got {cam_xmat.shape}")
    if width < 1 or height < 1:
        raise ValueError(f"width and height must be >= 1, got {width}x{height}")
    dirs = _camera_dirs(cam_xmat, fovy_deg, width, height).T
    return jnp.broadcast_to(cam_xpos, dirs.shape), dirs


def _visible(m: mjx.Model) -> jax.Array:
    """bool [G]: mjx.ray's rule that fully transparent geoms (or materials) are skipped."""
    vis = m.geom_rgba[:, 3] != 0
    if m.mat_rgba.shape[0] == 0:  # no materials: every geom_matid is -1
        return vis
    mat_alpha = m.mat_rgba[jnp.maximum(m.geom_matid, 0), 3]
    return jnp.where(m.geom_matid >= 0, mat_alpha != 0, vis)


def _cast(
    m: mjx.Model, d: mjx.Data, pnt: jax.Array, dirs: jax.Array, body_exclude: int
) -> tuple[jax.Array, jax.Array]:
    """Nearest hit of rays from `pnt` f32 [3] along `dirs` f32 [3, R].

    Returns:
      (distance f32 [R], inf for a miss; geom id i32 [R], -1 for a miss)
    """
    # Static filter as mjx.ray with its defaults (flg_static, no group mask).
    keep = np.asarray(m.geom_bodyid) != body_exclude
    types = np.asarray(m.geom_type)
    vis = _visible(m)
    rows, ids = [], []
    for geom_type, kernel in KERNELS.items():
        (sel,) = np.nonzero(keep & (types == geom_type))
        if sel.size == 0:
            continue
        xmat = d.geom_xmat[sel]  # [n, 3, 3] local-to-world
        lp = jnp.einsum("nji,nj->in", xmat, pnt - d.geom_xpos[sel], precision=_EXACT)[
            ..., None
        ]  # [3, n, 1]
        # Local directions as broadcast multiply-adds rather than a dot: XLA then fuses
        # them into the kernel's loop and never writes the [3, n, R] array to memory
        # (measured 2-3x faster per kernel than an einsum).
        lv = [sum(xmat[:, j, i, None] * dirs[j] for j in range(3)) for i in range(3)]
        size = m.geom_size[sel].T[..., None]  # [3, n, 1]
        rows.append(jnp.where(vis[sel][:, None], kernel(size, lp, lv), jnp.inf))
        ids.append(np.asarray(sel, np.int32))
    num_rays = dirs.shape[1]
    if rows:
        all_dist = jnp.concatenate(rows)  # [N, R]
        dist = jnp.min(all_dist, axis=0)
        # The id of the row that attains the minimum (the largest id on exact ties): two
        # plain reductions, cheaper on CPU than XLA's variadic argmin reduce.
        row_ids = jnp.asarray(np.concatenate(ids))[:, None]
        gid = jnp.max(jnp.where(all_dist == dist, row_ids, -1), axis=0)
    else:
        dist = jnp.full(num_rays, jnp.inf)
        gid = jnp.full(num_rays, -1, jnp.int32)

    (mesh,) = np.nonzero(keep & (types == _MESH))
    if mesh.size:
        xmat = d.geom_xmat[mesh]
        lp = jnp.einsum("nji,nj->ni", xmat, pnt - d.geom_xpos[mesh], precision=_EXACT)  # [n, 3]
        lv = jnp.einsum("nji,jr->rni", xmat, dirs, precision=_EXACT)  # [R, n, 3]
        mdist, mgid = jax.vmap(lambda vec: mjx_ray._ray_mesh(m, mesh, m.geom_size[mesh], lp, vec))(
            lv
        )  # [R, 1] each
        mdist = jnp.where(vis[mgid[:, 0]], mdist[:, 0], jnp.inf)
        closer = mdist < dist
        dist = jnp.where(closer, mdist, dist)
        gid = jnp.where(closer, mgid[:, 0].astype(jnp.int32), gid)
    return dist, jnp.where(jnp.isinf(dist), -1, gid)


# -- shading ----------------------------------------------------------------------------
def _geom_table(m: mjx.Model, d: mjx.Data) -> jax.Array:
    """f32 [G, 25] per-geom attributes: xmat (9), xpos (3), size (3), rgb (3), type (7)."""
    rgba = m.geom_rgba
    rgb = rgba[:, :3]
    if m.mat_rgba.shape[0]:
        # MuJoCo shows the material's colour when the geom's rgba was left at the default.
        matid = m.geom_matid
        use_mat = (matid >= 0) & jnp.all(rgba == jnp.asarray(_DEFAULT_RGBA), axis=-1)
        rgb = jnp.where(use_mat[:, None], m.mat_rgba[jnp.maximum(matid, 0), :3], rgb)
    types = np.asarray(m.geom_type)
    onehot = (types[:, None] == np.asarray(_TYPES)[None, :]).astype(np.float32)
    return jnp.concatenate(
        [
            d.geom_xmat.reshape(-1, 9),
            d.geom_xpos,
            m.geom_size,
            rgb,
            jnp.asarray(onehot),
        ],
        axis=1,
    )


def _local_normal(is_type: dict[int, jax.Array], s: jax.Array, p: jax.Array) -> jax.Array:
    """Outward surface normal (unnormalised) at local hit points.

    Args:
      is_type: geom type -> bool [R], the hit geom's type.
      s: f32 [3, R] sizes of the hit geoms.
      p: f32 [3, R] hit points in the hit geom's frame.

    Returns:
      f32 [3, R]; zeros for meshes, which the caller replaces.
    """
    zero, one = jnp.zeros_like(p[0]), jnp.ones_like(p[0])
    x, y, z = p[0], p[1], p[2]
    plane = (zero, zero, one)
    sphere = (x, y, z)
    capsule = (x, y, z - jnp.clip(z, -s[1], s[1]))
    inv = [1.0 / jnp.maximum(s[i] * s[i], _MINVAL) for i in range(3)]
    ellipsoid = (x * inv[0], y * inv[1], z * inv[2])
    # Box: the face whose plane the point lies closest to.
    e = [jnp.abs(jnp.abs(p[i]) - s[i]) for i in range(3)]
    on_x = (e[0] <= e[1]) & (e[0] <= e[2])
    on_y = ~on_x & (e[1] <= e[2])
    on_z = ~on_x & ~on_y
    box = tuple(jnp.where(on, jnp.sign(p[i]), 0.0) for i, on in enumerate((on_x, on_y, on_z)))
    # Cylinder: cap or round side, whichever surface the point lies closer to.
    on_cap = jnp.abs(jnp.abs(z) - s[1]) < jnp.abs(jnp.sqrt(x * x + y * y) - s[0])
    cylinder = (jnp.where(on_cap, 0.0, x), jnp.where(on_cap, 0.0, y), jnp.where(on_cap, z, 0.0))
    normal = (zero, zero, zero)
    for geom_type, n in (
        (_PLANE, plane),
        (_SPHERE, sphere),
        (_CAPSULE, capsule),
        (_ELLIPSOID, ellipsoid),
        (_BOX, box),
        (_CYLINDER, cylinder),
    ):
        normal = tuple(jnp.where(is_type[geom_type], a, b) for a, b in zip(n, normal, strict=True))
    return jnp.stack(normal)


def _sky(dirs: jax.Array) -> jax.Array:
    """f32 [3, R] sky colour for unit ray directions f32 [3, R]."""
    up = jnp.clip(dirs[2], 0.0, 1.0)
    horizon = jnp.asarray(_SKY_HORIZON)[:, None]
    return horizon + (jnp.asarray(_SKY_ZENITH)[:, None] - horizon) * up


def _floor_colour(xy: jax.Array, tiles: jax.Array, extent) -> jax.Array:
    """f32 [3, R] tile colour, with grid lines, at world points xy f32 [2, R]."""
    num = tiles.shape[0]
    f = (xy + extent) / (2 * extent) * num  # in tile units
    idx = jnp.clip(jnp.floor(f), 0, num - 1).astype(jnp.int32)
    colour = tiles.reshape(num * num, 3)[idx[0] * num + idx[1]].T
    frac = f - jnp.floor(f)
    near_edge = jnp.any(jnp.minimum(frac, 1 - frac) < _GRID_WIDTH, axis=0)
    return colour * jnp.where(near_edge, _GRID_DARKEN, 1.0)


def render(
    m: mjx.Model,
    d: mjx.Data,
    camera: int,
    width: int,
    height: int,
    *,
    floor_tiles: jax.Array | None = None,
    floor_extent: float = 1.0,
    body_exclude: int = -1,
    light_dir=(-0.3, 0.2, -1.0),
    ambient: float = 0.35,
    fog_distance: float | None = None,
) -> jax.Array:
    """Renders one RGB image of the MJX state `d` from camera `camera`.

    Args:
      m: MJX model (its geom fields may be per-episode replacements, see `base.Scene`).
      d: MJX data whose geom and camera poses are current: `mjx.forward` and `mjx.step`
        update both, but `mjx.kinematics` alone leaves `cam_xpos`/`cam_xmat` stale (the
        cameras are placed by mjx's `smooth.camlight`).
      camera: MuJoCo camera id (static); uses `d.cam_xpos`, `d.cam_xmat`, `m.cam_fovy`.
      width: image width (static).
      height: image height (static).
      floor_tiles: optional f32 [T, T, 3] in [0, 1]; plane geoms then show this square tile
        pattern (with faint grid lines) instead of their rgba.
      floor_extent: the pattern covers world x, y in [-extent, extent]; tile (i, j) is at
        i = floor((x + extent) / (2 extent) T), j likewise from y, clipped to [0, T - 1].
      body_exclude: body id whose geoms rays ignore (e.g. a robot's own egocentric
        camera), or -1 (static).
      light_dir: direction the directional light travels, f32 [3]; normalised here.
      ambient: ambient light fraction in [0, 1].
      fog_distance: optional; blends towards the sky colour by 1 - exp(-distance / this).

    Returns:
      u8 [height, width, 3] image, row 0 at the top.

    Raises:
      ValueError: for a camera or body id out of range, a bad size, or `floor_tiles` not of
        shape [T, T, 3].
    """
    if not 0 <= camera < m.ncam:
        raise ValueError(f"camera must be a camera id in [0, {m.ncam}), got {camera}")
    if not -1 <= body_exclude < m.nbody:
        raise ValueError(f"body_exclude must be -1 or a body id < {m.nbody}, got {body_exclude}")
    if width < 1 or height < 1:
        raise ValueError(f"width and height must be >= 1, got {width}x{height}")
    if floor_tiles is not None:
        floor_tiles = jnp.asarray(floor_tiles, jnp.float32)
        shape = floor_tiles.shape
        if len(shape) != 3 or shape[0] != shape[1] or shape[2] != 3:
            raise ValueError(f"floor_tiles must have shape [T, T, 3], got {shape}")

    pnt = d.cam_xpos[camera]
    dirs = _camera_dirs(d.cam_xmat[camera], m.cam_fovy[camera], width, height)  # [3, R]
    dist, gid = _cast(m, d, pnt, dirs, body_exclude)
    hit = gid >= 0
    t = jnp.where(hit, dist, 0.0)
    p_world = pnt[:, None] + t * dirs  # [3, R]

    # One one-hot matmul fetches every hit geom's attributes ([25, G] @ [G, R]); misses get
    # zeros and are overwritten by the sky below.
    onehot = (gid[None, :] == jnp.arange(m.ngeom)[:, None]).astype(jnp.float32)
    attrs = jnp.matmul(_geom_table(m, d).T, onehot, precision=_EXACT)  # [25, R]
    xmat = attrs[0:9].reshape(3, 3, -1)  # [3, 3, R], local-to-world
    rel = p_world - attrs[9:12]
    # Per-ray 3x3 products written out, not as einsums: XLA would lower those to batched
    # dots of 3x3 matrices, which are slow on CPU.
    p_local = jnp.stack([sum(xmat[j, i] * rel[j] for j in range(3)) for i in range(3)])
    is_type = {ty: attrs[18 + k] > 0.5 for k, ty in enumerate(_TYPES)}
    n_local = _local_normal(is_type, attrs[12:15], p_local)
    normal = jnp.stack([sum(xmat[i, j] * n_local[j] for j in range(3)) for i in range(3)])
    normal = jnp.where(is_type[_MESH], -dirs, normal)  # no analytic normal: face the viewer
    normal = normal / jnp.maximum(jnp.linalg.norm(normal, axis=0), _MINVAL)
    # Two-sided: a surface seen from behind is lit as its front.
    normal = jnp.where(jnp.sum(normal * dirs, axis=0) > 0, -normal, normal)

    base = attrs[15:18]
    if floor_tiles is not None:
        tiles = _floor_colour(p_world[0:2], floor_tiles, floor_extent)
        base = jnp.where(is_type[_PLANE], tiles, base)
    light = jnp.asarray(light_dir, jnp.float32)
    light = light / jnp.linalg.norm(light)
    lambert = jnp.maximum(-jnp.matmul(light, normal, precision=_EXACT), 0.0)  # [R]
    colour = base * (ambient + (1.0 - ambient) * lambert)
    sky = _sky(dirs)
    if fog_distance is not None:
        fog = 1.0 - jnp.exp(-t / fog_distance)
        colour = colour * (1.0 - fog) + sky * fog
    colour = jnp.where(hit, colour, sky)
    image = jnp.round(jnp.clip(colour, 0.0, 1.0) * 255).astype(jnp.uint8)
    return image.T.reshape(height, width, 3)
