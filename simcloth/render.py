"""Headless ray-cast renderer: rgb, depth and cloth mask for a batch of envs, in pure Warp kernels.

All envs share one triangle topology. Their cloth lives in one :class:`warp.Mesh` (one BVH) whose triangles are
grouped by env; env e's rays traverse only group e's subtree (``wp.mesh_get_group_root``). Grouping does the job a
per-env spatial offset would do, without shifting coordinates, so a batched render is bit-identical to rendering
each env alone and float32 precision does not degrade with the number of envs.

Per ray the first hit among the table plane z = 0, the cloth and up to ``max_boxes`` oriented boxes (gripper
fingers, gantry) wins. The cloth colour is chosen by the side of the triangle the ray hits: the front side is the
one the winding's normal points to (counter-clockwise seen from +z = front facing up).

Outputs, per env, of a square ``size`` image (u = column, v = row, as in :mod:`simcloth.camera`):

- ``rgb`` uint8: Lambert shading ``albedo * (ambient + intensity * max(0, n . l))`` with ``n`` facing the camera,
  written as ``round(255 * clamp(c, 0, 1))`` without gamma encoding. With ``supersample = k`` the colour is the
  mean of k x k rays on a regular grid inside the pixel.
- ``depth`` float32: distance in metres along the camera's forward axis to the first hit of the ray through the
  pixel centre; :data:`RenderConfig.far_depth` where that ray hits nothing.
- ``mask`` uint8: 1 where the pixel-centre ray's first hit is cloth (a box in front of the cloth hides it).

Depth and mask always come from the pixel-centre ray, so they do not change with ``supersample`` and they agree
with the camera's pixel <-> table mapping that actions use.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import warp as wp

from clothwm.config import check

wp.set_module_options({"enable_backward": False})  # nothing differentiates through them; adjoints cost compile time

#: Floats per box in the ``boxes`` array: centre xyz, rotation quaternion (w, x, y, z) as MuJoCo stores it,
#: half-extents xyz.
BOX_STRIDE = 10

#: Cloth up to this far below the table plane (m) still wins against the table, so cloth resting on the table
#: (or sinking into it by the contact margin) never flickers through.
CLOTH_BELOW_TABLE = 0.005

_NONE, _TABLE, _FRONT, _BACK, _BOX = 0, 1, 2, 3, 4


def _check_vec3(v, key: str) -> None:
    check(len(v) == 3 and all(np.isfinite(v)), key, f"must be 3 finite numbers, got {v}")


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Shading parameters. Lengths in metres, colours RGB in [0, 1] (written to uint8 without gamma)."""

    table_color: tuple[float, float, float] = (0.52, 0.52, 0.50)
    #: Relative brightness change of a checkerboard on the table, so the table is not flat (0 disables it).
    table_checker: float = 0.03
    #: Side of one checker tile (m).
    table_tile: float = 0.1
    ambient: float = 0.35
    #: Direction toward the light (need not be unit length); the default per-env light of ``render_numpy``.
    light_dir: tuple[float, float, float] = (0.3, -0.2, 1.0)
    light_intensity: float = 0.65
    #: Rays per pixel side for the colour (2 -> 4 rays averaged). Depth and mask use the pixel-centre ray.
    supersample: int = 1
    gripper_color: tuple[float, float, float] = (0.18, 0.18, 0.22)
    #: Depth written where the pixel-centre ray hits nothing; also the longest ray cast (m).
    far_depth: float = 10.0

    def __post_init__(self):
        for key in ("table_color", "gripper_color"):
            c = getattr(self, key)
            check(len(c) == 3 and all(0.0 <= x <= 1.0 for x in c), key, f"must be 3 values in [0, 1], got {c}")
        _check_vec3(self.light_dir, "light_dir")
        check(float(np.linalg.norm(self.light_dir)) > 1e-6, "light_dir", "must not be the zero vector")
        check(0.0 <= self.ambient <= 1.0, "ambient", f"must be in [0, 1], got {self.ambient}")
        check(self.light_intensity >= 0.0, "light_intensity", f"must be >= 0, got {self.light_intensity}")
        check(0.0 <= self.table_checker < 1.0, "table_checker", f"must be in [0, 1), got {self.table_checker}")
        check(self.table_tile > 0.0, "table_tile", f"must be > 0, got {self.table_tile}")
        check(
            isinstance(self.supersample, int) and 1 <= self.supersample <= 16,
            "supersample",
            f"must be an integer in [1, 16], got {self.supersample}",
        )
        check(self.far_depth > 0.0, "far_depth", f"must be > 0, got {self.far_depth}")

    def default_light(self) -> np.ndarray:
        """The (4,) light vector (unit direction toward the light, intensity) this config describes."""
        d = np.asarray(self.light_dir, np.float64)
        return np.concatenate([d / np.linalg.norm(d), [self.light_intensity]]).astype(np.float32)


