"""Procedural garment meshes: a flat rest pose, which layer each particle is on, and named keypoints.

Towels and rectangles are single-layer regular grids. Shirts, long-sleeves, trousers and dresses start as a
2-D outline (a closed CCW ring of *pieces*: straight or curved runs between corners, each either a stitched
seam or a named opening). The outline is resampled at the particle spacing, its inside is triangulated once
with Triangle (boundary kept exactly as given, quality and max-area refinement so the interior spacing matches),
and the triangulation is used twice: the front layer (z = layer_gap) and the back layer (z = 0). Seam vertices
of the outline are one shared vertex (z = layer_gap / 2) so the layers are joined there; vertices inside an
opening are duplicated so the garment is open at the neck, hem, cuffs, waist, legs or armholes.

Everything is plain numpy + ``triangle`` and deterministic: the same parameters give bit-identical meshes.
"""

from __future__ import annotations

import dataclasses
import math
import numbers

import numpy as np
import triangle

KINDS = ("towel", "rect", "tshirt", "longsleeve", "trousers", "dress")

FRONT, BACK, SEAM = 0, 1, 2  # values of GarmentMesh.layer

# Triangle's refinement: no angle below _MIN_ANGLE_DEG, no triangle larger than _MAX_AREA * spacing**2.
# 0.65 s^2 (an equilateral triangle of side s has 0.433 s^2) was tuned so the mean interior edge length
# comes out close to the boundary spacing s.
_MIN_ANGLE_DEG = 30.0
_MAX_AREA = 0.65
_MAX_PARTICLES = 250_000  # guards against a typo'd spacing eating all memory
_CURVE_SAMPLES = 257  # dense polyline used to resample curved pieces by arc length


@dataclasses.dataclass(frozen=True, eq=False)
class GarmentMesh:
    """A flat cloth mesh in its rest pose (metres, centred at the origin, lying on the xy plane).

    ``+y`` is the garment's up (neck/waist), ``+x`` its left-to-right seen from above the front layer; keypoint
    names ending in ``_left`` are on the ``-x`` side. Front triangles (and towel triangles) are CCW seen from
    ``+z``, back triangles CW, so normals point outward. Arrays are read-only.
    """

    kind: str
    vertices: np.ndarray  # (N, 3) float32
    triangles: np.ndarray  # (F, 3) int32
    layer: np.ndarray  # (N,) int8: FRONT, BACK or SEAM (shared by both layers)
    keypoints: dict[str, int]
    params: dict[str, float]
    grid_shape: tuple[int, int] | None

    def __post_init__(self):
        for name in ("vertices", "triangles", "layer"):
            getattr(self, name).setflags(write=False)

    @property
    def num_particles(self) -> int:
        return int(self.vertices.shape[0])

    def edges(self) -> np.ndarray:
        """(M, 2) int32 unique undirected triangle edges, ``i < j``, rows sorted lexicographically."""
        return _unique_edges(self.triangles)[0]

    def area(self) -> float:
        """Flat area seen from above (m^2): the front/towel triangles only, so a garment counts once."""
        a = _signed_areas(self.vertices, self.triangles)
        return float(a[a > 0].sum())


# ----------------------------------------------------------------------------------------------- parameters

_TOWEL_SPACING = 0.40 / 63  # the 0.40 m, 64 x 64 benchmark towel (REFERENCE §1)
_GARMENT_SPACING = 0.0125  # a default garment has ~3-4k particles, like the 64 x 64 towel
_LAYER_GAP = 0.004

