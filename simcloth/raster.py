"""Orthographic top-down rasterisation of the cloth onto a fixed table grid, for the flattening metrics.

The grid is R x R square cells over the table square [-half_extent, half_extent]^2. Cell (row, col) has its centre
at x = -half_extent + (col + 0.5) * cell, y = half_extent - (row + 0.5) * cell: row 0 is the +y edge and columns
grow with +x, the same orientation as the camera images. A cell is occupied when any cloth triangle's xy projection
covers its centre (edge-function test, edges inclusive, either winding), so stacked layers count once and
coverage = occupancy.sum() * cell_area. Cloth outside the grid is not counted.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from simcloth.render import check_triangles

wp.set_module_options({"enable_backward": False})  # nothing differentiates through them; adjoints cost compile time

#: Height written to cells no triangle covers.
EMPTY_HEIGHT = -1.0


@wp.kernel
def _clear(occupancy: wp.array3d(dtype=wp.uint8), height: wp.array3d(dtype=float)):
    e, r, c = wp.tid()
    occupancy[e, r, c] = wp.uint8(0)
    height[e, r, c] = EMPTY_HEIGHT


@wp.func
def _edge(a: wp.vec2, b: wp.vec2, p: wp.vec2) -> float:
    return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])


@wp.kernel
def _raster(
    positions: wp.array(dtype=wp.vec3),
    tris: wp.array2d(dtype=wp.int32),
    num_particles: int,
    half_extent: float,
    cell: float,
    res: int,
    occupancy: wp.array3d(dtype=wp.uint8),
    height: wp.array3d(dtype=float),
):
    e, f = wp.tid()
    base = e * num_particles
    pa = positions[base + tris[f, 0]]
    pb = positions[base + tris[f, 1]]
    pc = positions[base + tris[f, 2]]
    if not (wp.isfinite(pa) and wp.isfinite(pb) and wp.isfinite(pc)):
        return
    a = wp.vec2(pa[0], pa[1])
    b = wp.vec2(pb[0], pb[1])
    c = wp.vec2(pc[0], pc[1])
    area = _edge(a, b, c)
    if wp.abs(area) < 1.0e-14:
        return  # edge-on (vertical) triangles cover no area of their own
    orient = wp.sign(area)

    # Cells whose centres fall inside the triangle's bounding box; clamp in float before the int cast.
    fres = float(res)
    c_lo = wp.clamp(wp.ceil((wp.min(a[0], wp.min(b[0], c[0])) + half_extent) / cell - 0.5), 0.0, fres)
    c_hi = wp.clamp(wp.floor((wp.max(a[0], wp.max(b[0], c[0])) + half_extent) / cell - 0.5), -1.0, fres - 1.0)
    r_lo = wp.clamp(wp.ceil((half_extent - wp.max(a[1], wp.max(b[1], c[1]))) / cell - 0.5), 0.0, fres)
    r_hi = wp.clamp(wp.floor((half_extent - wp.min(a[1], wp.min(b[1], c[1]))) / cell - 0.5), -1.0, fres - 1.0)

    for r in range(int(r_lo), int(r_hi) + 1):
        y = half_extent - (float(r) + 0.5) * cell
        for col in range(int(c_lo), int(c_hi) + 1):
            p = wp.vec2(-half_extent + (float(col) + 0.5) * cell, y)
            w0 = orient * _edge(b, c, p)
            w1 = orient * _edge(c, a, p)
            w2 = orient * _edge(a, b, p)
            if w0 >= 0.0 and w1 >= 0.0 and w2 >= 0.0:
                z = (w0 * pa[2] + w1 * pb[2] + w2 * pc[2]) / (w0 + w1 + w2)
                occupancy[e, r, col] = wp.uint8(1)
                wp.atomic_max(height, e, r, col, z)


class TopDownRaster:
    """Orthographic top-down rasterisation of the cloth triangles onto a fixed table grid."""

    def __init__(
        self,
        triangles: np.ndarray,
        num_envs: int,
        num_particles: int,
        half_extent: float = 0.8,
        resolution: int = 400,
        device=None,
    ):
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs: must be a positive integer, got {num_envs!r}")
        if not isinstance(num_particles, (int, np.integer)) or num_particles < 3:
            raise ValueError(f"num_particles: must be an integer >= 3, got {num_particles!r}")
        if not half_extent > 0.0:
            raise ValueError(f"half_extent: must be > 0, got {half_extent!r}")
        if not isinstance(resolution, (int, np.integer)) or resolution < 1:
            raise ValueError(f"resolution: must be a positive integer, got {resolution!r}")
        tris = check_triangles(triangles, num_particles)
        self.num_envs = int(num_envs)
        self.num_particles = int(num_particles)
        self.num_triangles = int(tris.shape[0])
        self.half_extent = float(half_extent)
        self.resolution = int(resolution)
        self.cell = 2.0 * self.half_extent / self.resolution
        self.cell_area: float = self.cell**2
        self.device = wp.get_device(device)
        self._tris = wp.array(tris, dtype=wp.int32, device=self.device)

    def rasterize(self, positions: wp.array, occupancy: wp.array, height: wp.array) -> None:
        """Fill ``occupancy`` (E, R, R) uint8 and ``height`` (E, R, R) float32 (max cloth z, -1 where empty)."""
        E, R, dev = self.num_envs, self.resolution, self.device
        expect = [
            ("positions", positions, wp.vec3, (E * self.num_particles,)),
            ("occupancy", occupancy, wp.uint8, (E, R, R)),
            ("height", height, wp.float32, (E, R, R)),
        ]
        for name, a, dtype, shape in expect:
            if not isinstance(a, wp.array) or a.dtype != dtype or tuple(a.shape) != shape or a.device != dev:
                got = (f"{wp.types.type_repr(a.dtype)} {tuple(a.shape)} on {a.device}"
                       if isinstance(a, wp.array) else type(a).__name__)
                raise ValueError(f"{name}: expected a {wp.types.type_repr(dtype)} wp.array of shape {shape} "
                                 f"on {dev}, got {got}")
        wp.launch(_clear, dim=(E, R, R), outputs=[occupancy, height], device=dev)
        wp.launch(
            _raster,
            dim=(E, self.num_triangles),
            inputs=[positions, self._tris, self.num_particles, self.half_extent, self.cell, R],
            outputs=[occupancy, height],
            device=dev,
        )

    def rasterize_numpy(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``positions`` (E, N, 3) -> (occupancy (E, R, R) uint8, height (E, R, R) float32)."""
        E, N, R = self.num_envs, self.num_particles, self.resolution
        pos = np.asarray(positions, np.float32)
        if pos.shape != (E, N, 3):
            raise ValueError(f"positions: expected shape ({E}, {N}, 3), got {pos.shape}")
        with wp.ScopedDevice(self.device):
            p = wp.array(pos.reshape(-1, 3), dtype=wp.vec3)
            occ = wp.empty((E, R, R), dtype=wp.uint8)
            h = wp.empty((E, R, R), dtype=wp.float32)
        self.rasterize(p, occ, h)
        return occ.numpy(), h.numpy()

    def coverage_numpy(self, occupancy: np.ndarray) -> np.ndarray:
        """Covered table area (m^2) per env from an (E, R, R) occupancy grid."""
        return np.asarray(occupancy).reshape(occupancy.shape[0], -1).sum(axis=1) * self.cell_area
