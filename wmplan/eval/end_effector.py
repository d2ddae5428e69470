"""Where is the pusher? Its table position estimated from a `push` frame's pixels.

Used to score action-conditioned video prediction (CompACT Fig. 10: correct vs incorrect
end-effector positions in predicted frames) without a learned detector: the pusher is the
only blue thing on the table (`push.py`: sphere and finger rgba (0.15, 0.3, 0.85); the block
is red, the table tan, and the only other bluish pixels, the sky strip at the top of the
frame, are grey-blue).

1. Blue weight per pixel: ``w = max(0, B - max(R, G) - threshold)`` (u8 units; the pusher
   scores 40-130 under the renderer's shading, sky ~10-15, table and block < 0). A soft
   weight, not a hard mask, so a blurred predicted pusher still has a centroid.
2. Centroid (u, v) of the weights in pixel coordinates (column, row; pixel centres at
   i + 0.5), "found" when the total weight reaches `min_weight`.
3. Back-projection: the ray through (u, v) of the env's fixed pinhole camera (the renderer's
   convention, `render._camera_dirs`) meets the horizontal plane z = `height`. The blob's
   centroid is the image of a point above the sphere centre (the finger rises 7 cm from it),
   nearly the same point wherever the pusher is, so a fixed plane height is the right
   model; `fit` finds it by least squares from frames with known positions (closed form:
   the intersection is linear in the height).

The estimate is biased where the block hides part of the pusher (a pusher just behind the
block, seen from the camera at -y); `tests/eval/test_end_effector.py` measures the error on
true rendered frames.
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

DEFAULT_HEIGHT = 0.048  # plane height (m) of the blob centroid, fitted on 32 and 64 px frames
THRESHOLD = 25.0  # u8 units of B - max(R, G) that count as not blue


@dataclasses.dataclass(frozen=True)
class PusherLocator:
    """Pusher position from pixels for one `push` camera and image size (module docstring).

    Attributes:
      cam_pos: f32 [3] camera position (world).
      cam_mat: f32 [3, 3] camera orientation, columns = its x (right), y (up), z axes.
      fovy: vertical field of view, degrees.
      image_size: S of the S x S frames.
      height: z of the plane the centroid is back-projected onto (m).
      threshold: blue weight offset (u8 units).
      min_weight: total blue weight for "found".
    """

    cam_pos: np.ndarray
    cam_mat: np.ndarray
    fovy: float
    image_size: int
    height: float = DEFAULT_HEIGHT
    threshold: float = THRESHOLD
    min_weight: float = 20.0

    @classmethod
    def for_env(cls, env, **kwargs) -> PusherLocator:
        """The locator of a `PushEnv`'s fixed camera at its configured image size."""
        model = env.mj_model
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        cam = env._camera
        return cls(
            cam_pos=np.array(data.cam_xpos[cam], np.float64),
            cam_mat=np.array(data.cam_xmat[cam], np.float64).reshape(3, 3),
            fovy=float(env.config.fovy),
            image_size=int(env.config.image_size),
            **kwargs,
        )

    # -- pixels -------------------------------------------------------------------------
    def weights(self, images: np.ndarray) -> np.ndarray:
        """u8 [..., S, S, 3] -> f32 [..., S, S] blue weights."""
        x = np.asarray(images, np.float32)
        return np.maximum(x[..., 2] - np.maximum(x[..., 0], x[..., 1]) - self.threshold, 0.0)

    def centroid(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Blue centroids f32 [..., 2] (column, row in pixels; NaN where not found) and
        found bool [...] of u8 [..., S, S, 3] images."""
        w = self.weights(images)
        total = w.sum((-2, -1))
        idx = np.arange(w.shape[-1], dtype=np.float64) + 0.5
        with np.errstate(invalid="ignore", divide="ignore"):
            col = (w.sum(-2) * idx).sum(-1) / total
            row = (w.sum(-1) * idx).sum(-1) / total
        found = total >= self.min_weight
        uv = np.stack([col, row], -1)
        return np.where(found[..., None], uv, np.nan), found

    # -- geometry -----------------------------------------------------------------------
    def _rays(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(a, b) f64 [..., 2] with table point = a + h b on the plane z = h."""
        s = self.image_size
        tan_y = math.tan(math.radians(self.fovy) / 2)
        u = np.asarray(uv[..., 0], np.float64) / s * 2 - 1
        v = 1 - np.asarray(uv[..., 1], np.float64) / s * 2
        local = np.stack([u * tan_y, v * tan_y, -np.ones_like(u)], -1)  # square pixels
        d = local @ self.cam_mat.T  # world directions [..., 3]
        b = d[..., :2] / d[..., 2:3]
        a = self.cam_pos[:2] - self.cam_pos[2] * b
        return a, b

    def to_table(self, uv: np.ndarray) -> np.ndarray:
        """Pixel positions f [..., 2] (column, row) -> table (x, y) f64 [..., 2] on z =
        `height`."""
        a, b = self._rays(uv)
        return a + self.height * b

    def project(self, xyz: np.ndarray) -> np.ndarray:
        """World points f [..., 3] -> pixel positions f64 [..., 2] (column, row)."""
        rel = (np.asarray(xyz, np.float64) - self.cam_pos) @ self.cam_mat  # camera frame
        tan_y = math.tan(math.radians(self.fovy) / 2)
        u = rel[..., 0] / (-rel[..., 2] * tan_y)
        v = rel[..., 1] / (-rel[..., 2] * tan_y)
        s = self.image_size
        return np.stack([(u + 1) / 2 * s, (1 - v) / 2 * s], -1)

    def locate(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pusher (x, y) f64 [..., 2] (NaN where not found) and found bool [...] from u8
        [..., S, S, 3] frames."""
        uv, found = self.centroid(images)
        return self.to_table(uv), found

    def fit(self, images: np.ndarray, xy: np.ndarray) -> PusherLocator:
        """The locator with `height` fitted (least squares) to frames u8 [M, S, S, 3] whose
        true pusher positions are xy f [M, 2]; frames with no blue blob are left out.

        Raises:
          ValueError naming `images` when no frame shows the pusher.
        """
        uv, found = self.centroid(images)
        if not found.any():
            raise ValueError("images: no frame shows the blue pusher; cannot fit the height")
        a, b = self._rays(uv[found])
        r = np.asarray(xy, np.float64)[found] - a
        height = float(np.sum(r * b) / np.sum(b * b))
        return dataclasses.replace(self, height=height)