_DEFAULTS: dict[str, dict[str, float]] = {
    "towel": {"size": 0.40, "resolution": 64},
    "rect": {"width": 0.50, "height": 0.30, "spacing": _TOWEL_SPACING},
    "tshirt": {
        "body_width": 0.40, "body_length": 0.46, "sleeve_length": 0.15, "sleeve_width": 0.13,
        "sleeve_angle_deg": 20.0, "neck_width": 0.14, "neck_depth": 0.05, "shoulder_drop": 0.02,
        "spacing": _GARMENT_SPACING, "layer_gap": _LAYER_GAP,
    },
    "longsleeve": {
        "body_width": 0.36, "body_length": 0.44, "sleeve_length": 0.28, "sleeve_width": 0.12,
        "sleeve_angle_deg": 0.0, "neck_width": 0.13, "neck_depth": 0.05, "shoulder_drop": 0.02,
        "spacing": _GARMENT_SPACING, "layer_gap": _LAYER_GAP,
    },
    "trousers": {
        "waist_width": 0.34, "leg_length": 0.62, "leg_width": 0.15, "crotch_depth": 0.20, "flare": 0.02,
        "spacing": _GARMENT_SPACING, "layer_gap": _LAYER_GAP,
    },
    "dress": {
        "length": 0.68, "bust_width": 0.34, "waist_width": 0.29, "hem_width": 0.50, "waist_height": 0.27,
        "shoulder_width": 0.24, "neck_width": 0.13, "neck_depth": 0.08, "armhole_depth": 0.14,
        "spacing": _GARMENT_SPACING, "layer_gap": _LAYER_GAP,
    },
}

# Uniform ranges used by sample_params. Spacing, resolution and layer_gap stay at their defaults (they set the
# topology and particle count, which a batch shares). A (lo, hi, base) triple is a fraction of an already
# sampled parameter (or of a derived quantity, see _relative_base), so proportions stay consistent.
_RANGES: dict[str, dict[str, tuple]] = {
    "towel": {"size": (0.20, 0.70)},
    "rect": {"width": (0.25, 0.65), "height": (0.15, 0.45)},
    "tshirt": {
        "body_width": (0.32, 0.48), "body_length": (0.38, 0.56), "sleeve_length": (0.13, 0.20),
        "sleeve_width": (0.11, 0.15), "sleeve_angle_deg": (10.0, 28.0), "neck_width": (0.11, 0.17),
        "neck_depth": (0.03, 0.08), "shoulder_drop": (0.0, 0.04),
    },
    "longsleeve": {
        "body_width": (0.30, 0.44), "body_length": (0.36, 0.52), "sleeve_length": (0.20, 0.34),
        "sleeve_width": (0.10, 0.14), "sleeve_angle_deg": (0.0, 15.0), "neck_width": (0.10, 0.16),
        "neck_depth": (0.03, 0.07), "shoulder_drop": (0.0, 0.03),
    },
    "trousers": {
        "waist_width": (0.28, 0.40), "leg_length": (0.50, 0.75), "crotch_depth": (0.16, 0.26),
        "flare": (-0.02, 0.04), "leg_width": (0.50, 0.80, "outer_x"),
    },
    "dress": {
        "length": (0.55, 0.85), "bust_width": (0.30, 0.40), "waist_width": (0.80, 1.00, "bust_width"),
        "hem_width": (0.40, 0.70), "waist_height": (0.22, 0.32), "shoulder_width": (0.60, 0.72, "bust_width"),
        "neck_width": (0.40, 0.55, "shoulder_width"), "neck_depth": (0.05, 0.12), "armhole_depth": (0.11, 0.16),
    },
}
# Every sample is valid for any spacing <= _SAMPLE_MAX_SPACING (checked by the tests).
_SAMPLE_MAX_SPACING = 0.02


def _relative_base(name: str, p: dict[str, float]) -> float:
    if name == "outer_x":  # trousers: x of the outer leg corner, so the legs never overlap
        return p["waist_width"] / 2 + p["flare"]
    return p[name]


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"kind: unknown garment kind {kind!r}, expected one of {list(KINDS)}")


def default_params(kind: str) -> dict[str, float]:
    """The default parameters of ``kind`` (a fresh dict; sizes in metres, angles in degrees)."""
    _check_kind(kind)
    return dict(_DEFAULTS[kind])


def sample_params(kind: str, rng: np.random.Generator) -> dict[str, float]:
    """Random sizes and proportions for ``kind`` from the documented uniform ranges; always valid."""
    p = default_params(kind)
    for name, spec in _RANGES[kind].items():  # dict order puts every relative entry after its base
        value = float(rng.uniform(spec[0], spec[1]))
        p[name] = value * _relative_base(spec[2], p) if len(spec) == 3 else value
    return p


