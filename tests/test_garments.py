"""Procedural garment meshes: topology, orientation, openings, keypoints, areas, parameters."""

import math

import numpy as np
import pytest

from simcloth import garments as g
from simcloth.garments import BACK, FRONT, KINDS, SEAM, boundary_loops, make_garment

GARMENTS = ("tshirt", "longsleeve", "trousers", "dress")
COARSE = {"towel": {"resolution": 12}, "rect": {"spacing": 0.025}}
COARSE.update({k: {"spacing": 0.02} for k in GARMENTS})


def coarse(kind, **kw):
    return make_garment(kind, {**COARSE[kind], **kw})


def spacing_of(mesh):
    return mesh.params["spacing"]


def signed_areas(mesh):
    v = mesh.vertices.astype(np.float64)
    a, b, c = (v[mesh.triangles[:, i], :2] for i in range(3))
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


def min_angles_deg(mesh):
    v = mesh.vertices.astype(np.float64)
    p = [v[mesh.triangles[:, i]] for i in range(3)]
    out = []
    for i in range(3):
        u, w = p[(i + 1) % 3] - p[i], p[(i + 2) % 3] - p[i]
        cos = (u * w).sum(1) / np.linalg.norm(u, axis=1) / np.linalg.norm(w, axis=1)
        out.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return np.min(out, axis=0)


