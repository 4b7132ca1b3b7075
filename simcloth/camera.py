"""The observation camera: the one owner of the pixel <-> table mapping.

World frame: the table is the plane z = 0, +z up, metres. The default camera looks straight down from
(0, 0, 1.5) with a 45 degree vertical field of view and +y pointing up in the image, so image column grows
with world x and image row grows with world -y.

Normalised image coordinates (the action space) are u = column, v = row in [-1, 1]; u = -1 is the left edge
of the image and v = -1 the top edge. The pixel index of a normalised coordinate a on an H-pixel axis is
``int((a + 1) * H / 2)`` (REFERENCE §3), and pixel p's centre is ``(p + 0.5) * 2 / H - 1``.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from clothwm.config import check


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Pinhole camera aimed at the table. Square images; ``fov_deg`` is the full field of view."""

    eye: tuple[float, float, float] = (0.0, 0.0, 1.5)
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov_deg: float = 45.0

    def __post_init__(self):
        check(0.0 < self.fov_deg < 170.0, "fov_deg", f"must be in (0, 170), got {self.fov_deg}")
        check(self.eye[2] > 0.0, "eye", "the camera must be above the table (eye z > 0)")


class Camera:
    """Pixel <-> table mapping and the ray basis shared by the renderer.

    All methods accept NumPy or JAX arrays and are jit-safe.
    """

    def __init__(self, cfg: CameraConfig = CameraConfig()):
        self.cfg = cfg
        eye = np.asarray(cfg.eye, np.float64)
        fwd = np.asarray(cfg.target, np.float64) - eye
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, np.asarray(cfg.up, np.float64))
        if np.linalg.norm(right) < 1e-8:
            raise ValueError("camera 'up' must not be parallel to the viewing direction")
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        self.eye = eye.astype(np.float32)
        self.forward = fwd.astype(np.float32)
        self.right = right.astype(np.float32)
        self.up = up.astype(np.float32)
        self.tan_half = np.float32(math.tan(math.radians(cfg.fov_deg) / 2.0))

    def ray(self, uv):
        """Unnormalised ray direction through normalised image coordinates ``uv`` (..., 2)."""
        u, v = uv[..., 0:1], uv[..., 1:2]
        return self.forward + self.tan_half * (u * self.right - v * self.up)

    def uv_to_table(self, uv):
        """Table point (..., 3) with z = 0 seen at normalised image coordinates ``uv`` (..., 2)."""
        d = self.ray(uv)
        t = -self.eye[2] / d[..., 2:3]
        return self.eye + t * d

    def point_to_uv(self, p):
        """Normalised image coordinates (..., 2) of world points ``p`` (..., 3)."""
        rel = p - self.eye
        depth = jnp.sum(rel * self.forward, axis=-1, keepdims=True)
        x = jnp.sum(rel * self.right, axis=-1, keepdims=True) / (depth * self.tan_half)
        y = jnp.sum(rel * self.up, axis=-1, keepdims=True) / (depth * self.tan_half)
        return jnp.concatenate([x, -y], axis=-1)

    @staticmethod
    def uv_to_pixel(uv, size: int):
        """Integer pixel (column, row) of normalised coordinates, REFERENCE §3's ``int((a + 1) * H / 2)``."""
        return jnp.clip(jnp.floor((uv + 1.0) * size / 2.0), 0, size - 1).astype(jnp.int32)

    @staticmethod
    def pixel_to_uv(pix, size: int):
        """Normalised coordinates of pixel centres (column, row)."""
        return (jnp.asarray(pix, jnp.float32) + 0.5) * 2.0 / size - 1.0

    def table_half_extent(self) -> float:
        """Half the side of the table square seen by the default top-down camera (≈0.62 m)."""
        return float(self.eye[2] * self.tan_half)