def make_garment(kind: str, params: dict | None = None, **overrides) -> GarmentMesh:
    """Build the flat mesh of ``kind``. ``params`` (default: ``default_params(kind)``, missing entries filled
    from it) and then ``overrides`` set the parameters; unknown names or invalid values raise ValueError."""
    _check_kind(kind)
    p = default_params(kind)
    for source in (params or {}), overrides:
        for name, value in source.items():
            p[name] = value
    p = _validated_numbers(kind, p)
    if kind == "towel":
        return _towel(p)
    if kind == "rect":
        return _rect(p)
    pieces, keypoints = _OUTLINES[kind](p)
    return _two_layer(kind, p, pieces, keypoints)


_MAY_BE_NONPOSITIVE = ("flare", "shoulder_drop", "sleeve_angle_deg")


def _validated_numbers(kind: str, p: dict) -> dict[str, float]:
    known = _DEFAULTS[kind]
    derived = {"towel": ("spacing", "layer_gap"), "rect": ("layer_gap",)}.get(kind, ())
    out = {}
    for name, value in p.items():
        if name not in known and name not in derived:
            raise ValueError(f"{kind}.{name}: unknown parameter, expected one of {sorted(known)}")
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
            raise ValueError(f"{kind}.{name}: must be a finite number, got {value!r}")
        out[name] = float(value)
    for name, value in out.items():
        if name in known and name not in _MAY_BE_NONPOSITIVE:
            _require(kind, name, value > 0, f"must be > 0, got {value!r}")
    if "shoulder_drop" in out:
        _require(kind, "shoulder_drop", out["shoulder_drop"] >= 0, "must be >= 0")
    if kind not in ("towel", "rect"):
        _require(kind, "spacing", out["spacing"] <= 0.05, "must be <= 0.05 m")
        _require(kind, "layer_gap", out["layer_gap"] <= 0.05, "must be <= 0.05 m")
    if kind == "towel":
        res = out["resolution"]
        _require(kind, "resolution", res == int(res) and 2 <= res <= 1024, "must be an integer in [2, 1024]")
        out["resolution"] = int(res)
        # Derived values may be passed back in (make_garment(kind, mesh.params)) but must agree.
        for name, value in (("spacing", out["size"] / (res - 1)), ("layer_gap", 0.0)):
            if name in out:
                _require(kind, name, math.isclose(out[name], value, rel_tol=1e-9, abs_tol=1e-12),
                         f"is derived ({value!r}) for towels; set size and resolution instead")
            out[name] = value
    if kind == "rect":
        if "layer_gap" in out:
            _require(kind, "layer_gap", out["layer_gap"] == 0.0, "must be 0 for single-layer rects")
        out["layer_gap"] = 0.0
        n = (out["width"] / out["spacing"] + 1) * (out["height"] / out["spacing"] + 1)
        _require(kind, "spacing", n <= _MAX_PARTICLES, f"too fine: ~{n:.0f} particles (max {_MAX_PARTICLES})")
        for name in ("width", "height"):
            _require(kind, name, out[name] >= out["spacing"], "must be >= spacing (at least 2 particles)")
    return out