def pack_boxes(centers, quats_wxyz, half_extents) -> np.ndarray:
    """Pack boxes (..., 3), (..., 4) quaternions (w, x, y, z), (..., 3) into the (..., BOX_STRIDE) float32 layout."""
    c = np.asarray(centers, np.float32)
    q = np.asarray(quats_wxyz, np.float32)
    h = np.asarray(half_extents, np.float32)
    if c.shape[-1] != 3 or q.shape[-1] != 4 or h.shape[-1] != 3:
        raise ValueError(f"pack_boxes: expected (...,3), (...,4), (...,3), got {c.shape}, {q.shape}, {h.shape}")
    lead = np.broadcast_shapes(c.shape[:-1], q.shape[:-1], h.shape[:-1])
    parts = [np.broadcast_to(a, lead + a.shape[-1:]) for a in (c, q, h)]
    return np.ascontiguousarray(np.concatenate(parts, axis=-1))


# ----------------------------------------------------------------------------------------------- kernels


@wp.kernel
def _copy_points(src: wp.array(dtype=wp.vec3), far: wp.vec3, dst: wp.array(dtype=wp.vec3)):
    # Non-finite particles are parked far away so one exploded env cannot poison the BVH refit.
    i = wp.tid()
    p = src[i]
    if wp.isfinite(p):
        dst[i] = p
    else:
        dst[i] = far


@wp.kernel
def _group_roots(mesh: wp.uint64, roots: wp.array(dtype=wp.int32)):
    e = wp.tid()
    roots[e] = wp.mesh_get_group_root(mesh, e)


@wp.func
def _box_hit(o: wp.vec3, d: wp.vec3, boxes: wp.array3d(dtype=float), e: int, b: int, t_max: float):
    """Slab test of ray (o, d) against box b of env e; returns (t, world normal), t = t_max when missed."""
    c = wp.vec3(boxes[e, b, 0], boxes[e, b, 1], boxes[e, b, 2])
    # MuJoCo order (w, x, y, z) -> Warp's (x, y, z, w).
    q = wp.normalize(wp.quat(boxes[e, b, 4], boxes[e, b, 5], boxes[e, b, 6], boxes[e, b, 3]))
    h = wp.vec3(boxes[e, b, 7], boxes[e, b, 8], boxes[e, b, 9])
    lo = wp.quat_rotate_inv(q, o - c)
    ld = wp.quat_rotate_inv(q, d)
    t_near = float(-1.0e30)
    t_far = float(1.0e30)
    n_local = wp.vec3(0.0)
    hit = bool(True)
    for k in range(3):
        if wp.abs(ld[k]) < 1.0e-12:
            if wp.abs(lo[k]) > h[k]:
                hit = False
        else:
            t1 = (-h[k] - lo[k]) / ld[k]
            t2 = (h[k] - lo[k]) / ld[k]
            tn = wp.min(t1, t2)
            tf = wp.max(t1, t2)
            if tn > t_near:
                t_near = tn
                n_local = wp.vec3(0.0)
                n_local[k] = -wp.sign(ld[k])
            t_far = wp.min(t_far, tf)
    # Only entries in front of the eye count: a camera inside a box sees through it.
    if hit and t_near <= t_far and t_near > 0.0 and t_near < t_max:
        return t_near, wp.quat_rotate(q, n_local)
    return t_max, wp.vec3(0.0)


