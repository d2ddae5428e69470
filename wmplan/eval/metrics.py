"""Evaluation metrics: image quality (PSNR, SSIM) and trajectory errors (ATE, RPE).

ATE/RPE follow evo's definitions of the translation RMSE (ATE without alignment, RPE with a
one-frame delta), as CompACT's navigation evaluation uses them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _as_unit(images: jax.Array) -> jax.Array:
    """u8 [..., H, W, C] -> f32 in [0, 1]; float images are taken as already in [0, 1]."""
    if images.dtype == jnp.uint8:
        return images.astype(jnp.float32) / 255.0
    return images.astype(jnp.float32)


def psnr(a: jax.Array, b: jax.Array) -> jax.Array:
    """Peak signal-to-noise ratio in dB of images [..., H, W, C] (u8 or f32 in [0, 1]) -> [...]."""
    mse = jnp.mean(jnp.square(_as_unit(a) - _as_unit(b)), axis=(-3, -2, -1))
    return -10.0 * jnp.log10(jnp.maximum(mse, 1e-10))


def _gaussian_window(size: int = 11, sigma: float = 1.5) -> jax.Array:
    x = jnp.arange(size, dtype=jnp.float32) - (size - 1) / 2
    g = jnp.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def ssim(a: jax.Array, b: jax.Array, *, window: int = 11, sigma: float = 1.5) -> jax.Array:
    """Structural similarity (Wang et al. 2004; Gaussian window 11, sigma 1.5, K1 0.01, K2 0.03).

    Args:
      a, b: images [..., H, W, C] (u8, or f32 in [0, 1]); H, W >= `window`, else the window
        shrinks to the image.
    Returns:
      f32 [...]: SSIM averaged over pixels and channels (valid region only).
    """
    x, y = _as_unit(a), _as_unit(b)
    lead = x.shape[:-3]
    h, w, c = x.shape[-3:]
    size = min(window, h, w)
    g = _gaussian_window(size, sigma)
    x = x.reshape((-1, h, w, c))
    y = y.reshape((-1, h, w, c))

    def blur(z):  # separable Gaussian filter, 'VALID', per channel: [B, H, W, C]
        z = jnp.moveaxis(z, -1, 1).reshape((-1, 1, h, w))
        z = jax.lax.conv_general_dilated(z, g.reshape(1, 1, size, 1), (1, 1), "VALID")
        z = jax.lax.conv_general_dilated(z, g.reshape(1, 1, 1, size), (1, 1), "VALID")
        return z

    c1, c2 = 0.01**2, 0.03**2
    mx, my = blur(x), blur(y)
    sxx = blur(x * x) - mx**2
    syy = blur(y * y) - my**2
    sxy = blur(x * y) - mx * my
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx**2 + my**2 + c1) * (sxx + syy + c2))
    return s.reshape((x.shape[0], -1)).mean(-1).reshape(lead)


def ate(pred: jax.Array, gt: jax.Array) -> jax.Array:
    """Absolute trajectory error (translation RMSE, no alignment).

    Args: positions f32 [..., T, 2] or [..., T, 3] (x, y, yaw; yaw is ignored).
    Returns: f32 [...].
    """
    d = pred[..., :2] - gt[..., :2]
    return jnp.sqrt(jnp.mean(jnp.sum(d**2, -1), -1))


def rpe(pred: jax.Array, gt: jax.Array) -> jax.Array:
    """Relative pose error, translation RMSE over one-frame deltas.

    Args: positions f32 [..., T, 2] or [..., T, 3] (yaw ignored), T >= 2.
    Returns: f32 [...].
    """
    dp = jnp.diff(pred[..., :2], axis=-2)
    dg = jnp.diff(gt[..., :2], axis=-2)
    return jnp.sqrt(jnp.mean(jnp.sum((dp - dg) ** 2, -1), -1))