def shoelace(xy):
    x, y = xy[:, 0].astype(np.float64), xy[:, 1].astype(np.float64)
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def front_triangles(mesh):
    return mesh.triangles if mesh.grid_shape else mesh.triangles[: len(mesh.triangles) // 2]


def outline_loop(mesh):
    """The garment outline in order: the rim of the front sheet alone."""
    sheet = g.GarmentMesh(mesh.kind, mesh.vertices, front_triangles(mesh).copy(), mesh.layer, {}, {}, None)
    (loop,) = boundary_loops(sheet)
    return loop


@pytest.fixture(scope="module")
def meshes():
    return {k: coarse(k) for k in KINDS}


@pytest.mark.parametrize("kind", KINDS)
def test_arrays_indices_and_quality(meshes, kind):
    m = meshes[kind]
    n = m.num_particles
    assert m.vertices.dtype == np.float32 and m.vertices.shape == (n, 3)
    assert m.triangles.dtype == np.int32 and m.triangles.shape[1] == 3
    assert m.layer.dtype == np.int8 and m.layer.shape == (n,)
    assert m.triangles.min() >= 0 and m.triangles.max() < n
    assert np.array_equal(np.unique(m.triangles), np.arange(n)), "every vertex is used"
    assert len(np.unique(np.sort(m.triangles, 1), axis=0)) == len(m.triangles), "no duplicate triangles"
    assert min_angles_deg(m).min() >= (44.9 if m.grid_shape else 29.0)
    assert not m.vertices.flags.writeable and not m.triangles.flags.writeable


@pytest.mark.parametrize("kind", KINDS)
def test_edges_unique_sorted_and_near_spacing(meshes, kind):
    m = meshes[kind]
    e = m.edges()
    brute = {tuple(sorted((int(t[i]), int(t[(i + 1) % 3])))) for t in m.triangles for i in range(3)}
    assert e.dtype == np.int32 and [tuple(r) for r in e.tolist()] == sorted(brute)
    length = np.linalg.norm(m.vertices[e[:, 0]] - m.vertices[e[:, 1]], axis=1) / spacing_of(m)
    assert 0.5 <= length.min() and length.max() <= 2.0
    assert 0.9 <= length.mean() <= 1.25


@pytest.mark.parametrize("kind", KINDS)
def test_orientation_layers_and_centring(meshes, kind):
    m = meshes[kind]
    a = signed_areas(m)
    z = m.vertices[:, 2]
    if m.grid_shape:
        assert (a > 0).all() and (m.layer == FRONT).all() and (z == 0).all()
    else:
        gap = m.params["layer_gap"]
        f = len(m.triangles) // 2
        lay = m.layer[m.triangles]
        assert (a[:f] > 0).all() and np.isin(lay[:f], (FRONT, SEAM)).all(), "front: CCW from +z"
        assert (a[f:] < 0).all() and np.isin(lay[f:], (BACK, SEAM)).all(), "back: CW from +z"
        assert (lay != SEAM).any(1).all(), "no triangle made only of seam vertices (layers glued)"
        np.testing.assert_allclose(z[m.layer == FRONT], gap, atol=1e-7)
        np.testing.assert_allclose(z[m.layer == BACK], 0.0, atol=1e-7)
        np.testing.assert_allclose(z[m.layer == SEAM], gap / 2, atol=1e-7)
        assert (m.layer == FRONT).sum() == (m.layer == BACK).sum()
        # The back sheet is the front sheet mirrored in z: same xy footprint.
        np.testing.assert_allclose(np.sort(a[f:]), np.sort(-a[:f]), atol=1e-9)
    ft = front_triangles(m)
    af = signed_areas(m)[: len(ft)]
    centroid = (m.vertices[ft, :2].astype(np.float64).mean(1) * af[:, None]).sum(0) / af.sum()
    np.testing.assert_allclose(centroid, 0.0, atol=1e-6)


@pytest.mark.parametrize("kind", GARMENTS)
def test_openings_are_the_only_boundary_and_the_seam_is_shared(meshes, kind):
    m = meshes[kind]
    _, counts = g._unique_edges(m.triangles)
    assert counts.max() <= 2, "manifold: no edge shared by more than two triangles"
    loops = boundary_loops(m)
    assert len(loops) == len(g.OPENINGS[kind])
    for loop in loops:  # each opening is front and back vertices joined at two seam ends
        lay = m.layer[loop]
        assert (lay == FRONT).any() and (lay == BACK).any() and (lay == SEAM).sum() == 2
    outline = outline_loop(m)
    on_boundary = np.zeros(m.num_particles, bool)
    on_boundary[np.concatenate(loops)] = True
    seam = outline[m.layer[outline] == SEAM]
    assert (m.layer == SEAM).sum() == len(seam), "seam vertices are exactly the stitched outline"
    interior_seam = seam[~on_boundary[seam]]
    assert len(interior_seam) > 0.5 * len(seam)
    f = len(m.triangles) // 2
    used_front = np.isin(interior_seam, m.triangles[:f])
    used_back = np.isin(interior_seam, m.triangles[f:])
    assert used_front.all() and used_back.all(), "one shared vertex per seam point"
    # Each loop sits where its opening belongs: it holds that opening's keypoints.
    expect = {
        "tshirt": [("neck_left", "neck_right"), ("hem_left", "hem_right"), ("cuff_left",), ("cuff_right",)],
        "trousers": [("waist_left", "waist_right"), ("leg_outer_left", "leg_inner_left"),
                     ("leg_outer_right", "leg_inner_right")],
        "dress": [("neck_left", "neck_right"), ("hem_left", "hem_right"), ("shoulder_left", "armpit_left"),
                  ("shoulder_right", "armpit_right")],
    }
    expect["longsleeve"] = expect["tshirt"]
    for names in expect[kind]:
        holders = [i for i, loop in enumerate(loops) if all(m.keypoints[n] in loop for n in names)]
        assert len(holders) == 1, names


def test_towel_boundary_is_its_rim(meshes):
    m = meshes["towel"]
    (loop,) = boundary_loops(m)
    assert len(loop) == 4 * (m.grid_shape[0] - 1)


@pytest.mark.parametrize("kind", ("towel", "rect"))
def test_grid_layout_and_corners(kind):
    m = coarse(kind)
    rows, cols = m.grid_shape
    w, h = (m.params["size"],) * 2 if kind == "towel" else (m.params["width"], m.params["height"])
    assert m.num_particles == rows * cols
    v = m.vertices.reshape(rows, cols, 3)
    assert (np.diff(v[..., 0], axis=1) > 0).all() and (np.diff(v[..., 1], axis=0) < 0).all()
    want = {"corner_00": (-w / 2, h / 2), "corner_01": (w / 2, h / 2),
            "corner_10": (-w / 2, -h / 2), "corner_11": (w / 2, -h / 2)}
    assert set(m.keypoints) == set(want)
    for name, xy in want.items():
        r, c = int(name[-2]) * (rows - 1), int(name[-1]) * (cols - 1)
        assert m.keypoints[name] == r * cols + c
        np.testing.assert_allclose(m.vertices[m.keypoints[name], :2], xy, atol=1e-6)
    assert m.area() == pytest.approx(w * h, rel=1e-6)
    # Alternating diagonals: as many cells split one way as the other.
    t = m.triangles.reshape(-1, 2, 3)
    cells = list(np.ndindex(rows - 1, cols - 1))
    diagonal = [set(a.tolist()) & set(b.tolist()) for a, b in t]
    main = [d == {r * cols + c, (r + 1) * cols + c + 1} for d, (r, c) in zip(diagonal, cells)]
    anti = [d == {r * cols + c + 1, (r + 1) * cols + c} for d, (r, c) in zip(diagonal, cells)]
    assert all(x != y for x, y in zip(main, anti))
    assert all(main[i] != main[i + 1] for i in range(len(cells) - 1) if cells[i][0] == cells[i + 1][0])


def test_towel_defaults_match_the_benchmark():
    m = make_garment("towel")
    assert m.grid_shape == (64, 64) and m.num_particles == 4096
    assert m.params["spacing"] == pytest.approx(0.40 / 63) and m.params["layer_gap"] == 0.0
    assert make_garment("towel", size=0.3, resolution=5).vertices[:, 0].max() == pytest.approx(0.15)


@pytest.mark.parametrize("kind", GARMENTS)
def test_default_garments_have_a_few_thousand_particles(kind):
    assert 2000 <= make_garment(kind).num_particles <= 5000


@pytest.mark.parametrize("kind", GARMENTS)
def test_area_equals_outline_shoelace(meshes, kind):
    m = meshes[kind]
    assert m.area() == pytest.approx(shoelace(m.vertices[outline_loop(m), :2]), rel=1e-6)


def test_analytic_areas():
    p = {"spacing": 0.02, "waist_width": 0.3, "leg_length": 0.6, "leg_width": 0.12, "crotch_depth": 0.2,
         "flare": 0.01}
    ox, ix = 0.16, 0.04
    corners = np.array([(0.15, 0), (-0.15, 0), (-ox, -0.6), (-ix, -0.6), (0, -0.2), (ix, -0.6), (ox, -0.6)])
    assert make_garment("trousers", p).area() == pytest.approx(shoelace(corners), rel=1e-6)
    ls = make_garment("longsleeve", spacing=0.02, sleeve_angle_deg=0.0, shoulder_drop=0.0)
    q = ls.params
    want = (q["body_width"] * q["body_length"] + 2 * q["sleeve_length"] * q["sleeve_width"]
            - math.pi / 2 * q["neck_width"] / 2 * q["neck_depth"])
    assert ls.area() == pytest.approx(want, rel=0.01)


def kp(m, name):
    return m.vertices[m.keypoints[name]]


@pytest.mark.parametrize("kind", GARMENTS)
def test_keypoints_where_they_belong(meshes, kind):
    m = meshes[kind]
    for name, i in m.keypoints.items():
        assert 0 <= i < m.num_particles and m.layer[i] in (FRONT, SEAM), name
        if name.endswith("_left"):
            twin = kp(m, name[: -len("left")] + "right")
            assert kp(m, name)[0] < 0 < twin[0], name
            np.testing.assert_allclose(kp(m, name)[:2] * (-1, 1), twin[:2], atol=1e-6)
    y = {name: kp(m, name)[1] for name in m.keypoints}
    if kind in ("tshirt", "longsleeve"):
        assert y["neck_left"] > y["shoulder_left"] > y["armpit_left"] > y["hem_left"]
        assert m.layer[m.keypoints["cuff_left"]] == FRONT
        assert kp(m, "cuff_right")[0] > kp(m, "shoulder_right")[0]
    elif kind == "trousers":
        assert y["waist_left"] > y["crotch"] > y["leg_outer_left"] == y["leg_inner_left"]
        assert kp(m, "leg_outer_left")[0] < kp(m, "leg_inner_left")[0] < 0
        assert y["waist_left"] == pytest.approx(m.vertices[:, 1].max())
    else:
        assert y["neck_left"] == pytest.approx(y["shoulder_left"])
        assert y["shoulder_left"] > y["armpit_left"] > y["waist_left"] > y["hem_left"]
        assert y["hem_left"] == pytest.approx(m.vertices[:, 1].min())


def test_longsleeve_cuffs_are_the_extreme_x_points():
    m = make_garment("longsleeve", spacing=0.02, sleeve_angle_deg=0.0)
    x = m.vertices[:, 0]
    assert kp(m, "cuff_right")[0] == pytest.approx(x.max()) and kp(m, "cuff_left")[0] == pytest.approx(x.min())
    half = m.params["body_width"] / 2 + m.params["sleeve_length"]
    assert x.max() == pytest.approx(half, abs=1e-6)


@pytest.mark.parametrize("kind", KINDS)
def test_sample_params_give_valid_varied_meshes(kind):
    areas = []
    for seed in range(4):
        p = g.sample_params(kind, np.random.default_rng(seed))
        assert p == g.sample_params(kind, np.random.default_rng(seed))
        for name, spec in g._RANGES[kind].items():
            if len(spec) == 2:
                assert spec[0] <= p[name] <= spec[1], name
        p.update(COARSE[kind])
        if kind in GARMENTS:
            p["spacing"] = g._SAMPLE_MAX_SPACING
        m = make_garment(kind, p)
        assert len(boundary_loops(m)) == max(1, len(g.OPENINGS[kind]))
        assert (signed_areas(m)[: len(front_triangles(m))] > 0).all()
        areas.append(m.area())
    assert len(set(np.round(areas, 6))) == 4 and max(areas) > 1.1 * min(areas)


@pytest.mark.parametrize("kind", KINDS)
def test_deterministic_and_params_round_trip(kind):
    a, b = coarse(kind), coarse(kind)
    for name in ("vertices", "triangles", "layer"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes()
    assert a.keypoints == b.keypoints and a.params == b.params
    c = make_garment(kind, a.params)
    assert c.vertices.tobytes() == a.vertices.tobytes() and c.triangles.tobytes() == a.triangles.tobytes()
    assert set(a.params) >= {"spacing", "layer_gap"}


def test_params_merge_defaults_then_overrides():
    m = make_garment("tshirt", {"spacing": 0.02, "body_width": 0.42}, body_width=0.44)
    assert m.params["body_width"] == 0.44 and m.params["body_length"] == g.default_params("tshirt")["body_length"]
    assert g.default_params("tshirt") is not g.default_params("tshirt")


@pytest.mark.parametrize("kind, params, name", [
    ("towel", {"sizee": 0.4}, "sizee"),
    ("towel", {"size": -0.4}, "size"),
    ("towel", {"resolution": 1}, "resolution"),
    ("towel", {"resolution": 10.5}, "resolution"),
    ("towel", {"spacing": 0.01}, "spacing"),
    ("rect", {"width": float("nan")}, "width"),
    ("rect", {"spacing": 1e-5}, "spacing"),
    ("rect", {"height": True}, "height"),
    ("tshirt", {"sleeve_lenght": 0.1}, "sleeve_lenght"),
    ("tshirt", {"spacing": 0.02, "sleeve_angle_deg": 30.0, "sleeve_length": 0.05}, "sleeve_length"),
    ("tshirt", {"spacing": 0.02, "sleeve_angle_deg": 75.0}, "sleeve_angle_deg"),
    ("longsleeve", {"spacing": 0.02, "neck_width": 0.40}, "neck_width"),
    ("longsleeve", {"spacing": 0.02, "neck_width": 0.01}, "neck_width"),
    ("longsleeve", {"spacing": 0.02, "sleeve_width": 0.40}, "sleeve_width"),
    ("longsleeve", {"layer_gap": 0.0}, "layer_gap"),
    ("trousers", {"spacing": 0.02, "leg_width": 0.30}, "leg_width"),
    ("trousers", {"spacing": 0.02, "crotch_depth": 0.7}, "crotch_depth"),
    ("dress", {"spacing": 0.02, "shoulder_width": 0.36}, "shoulder_width"),
    ("dress", {"spacing": 0.02, "waist_height": 0.1}, "waist_height"),
    ("dress", {"spacing": 0.2}, "spacing"),
])
def test_bad_parameters_raise_naming_them(kind, params, name):
    with pytest.raises(ValueError, match=f"{kind}\\.{name}"):
        make_garment(kind, params)


def test_unknown_kind():
    for call in (lambda: make_garment("sock"), lambda: g.default_params("sock"),
                 lambda: g.sample_params("sock", np.random.default_rng(0))):
        with pytest.raises(ValueError, match="kind"):
            call()


def test_glued_chords_get_split():
    # A thin stitched rectangle whose plain triangulation has a diagonal joining two seam vertices.
    ring = np.array([(0, 0), (1, 0), (2, 0), (2, 0.6), (1, 0.6), (0, 0.6)], float)
    pts, tris = g._triangulate(ring, np.ones(len(ring), bool), "test")
    assert len(pts) > len(ring)
    e = g._unique_edges(tris)[0]
    both_on_ring = e[(e[:, 0] < len(ring)) & (e[:, 1] < len(ring))]
    gap = np.abs(both_on_ring[:, 0] - both_on_ring[:, 1])
    assert np.isin(gap, (1, len(ring) - 1)).all()
    # With the long sides open there is nothing to glue, so nothing is added.
    stitched = np.array([True, False, True, True, False, True])
    assert len(g._triangulate(ring, stitched, "test")[0]) == len(ring)