def _require(kind: str, name: str, cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(f"{kind}.{name}: {msg}")


# ---------------------------------------------------------------------------------------------------- grids


def _towel(p: dict[str, float]) -> GarmentMesh:
    n = p["resolution"]
    return _grid_mesh("towel", p, n, n, p["size"], p["size"])


def _rect(p: dict[str, float]) -> GarmentMesh:
    cols = int(round(p["width"] / p["spacing"])) + 1
    rows = int(round(p["height"] / p["spacing"])) + 1
    return _grid_mesh("rect", p, rows, cols, p["width"], p["height"])


def _grid_mesh(kind: str, p: dict, rows: int, cols: int, width: float, height: float) -> GarmentMesh:
    """Regular grid; row 0 is the top edge (+y) and column 0 the left edge (-x), like the camera image.

    Cell diagonals alternate in a checkerboard so the mesh has no preferred shear direction.
    """
    x = np.linspace(-width / 2, width / 2, cols)
    y = np.linspace(height / 2, -height / 2, rows)
    xx, yy = np.meshgrid(x, y)
    vertices = np.stack([xx, yy, np.zeros_like(xx)], -1).reshape(-1, 3).astype(np.float32)
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    r, c = r.ravel(), c.ravel()
    tl, tr = r * cols + c, r * cols + c + 1
    bl, br = tl + cols, tr + cols
    flip = (r + c) % 2 == 1
    # CCW seen from +z (x right, y up): bottom-left -> bottom-right -> top-right -> top-left.
    t1 = np.where(flip[:, None], np.stack([bl, br, tl], 1), np.stack([bl, br, tr], 1))
    t2 = np.where(flip[:, None], np.stack([br, tr, tl], 1), np.stack([bl, tr, tl], 1))
    triangles = np.stack([t1, t2], 1).reshape(-1, 3).astype(np.int32)
    corners = {"corner_00": 0, "corner_01": cols - 1, "corner_10": (rows - 1) * cols,
               "corner_11": rows * cols - 1}
    return GarmentMesh(kind, vertices, triangles, np.zeros(rows * cols, np.int8), corners, dict(p), (rows, cols))


# ------------------------------------------------------------------------------------------------- outlines


@dataclasses.dataclass(frozen=True)
class _Piece:
    """A run of the outline from one corner to the next (the end is the next piece's start)."""

    points: np.ndarray  # (K, 2) polyline, K >= 2
    opening: str | None = None  # None: stitched seam


def _line(a, b, opening=None) -> _Piece:
    return _Piece(np.array([a, b], np.float64), opening)


def _mirror(pt) -> tuple[float, float]:
    return (-pt[0], pt[1])


def _half_ellipse_down(half_width: float, depth: float, y0: float) -> np.ndarray:
    """Neck curve from (+half_width, y0) down to (0, y0 - depth) and up to (-half_width, y0)."""
    t = np.linspace(0.0, math.pi, _CURVE_SAMPLES)
    return np.stack([half_width * np.cos(t), y0 - depth * np.sin(t)], 1)


def _bezier(a, ctrl, b) -> np.ndarray:
    t = np.linspace(0.0, 1.0, _CURVE_SAMPLES)[:, None]
    a, ctrl, b = (np.asarray(v, np.float64) for v in (a, ctrl, b))
    return (1 - t) ** 2 * a + 2 * (1 - t) * t * ctrl + t**2 * b


# Keypoint specs: name -> (piece index, "start" | "mid"); "mid" = the middle resampled vertex of the piece,
# which for an opening is a front-layer vertex.


def _shirt(kind: str, p: dict[str, float]):
    """T-shirt / long-sleeve: straight body, straight sleeves tilted down by sleeve_angle_deg."""
    h = p["spacing"]
    bw, bl, sl, sw = p["body_width"], p["body_length"], p["sleeve_length"], p["sleeve_width"]
    nw, nd, drop = p["neck_width"], p["neck_depth"], p["shoulder_drop"]
    a_deg = p["sleeve_angle_deg"]
    _require(kind, "sleeve_angle_deg", 0.0 <= a_deg <= 60.0, "must be in [0, 60]")
    a = math.radians(a_deg)
    _require(kind, "neck_width", 2 * h <= nw <= bw - 4 * h,
             "must be in [2*spacing, body_width - 4*spacing] (room for shoulders)")
    _require(kind, "shoulder_drop", drop <= 0.25 * bl, "must be <= body_length / 4")
    _require(kind, "sleeve_width", sw >= 2 * h, "must be >= 2*spacing")
    underside = sl - sw * math.tan(a)  # length of the sleeve's underside seam from cuff to armpit
    _require(kind, "sleeve_length", underside >= 2 * h,
             "must be >= sleeve_width*tan(sleeve_angle_deg) + 2*spacing (the sleeve would have no underside)")
    armpit_y = -drop - sw / math.cos(a)
    _require(kind, "sleeve_width", armpit_y >= -bl + 2 * h,
             "too wide for body_length: the armpit must stay 2*spacing above the hem")
    _require(kind, "neck_depth", nd <= bl - 2 * h, "must be <= body_length - 2*spacing")

    d = np.array([math.cos(a), -math.sin(a)])  # along the sleeve, outward
    m = np.array([-math.sin(a), -math.cos(a)])  # across the sleeve, toward its underside
    shoulder = np.array([bw / 2, -drop])
    cuff_top = shoulder + sl * d
    cuff_bottom = cuff_top + sw * m
    armpit = (bw / 2, armpit_y)
    hem = (bw / 2, -bl)
    neck = (nw / 2, 0.0)
    pieces = [
        _line(_mirror(hem), hem, "hem"),
        _line(hem, armpit),
        _line(armpit, cuff_bottom),
        _line(cuff_bottom, cuff_top, "cuff_right"),
        _line(cuff_top, shoulder),
        _line(shoulder, neck),
        _Piece(_half_ellipse_down(nw / 2, nd, 0.0), "neck"),
        _line(_mirror(neck), _mirror(shoulder)),
        _line(_mirror(shoulder), _mirror(cuff_top)),
        _line(_mirror(cuff_top), _mirror(cuff_bottom), "cuff_left"),
        _line(_mirror(cuff_bottom), _mirror(armpit)),
        _line(_mirror(armpit), _mirror(hem)),
    ]
    keypoints = {
        "hem_left": (0, "start"), "hem_right": (1, "start"), "armpit_right": (2, "start"),
        "cuff_right": (3, "mid"), "shoulder_right": (5, "start"), "neck_right": (6, "start"),
        "neck_left": (7, "start"), "shoulder_left": (8, "start"), "cuff_left": (9, "mid"),
        "armpit_left": (11, "start"),
    }
    return pieces, keypoints


def _trousers(p: dict[str, float]):
    """Trousers: waist on top, outer seams flaring by `flare`, inner seams meeting at the crotch."""
    h = p["spacing"]
    ww, ll, lw, cd, fl = p["waist_width"], p["leg_length"], p["leg_width"], p["crotch_depth"], p["flare"]
    _require("trousers", "flare", fl > -ww / 4, "must be > -waist_width/4")
    _require("trousers", "waist_width", ww >= 4 * h, "must be >= 4*spacing")
    _require("trousers", "leg_width", lw >= 2 * h, "must be >= 2*spacing")
    outer_x = ww / 2 + fl
    inner_x = outer_x - lw
    _require("trousers", "leg_width", inner_x >= h,
             "must be <= waist_width/2 + flare - spacing (the legs would overlap)")
    _require("trousers", "crotch_depth", 2 * h <= cd <= ll - 2 * h,
             "must be in [2*spacing, leg_length - 2*spacing]")
    waist, outer, inner, crotch = (ww / 2, 0.0), (outer_x, -ll), (inner_x, -ll), (0.0, -cd)
    pieces = [
        _line(waist, _mirror(waist), "waist"),
        _line(_mirror(waist), _mirror(outer)),
        _line(_mirror(outer), _mirror(inner), "leg_left"),
        _line(_mirror(inner), crotch),
        _line(crotch, inner),
        _line(inner, outer, "leg_right"),
        _line(outer, waist),
    ]
    keypoints = {
        "waist_right": (0, "start"), "waist_left": (1, "start"), "leg_outer_left": (2, "start"),
        "leg_inner_left": (3, "start"), "crotch": (4, "start"), "leg_inner_right": (5, "start"),
        "leg_outer_right": (6, "start"),
    }
    return pieces, keypoints


def _dress(p: dict[str, float]):
    """Sleeveless dress: shoulder straps, scooped armholes and neck, fitted waist, flared hem."""
    h = p["spacing"]
    ln, bw, ww, hw = p["length"], p["bust_width"], p["waist_width"], p["hem_width"]
    wh, sw, ad = p["waist_height"], p["shoulder_width"], p["armhole_depth"]
    nw, nd = p["neck_width"], p["neck_depth"]
    _require("dress", "neck_width", 2 * h <= nw <= sw - 4 * h,
             "must be in [2*spacing, shoulder_width - 4*spacing] (room for straps)")
    _require("dress", "shoulder_width", sw <= bw - 4 * h, "must be <= bust_width - 4*spacing (room for armholes)")
    _require("dress", "waist_width", ww >= nw + 4 * h, "must be >= neck_width + 4*spacing")
    _require("dress", "hem_width", hw >= 4 * h, "must be >= 4*spacing")
    _require("dress", "armhole_depth", ad >= 2 * h, "must be >= 2*spacing")
    _require("dress", "waist_height", wh >= ad + 2 * h, "must be >= armhole_depth + 2*spacing")
    _require("dress", "length", ln >= wh + 2 * h, "must be >= waist_height + 2*spacing")
    _require("dress", "neck_depth", nd <= wh - 2 * h, "must be <= waist_height - 2*spacing")
    neck, shoulder, armpit = (nw / 2, 0.0), (sw / 2, 0.0), (bw / 2, -ad)
    waist, hem = (ww / 2, -wh), (hw / 2, -ln)
    ctrl = (shoulder[0], armpit[1])  # scoops the armhole toward the body
    pieces = [
        _line(_mirror(hem), hem, "hem"),
        _line(hem, waist),
        _line(waist, armpit),
        _Piece(_bezier(armpit, ctrl, shoulder), "armhole_right"),
        _line(shoulder, neck),
        _Piece(_half_ellipse_down(nw / 2, nd, 0.0), "neck"),
        _line(_mirror(neck), _mirror(shoulder)),
        _Piece(_bezier(_mirror(shoulder), _mirror(ctrl), _mirror(armpit)), "armhole_left"),
        _line(_mirror(armpit), _mirror(waist)),
        _line(_mirror(waist), _mirror(hem)),
    ]
    keypoints = {
        "hem_left": (0, "start"), "hem_right": (1, "start"), "waist_right": (2, "start"),
        "armpit_right": (3, "start"), "shoulder_right": (4, "start"), "neck_right": (5, "start"),
        "neck_left": (6, "start"), "shoulder_left": (7, "start"), "armpit_left": (8, "start"),
        "waist_left": (9, "start"),
    }
    return pieces, keypoints


_OUTLINES = {
    "tshirt": lambda p: _shirt("tshirt", p),
    "longsleeve": lambda p: _shirt("longsleeve", p),
    "trousers": _trousers,
    "dress": _dress,
}

# Openings per kind, in outline order (also the number of boundary loops of the combined mesh).
OPENINGS = {
    "towel": (), "rect": (),
    "tshirt": ("hem", "cuff_right", "neck", "cuff_left"),
    "longsleeve": ("hem", "cuff_right", "neck", "cuff_left"),
    "trousers": ("waist", "leg_left", "leg_right"),
    "dress": ("hem", "armhole_right", "neck", "armhole_left"),
}


# ---------------------------------------------------------------------------------------- meshing the outline


def _resample(pieces: list[_Piece], h: float):
    """Outline ring at spacing ~h: points (M, 2), stitched flags (M,), index of each piece's first vertex.

    Corners are kept exactly; each piece gets round(length / h) equal arc-length steps, openings at least 2
    so that they have a duplicated interior vertex and really open.
    """
    points, stitched, starts = [], [], []
    for piece in pieces:
        seg = np.linalg.norm(np.diff(piece.points, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        n = max(2 if piece.opening else 1, int(round(s[-1] / h)))
        t = s[-1] * np.arange(n) / n
        starts.append(len(points))
        pts = np.stack([np.interp(t, s, piece.points[:, 0]), np.interp(t, s, piece.points[:, 1])], 1)
        points.extend(pts)
        stitched.extend([True] + [piece.opening is None] * (n - 1))
    return np.array(points), np.array(stitched), starts


def _triangulate(ring: np.ndarray, stitched: np.ndarray, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """Quality triangulation of the polygon ``ring`` (units of spacing) keeping its boundary vertices.

    A chord between two stitched boundary vertices would glue the front and back layers across the inside
    (and at a corner 'ear' makes the front and back triangle identical), so each such chord gets its midpoint
    added as an interior vertex and the polygon is triangulated again.
    """
    m = len(ring)
    segments = np.stack([np.arange(m), (np.arange(m) + 1) % m], 1)
    extra = np.zeros((0, 2))
    opts = f"pYq{_MIN_ANGLE_DEG:.6f}a{_MAX_AREA:.6f}"  # Triangle only parses plain decimals
    for _ in range(50):
        out = triangle.triangulate({"vertices": np.concatenate([ring, extra]), "segments": segments}, opts)
        pts, tris = out["vertices"], out["triangles"].astype(np.int64)
        if not np.array_equal(pts[:m], ring) or len(pts) < m + len(extra):
            raise RuntimeError(f"{kind}: triangle changed the outline")  # 'Y' forbids this; guard anyway
        e = _unique_edges(tris)[0].astype(np.int64)
        on_ring = (e[:, 0] < m) & (e[:, 1] < m)
        glued = on_ring & stitched[np.minimum(e[:, 0], m - 1)] & stitched[np.minimum(e[:, 1], m - 1)]
        gap = np.abs(e[:, 0] - e[:, 1])
        glued &= (gap != 1) & (gap != m - 1)  # outline segments are meant to be stitched
        if not glued.any():
            return pts, _ccw(pts, tris)
        extra = np.concatenate([extra, 0.5 * (pts[e[glued, 0]] + pts[e[glued, 1]])])
    raise RuntimeError(f"{kind}: could not triangulate without gluing the layers; try a finer spacing")


def _ccw(pts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    a = _signed_areas(pts, tris)
    return np.where((a < 0)[:, None], tris[:, [0, 2, 1]], tris)


def _two_layer(kind: str, p: dict[str, float], pieces: list[_Piece], keyspec: dict) -> GarmentMesh:
    h, gap = p["spacing"], p["layer_gap"]
    ring, stitched, starts = _resample(pieces, h)
    area = _polygon_area(ring)
    if area <= 0:
        raise RuntimeError(f"{kind}: outline is not counter-clockwise")  # a bug in the outline, not the user
    estimate = 2 * area / (0.866 * h * h)
    _require(kind, "spacing", estimate <= _MAX_PARTICLES,
             f"too fine: ~{estimate:.0f} particles (max {_MAX_PARTICLES})")
    ring = ring - _polygon_centroid(ring)
    pts, tris = _triangulate(ring / h, stitched, kind)
    pts = pts * h
    n2 = len(pts)
    shared = np.zeros(n2, bool)
    shared[: len(ring)] = stitched
    back_index = np.arange(n2)
    back_index[~shared] = n2 + np.arange(int((~shared).sum()))
    xy = np.concatenate([pts, pts[~shared]])
    z = np.concatenate([np.where(shared, gap / 2, gap), np.zeros(int((~shared).sum()))])
    vertices = np.concatenate([xy, z[:, None]], 1).astype(np.float32)
    layer = np.concatenate([np.where(shared, SEAM, FRONT), np.full(int((~shared).sum()), BACK)]).astype(np.int8)
    triangles = np.concatenate([tris, back_index[tris][:, [0, 2, 1]]]).astype(np.int32)
    counts = np.diff(starts + [len(ring)])
    keypoints = {name: int(starts[i] + (counts[i] // 2 if where == "mid" else 0))
                 for name, (i, where) in keyspec.items()}
    return GarmentMesh(kind, vertices, triangles, layer, keypoints, dict(p), None)


# ------------------------------------------------------------------------------------------------- geometry


def _signed_areas(vertices: np.ndarray, tris: np.ndarray) -> np.ndarray:
    v = np.asarray(vertices, np.float64)[:, :2]
    a, b, c = v[tris[:, 0]], v[tris[:, 1]], v[tris[:, 2]]
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


def _polygon_area(ring: np.ndarray) -> float:
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _polygon_centroid(ring: np.ndarray) -> np.ndarray:
    x, y = ring[:, 0], ring[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = 0.5 * cross.sum()
    return np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6.0 * area)


def _unique_edges(tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique sorted undirected edges (M, 2) int32 and how many triangles use each."""
    e = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    edges, counts = np.unique(e, axis=0, return_counts=True)
    return edges.astype(np.int32), counts


def boundary_loops(mesh: GarmentMesh) -> list[np.ndarray]:
    """Vertex loops of the mesh boundary (edges used by exactly one triangle), one array per loop.

    A towel has one loop (its rim); a two-layer garment has one per opening. Raises if the boundary is not a
    set of disjoint simple loops.
    """
    edges, counts = _unique_edges(mesh.triangles)
    edges = edges[counts == 1]
    nxt: dict[int, list[int]] = {}
    for i, j in edges.tolist():
        nxt.setdefault(i, []).append(j)
        nxt.setdefault(j, []).append(i)
    if any(len(v) != 2 for v in nxt.values()):
        raise ValueError(f"{mesh.kind}: boundary is not a set of simple loops")
    loops, seen = [], set()
    for start in sorted(nxt):
        if start in seen:
            continue
        loop, prev, cur = [start], None, start
        seen.add(start)
        while True:
            a, b = nxt[cur]
            step = b if a == prev else a
            if step == start:
                break
            loop.append(step)
            seen.add(step)
            prev, cur = cur, step
        loops.append(np.array(loop, np.int32))
    return loops
