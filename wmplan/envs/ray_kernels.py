"""Closed-form ray-geom intersection kernels of the renderer (`render.py`), one per geom
type, on [geoms, rays] arrays.

Each takes the geoms' sizes `s` and the ray origin in their frames `p` (f32 [3, n, 1]) and
the ray directions in their frames `v` (f32 [3, n, R], unit length), and returns the hit
distance f32 [n, R], inf for no hit. Rays are the last (contiguous) axis so that XLA's
vectorised loops run over thousands of rays, not over a handful of geoms. `KERNELS` maps a
MuJoCo geom type to its kernel.
"""

from __future__ import annotations

import jax.numpy as jnp
import mujoco

MINVAL = mujoco.mjMINVAL


def _safe_div(x, y):
    # As mjx's math.safe_div: a zero denominator gives a huge, finite quotient.
    return x / jnp.where(y == 0, MINVAL, y)


def hit_plane(s, p, v):
    x = -_safe_div(p[2], v[2])
    ok = (v[2] <= -MINVAL) & (x >= 0)  # front face only, as mjx.ray
    for i in (0, 1):  # size <= 0 means infinite along that axis
        ok &= (s[i] <= 0) | (jnp.abs(p[i] + x * v[i]) <= s[i])
    return jnp.where(ok, x, jnp.inf)


def _first_root(a, b, c):
    """Smallest non-negative root of a x^2 + 2 b x + c = 0, inf if none."""
    det = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(det, 0.0))
    x0, x1 = _safe_div(-b - sq, a), _safe_div(-b + sq, a)
    x = jnp.where(x0 >= 0, x0, x1)
    return jnp.where((det >= MINVAL) & (x >= 0), x, jnp.inf)


def hit_sphere(s, p, v):
    b = p[0] * v[0] + p[1] * v[1] + p[2] * v[2]
    c = p[0] * p[0] + p[1] * p[1] + p[2] * p[2] - s[0] * s[0]
    return _first_root(1.0, b, c)


def hit_ellipsoid(s, p, v):
    inv = [1.0 / jnp.maximum(s[i] * s[i], MINVAL) for i in range(3)]
    a = sum(inv[i] * v[i] * v[i] for i in range(3))
    b = sum(inv[i] * v[i] * p[i] for i in range(3))
    c = sum(inv[i] * p[i] * p[i] for i in range(3)) - 1.0
    return _first_root(a, b, c)


def hit_box(s, p, v):
    # Slab method: inside all three slabs between the last entry and the first exit.
    near, far = -jnp.inf, jnp.inf
    for i in range(3):
        inv = _safe_div(1.0, v[i])  # one division per axis instead of two
        t0 = (-s[i] - p[i]) * inv
        t1 = (s[i] - p[i]) * inv
        near = jnp.maximum(near, jnp.minimum(t0, t1))
        far = jnp.minimum(far, jnp.maximum(t0, t1))
    ok = (near <= far) & (far >= 0)
    return jnp.where(ok, jnp.where(near >= 0, near, far), jnp.inf)


def _side_entry(s, p, v):
    """Entry into the infinite cylinder of radius s[0] around z.

    Returns (distance, z there, ray parallel to the axis, ray meets the cylinder), each
    [n, R]. The entry distance is negative when the origin is inside the cylinder.
    """
    a = v[0] * v[0] + v[1] * v[1]
    b = v[0] * p[0] + v[1] * p[1]
    c = p[0] * p[0] + p[1] * p[1] - s[0] * s[0]
    det = b * b - a * c
    parallel = a < MINVAL
    t = (-b - jnp.sqrt(jnp.maximum(det, 0.0))) / jnp.where(parallel, 1.0, a)
    return t, p[2] + t * v[2], parallel, det >= 0


def _end_sign(z, parallel, vz):
    # The end a ray meets first: the one on the side where it enters the infinite cylinder,
    # or, for rays along the axis, the one facing the ray.
    return jnp.where(parallel, -jnp.sign(vz), jnp.where(z >= 0, 1.0, -1.0))


def hit_capsule(s, p, v):
    # Quilez's capsule test in the local frame: the round side at the entry point into the
    # infinite cylinder, else the hemisphere at the end where that entry lies. Exact for
    # origins outside the capsule.
    r, h = s[0], s[1]
    t, z, parallel, meets = _side_entry(s, p, v)
    body = ~parallel & meets & (jnp.abs(z) <= h) & (t >= 0)
    dz = p[2] - _end_sign(z, parallel, v[2]) * h  # origin relative to that end's centre
    b = p[0] * v[0] + p[1] * v[1] + dz * v[2]
    c = p[0] * p[0] + p[1] * p[1] + dz * dz - r * r
    det = b * b - c
    tc = -b - jnp.sqrt(jnp.maximum(det, 0.0))
    cap = (parallel | meets) & (det >= 0) & (tc >= 0)
    return jnp.where(body, t, jnp.where(cap, tc, jnp.inf))


def hit_cylinder(s, p, v):
    # As the capsule with flat caps. mjx.ray (MuJoCo 3.17) has no cylinder function, so
    # without this cylinders would be invisible.
    r, h = s[0], s[1]
    t, z, parallel, meets = _side_entry(s, p, v)
    body = ~parallel & meets & (jnp.abs(z) <= h) & (t >= 0)
    tc = _safe_div(_end_sign(z, parallel, v[2]) * h - p[2], v[2])
    qx, qy = p[0] + tc * v[0], p[1] + tc * v[1]
    cap = (parallel | meets) & (tc >= 0) & (qx * qx + qy * qy <= r * r)
    return jnp.where(body, t, jnp.where(cap, tc, jnp.inf))


KERNELS = {
    int(mujoco.mjtGeom.mjGEOM_PLANE): hit_plane,
    int(mujoco.mjtGeom.mjGEOM_SPHERE): hit_sphere,
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): hit_capsule,
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): hit_ellipsoid,
    int(mujoco.mjtGeom.mjGEOM_BOX): hit_box,
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): hit_cylinder,
}