@wp.func
def _trace(
    mesh: wp.uint64,
    root: int,
    o: wp.vec3,
    d: wp.vec3,
    boxes: wp.array3d(dtype=float),
    e: int,
    box_count: int,
    far: float,
):
    """First hit of the unit ray (o, d) for env e: (distance, kind, normal facing the ray)."""
    t_best = far
    kind = int(_NONE)
    n = wp.vec3(0.0)
    t_cloth_max = far
    if d[2] < 0.0:
        t_table = -o[2] / d[2]
        if t_table > 0.0 and t_table < far:
            t_best = t_table
            kind = _TABLE
            n = wp.vec3(0.0, 0.0, 1.0)
            t_cloth_max = wp.min(far, (o[2] + CLOTH_BELOW_TABLE) / -d[2])
    q = wp.mesh_query_ray(mesh, o, d, t_cloth_max, root)
    if q.result:
        t_best = q.t
        if wp.dot(q.normal, d) < 0.0:
            kind = _FRONT
            n = q.normal
        else:
            kind = _BACK
            n = -q.normal
    for b in range(box_count):
        tb, nb = _box_hit(o, d, boxes, e, b, t_best)
        if tb < t_best:
            t_best = tb
            kind = _BOX
            n = nb
    return t_best, kind, n


@wp.func
def _shade(
    kind: int,
    n: wp.vec3,
    p: wp.vec3,
    front: wp.vec3,
    back: wp.vec3,
    light: wp.vec4,
    table_color: wp.vec3,
    checker: float,
    tile: float,
    gripper_color: wp.vec3,
    ambient: float,
):
    if kind == _NONE:
        return wp.vec3(0.0)
    albedo = gripper_color
    if kind == _FRONT:
        albedo = front
    elif kind == _BACK:
        albedo = back
    elif kind == _TABLE:
        parity = (int(wp.floor(p[0] / tile)) + int(wp.floor(p[1] / tile))) & 1
        albedo = table_color * (1.0 + checker * (2.0 * float(parity) - 1.0))
    l_dir = wp.normalize(wp.vec3(light[0], light[1], light[2]))
    c = albedo * (ambient + light[3] * wp.max(wp.dot(n, l_dir), 0.0))
    return wp.vec3(wp.clamp(c[0], 0.0, 1.0), wp.clamp(c[1], 0.0, 1.0), wp.clamp(c[2], 0.0, 1.0))


@wp.kernel
def _render_kernel(
    mesh: wp.uint64,
    roots: wp.array(dtype=wp.int32),
    eye: wp.vec3,
    fwd: wp.vec3,
    right: wp.vec3,
    up: wp.vec3,
    tan_half: float,
    size: int,
    ss: int,
    front_color: wp.array(dtype=wp.vec3),
    back_color: wp.array(dtype=wp.vec3),
    light: wp.array(dtype=wp.vec4),
    boxes: wp.array3d(dtype=float),
    box_count: int,
    table_color: wp.vec3,
    checker: float,
    tile: float,
    gripper_color: wp.vec3,
    ambient: float,
    far: float,
    rgb: wp.array4d(dtype=wp.uint8),
    depth: wp.array3d(dtype=float),
    mask: wp.array3d(dtype=wp.uint8),
):
    e, row, col = wp.tid()
    root = roots[e]
    front = front_color[e]
    back = back_color[e]
    lt = light[e]

    # Pixel-centre ray: depth, mask, and the colour when not supersampling. Same formula as Camera.pixel_to_uv.
    u = (float(col) + 0.5) * 2.0 / float(size) - 1.0
    v = (float(row) + 0.5) * 2.0 / float(size) - 1.0
    d = wp.normalize(fwd + tan_half * (u * right - v * up))
    t, kind, n = _trace(mesh, root, eye, d, boxes, e, box_count, far)
    p = eye + t * d
    color = _shade(kind, n, p, front, back, lt, table_color, checker, tile, gripper_color, ambient)
    if kind == _NONE:
        depth[e, row, col] = far
    else:
        depth[e, row, col] = t * wp.dot(d, fwd)
    if kind == _FRONT or kind == _BACK:
        mask[e, row, col] = wp.uint8(1)
    else:
        mask[e, row, col] = wp.uint8(0)

    if ss > 1:
        acc = wp.vec3(0.0)
        sub = float(size * ss)
        mid = ss // 2
        for sy in range(ss):
            for sx in range(ss):
                if ss % 2 == 1 and sx == mid and sy == mid:
                    acc += color  # the centre sub-ray is the pixel-centre ray already traced
                else:
                    su = (float(col * ss + sx) + 0.5) * 2.0 / sub - 1.0
                    sv = (float(row * ss + sy) + 0.5) * 2.0 / sub - 1.0
                    sd = wp.normalize(fwd + tan_half * (su * right - sv * up))
                    st, sk, sn = _trace(mesh, root, eye, sd, boxes, e, box_count, far)
                    acc += _shade(sk, sn, eye + st * sd, front, back, lt, table_color, checker, tile,
                                  gripper_color, ambient)
        color = acc / float(ss * ss)

    for k in range(3):
        rgb[e, row, col, k] = wp.uint8(int(color[k] * 255.0 + 0.5))


# ----------------------------------------------------------------------------------------------- renderer


def _check_array(name: str, a, dtype, shape: tuple, device) -> None:
    if not isinstance(a, wp.array):
        raise TypeError(f"{name}: expected a wp.array, got {type(a).__name__}")
    if a.dtype != dtype:
        raise TypeError(f"{name}: expected dtype {wp.types.type_repr(dtype)}, got {wp.types.type_repr(a.dtype)}")
    if tuple(a.shape) != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {tuple(a.shape)}")
    if a.device != device:
        raise ValueError(f"{name}: expected an array on {device}, got one on {a.device}")


def check_triangles(triangles, num_particles: int) -> np.ndarray:
    """Validate a (F, 3) triangle index array against ``num_particles``; returns it as int32."""
    tris = np.asarray(triangles)
    if tris.ndim != 2 or tris.shape[1] != 3 or tris.shape[0] == 0:
        raise ValueError(f"triangles: expected a non-empty (F, 3) array, got shape {tris.shape}")
    if not np.issubdtype(tris.dtype, np.integer):
        raise TypeError(f"triangles: expected integer indices, got {tris.dtype}")
    if tris.min() < 0 or tris.max() >= num_particles:
        raise ValueError(f"triangles: indices must be in [0, {num_particles}), got [{tris.min()}, {tris.max()}]")
    return tris.astype(np.int32)


class ClothRenderer:
    """Renders E envs' cloth (plus table and boxes) in one launch. Build once, call :meth:`render` every frame.

    ``rest_positions`` (N, 3), e.g. the flat garment, shapes the BVH tree (refit keeps its topology, only the
    bounds follow the cloth), so pass it: without it the tree is built from the vertex numbering alone, which
    renders a 64 x 64 towel about 5x slower on CPU.
    """

    def __init__(
        self,
        triangles: np.ndarray,
        num_envs: int,
        num_particles: int,
        device=None,
        max_boxes: int = 4,
        cfg: RenderConfig = RenderConfig(),
        rest_positions: np.ndarray | None = None,
    ):
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs: must be a positive integer, got {num_envs!r}")
        if not isinstance(num_particles, (int, np.integer)) or num_particles < 3:
            raise ValueError(f"num_particles: must be an integer >= 3, got {num_particles!r}")
        if not isinstance(max_boxes, (int, np.integer)) or max_boxes < 0:
            raise ValueError(f"max_boxes: must be a non-negative integer, got {max_boxes!r}")
        tris = check_triangles(triangles, num_particles)
        self.cfg = cfg
        self.num_envs = int(num_envs)
        self.num_particles = int(num_particles)
        self.num_triangles = int(tris.shape[0])
        self.max_boxes = int(max_boxes)
        self.device = wp.get_device(device)
        E, N = self.num_envs, self.num_particles

        if rest_positions is None:
            rest = np.zeros((N, 3), np.float32)
            rest[:, 0] = np.arange(N, dtype=np.float32) * 1e-3
        else:
            rest = np.asarray(rest_positions, np.float32)
            if rest.shape != (N, 3) or not np.all(np.isfinite(rest)):
                raise ValueError(f"rest_positions: expected finite ({N}, 3), got shape {rest.shape}")
        indices = (tris[None, :, :] + (np.arange(E, dtype=np.int64) * N)[:, None, None]).astype(np.int32)
        groups = np.repeat(np.arange(E, dtype=np.int32), self.num_triangles)
        with wp.ScopedDevice(self.device):
            self._points = wp.array(np.tile(rest, (E, 1)), dtype=wp.vec3)
            self._indices = wp.array(indices.reshape(-1), dtype=wp.int32)
            self._groups = wp.array(groups, dtype=wp.int32)
            self._mesh = wp.Mesh(points=self._points, indices=self._indices, groups=self._groups)
            # Group roots are fixed by the tree topology, which refit never changes.
            self._roots = wp.empty(E, dtype=wp.int32)
            wp.launch(_group_roots, dim=E, inputs=[self._mesh.id], outputs=[self._roots])
            self._no_boxes = wp.zeros((E, 1, BOX_STRIDE), dtype=float)
        self._far_point = wp.vec3(1.0e6, 1.0e6, 1.0e6)

    def render(
        self,
        positions: wp.array,
        camera,
        size: int,
        front_color: wp.array,
        back_color: wp.array,
        light: wp.array,
        rgb: wp.array,
        depth: wp.array,
        mask: wp.array,
        boxes: wp.array | None = None,
        box_count: int = 0,
        supersample: int | None = None,
    ) -> None:
        """Render all envs into ``rgb`` (E,size,size,3) uint8, ``depth`` (E,size,size) float32, ``mask`` uint8.

        ``positions`` (E*N,) vec3; ``front_color``/``back_color`` (E,) vec3; ``light`` (E,) vec4 = direction
        toward the light (any length) and intensity; ``boxes`` (E, B, BOX_STRIDE) float32 with B <= max_boxes,
        of which the first ``box_count`` are drawn; ``supersample`` overrides the config's (e.g. for videos).
        """
        E, dev = self.num_envs, self.device
        if not isinstance(size, (int, np.integer)) or size < 1:
            raise ValueError(f"size: must be a positive integer, got {size!r}")
        ss = self.cfg.supersample if supersample is None else supersample
        if not isinstance(ss, (int, np.integer)) or not 1 <= ss <= 16:
            raise ValueError(f"supersample: must be an integer in [1, 16], got {ss!r}")
        _check_array("positions", positions, wp.vec3, (E * self.num_particles,), dev)
        _check_array("front_color", front_color, wp.vec3, (E,), dev)
        _check_array("back_color", back_color, wp.vec3, (E,), dev)
        _check_array("light", light, wp.vec4, (E,), dev)
        _check_array("rgb", rgb, wp.uint8, (E, size, size, 3), dev)
        _check_array("depth", depth, wp.float32, (E, size, size), dev)
        _check_array("mask", mask, wp.uint8, (E, size, size), dev)
        if boxes is None:
            if box_count != 0:
                raise ValueError(f"box_count: must be 0 when no boxes are given, got {box_count}")
            boxes = self._no_boxes
        else:
            if boxes.ndim != 3:
                raise ValueError(f"boxes: expected shape (E, B, {BOX_STRIDE}), got {tuple(boxes.shape)}")
            nb = boxes.shape[1]
            if nb > self.max_boxes:
                raise ValueError(f"boxes: holds {nb} boxes per env, more than max_boxes={self.max_boxes}")
            _check_array("boxes", boxes, wp.float32, (E, nb, BOX_STRIDE), dev)
            if not 0 <= box_count <= nb:
                raise ValueError(f"box_count: must be in [0, {nb}], got {box_count}")

        wp.launch(_copy_points, dim=positions.shape[0], inputs=[positions, self._far_point],
                  outputs=[self._points], device=dev)
        self._mesh.refit()
        cfg = self.cfg
        wp.launch(
            _render_kernel,
            dim=(E, size, size),
            inputs=[
                self._mesh.id, self._roots,
                wp.vec3(*camera.eye.tolist()), wp.vec3(*camera.forward.tolist()),
                wp.vec3(*camera.right.tolist()), wp.vec3(*camera.up.tolist()), float(camera.tan_half),
                int(size), int(ss), front_color, back_color, light, boxes, int(box_count),
                wp.vec3(*cfg.table_color), float(cfg.table_checker), float(cfg.table_tile),
                wp.vec3(*cfg.gripper_color), float(cfg.ambient), float(cfg.far_depth),
            ],
            outputs=[rgb, depth, mask],
            device=dev,
        )

    def render_numpy(
        self,
        positions: np.ndarray,
        camera,
        size: int,
        front_color,
        back_color,
        light=None,
        boxes=None,
        supersample: int | None = None,
    ) -> dict[str, np.ndarray]:
        """NumPy convenience around :meth:`render` (allocates per call: for tests and tools, not the hot loop).

        ``positions`` (E, N, 3); colours (E, 3) or (3,); ``light`` (E, 4) or (4,), default from the config;
        ``boxes`` (E, B, BOX_STRIDE) (see :func:`pack_boxes`), all drawn.
        """
        E, N = self.num_envs, self.num_particles
        pos = np.asarray(positions, np.float32)
        if pos.shape != (E, N, 3):
            raise ValueError(f"positions: expected shape ({E}, {N}, 3), got {pos.shape}")

        def per_env(name, a, width):
            a = np.asarray(a, np.float32)
            if a.shape == (width,):
                a = np.broadcast_to(a, (E, width))
            if a.shape != (E, width):
                raise ValueError(f"{name}: expected shape ({width},) or ({E}, {width}), got {a.shape}")
            return np.ascontiguousarray(a)

        light = self.cfg.default_light() if light is None else light
        with wp.ScopedDevice(self.device):
            args = dict(
                positions=wp.array(pos.reshape(-1, 3), dtype=wp.vec3),
                front_color=wp.array(per_env("front_color", front_color, 3), dtype=wp.vec3),
                back_color=wp.array(per_env("back_color", back_color, 3), dtype=wp.vec3),
                light=wp.array(per_env("light", light, 4), dtype=wp.vec4),
                rgb=wp.empty((E, size, size, 3), dtype=wp.uint8),
                depth=wp.empty((E, size, size), dtype=wp.float32),
                mask=wp.empty((E, size, size), dtype=wp.uint8),
            )
            box_count = 0
            if boxes is not None:
                b = np.asarray(boxes, np.float32)
                if b.ndim != 3 or b.shape[0] != E or b.shape[2] != BOX_STRIDE:
                    raise ValueError(f"boxes: expected shape ({E}, B, {BOX_STRIDE}), got {b.shape}")
                args["boxes"] = wp.array(b, dtype=wp.float32)
                box_count = b.shape[1]
        self.render(camera=camera, size=size, box_count=box_count, supersample=supersample, **args)
        return {k: args[k].numpy() for k in ("rgb", "depth", "mask")}
