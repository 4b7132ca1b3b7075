"""Ray-cast renderer and top-down raster: geometry, colours, batching, coverage (CPU, small sizes)."""

import numpy as np
import pytest
import warp as wp

from clothwm.config import ConfigError, from_dict
from simcloth.camera import Camera, CameraConfig
from simcloth.raster import TopDownRaster
from simcloth.render import BOX_STRIDE, ClothRenderer, RenderConfig, pack_boxes

wp.config.log_level = wp.LOG_WARNING

FRONT = (0.8, 0.2, 0.2)
BACK = (0.2, 0.2, 0.8)
SIDE = 0.4
CAM = Camera()
EYE_Z = float(CAM.eye[2])


def grid(n: int, side: float, z: float = 0.0, center=(0.0, 0.0)):
    """n x n vertex square of the given side, counter-clockwise seen from +z (front side up)."""
    xs = np.linspace(-side / 2, side / 2, n)
    x, y = np.meshgrid(xs, xs, indexing="xy")
    pos = np.stack([x.ravel() + center[0], y.ravel() + center[1], np.full(n * n, z)], -1).astype(np.float32)
    tris = []
    for j in range(n - 1):
        for i in range(n - 1):
            a = j * n + i
            tris += [[a, a + 1, a + n + 1], [a, a + n + 1, a + n]]
    return pos, np.asarray(tris, np.int32)


POS, TRIS = grid(11, SIDE)
SQUARE = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float32) * SIDE / 2


@pytest.fixture(scope="module")
def one():
    return ClothRenderer(TRIS, 1, len(POS), device="cpu", rest_positions=POS)


def shifted(dx=0.0, dy=0.0, z=0.0, pts=POS):
    return (pts + np.array([dx, dy, z], np.float32))[None]


def rotz(pts, deg):
    """Rotate points about the z axis; a tilted square keeps point-sampled area errors from lining up."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return (pts @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])).astype(np.float32)


def projected_area_px(corners, size):
    """Shoelace area, in pixels, of world polygon ``corners`` seen through the camera."""
    uv = np.asarray(CAM.point_to_uv(np.asarray(corners, np.float32))) * size / 2
    x, y = uv[:, 0], uv[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))


# ----------------------------------------------------------------------------------------------- renderer


def test_mask_area_matches_projection(one):
    size, dx, dy, z = 128, 0.031, -0.017, 0.02
    out = one.render_numpy(shifted(dx, dy, z, rotz(POS, 20)), CAM, size, FRONT, BACK)
    expected = projected_area_px(rotz(SQUARE, 20) + [dx, dy, z], size)
    assert abs(out["mask"].sum() - expected) / expected < 0.02
    # Image orientation: a square shifted toward +x / -y shows up right of and below the centre.
    rows, cols = np.nonzero(out["mask"][0])
    assert cols.mean() > size / 2 - 0.5 and rows.mean() > size / 2 - 0.5


def test_out_of_view_and_table_vs_cloth(one):
    away = one.render_numpy(shifted(dx=3.0), CAM, 32, FRONT, BACK)
    assert away["mask"].sum() == 0
    out = one.render_numpy(shifted(z=0.01), CAM, 32, FRONT, BACK)
    rgb, mask = out["rgb"][0].astype(int), out["mask"][0].astype(bool)
    cloth, table = rgb[mask].mean(0), rgb[~mask].mean(0)
    assert cloth[0] > cloth[2] + 50  # the front colour (red) faces the camera
    assert np.abs(cloth - table).sum() > 60
    assert np.abs(table[0] - table[2]) < 20  # the table is grey


def test_cloth_on_table_is_not_hidden_by_it(one):
    # Cloth lying exactly on (or a hair below) the table plane must still be fully visible.
    for z in (0.0, -0.002):
        out = one.render_numpy(shifted(z=z), CAM, 64, FRONT, BACK)
        m = out["mask"][0]
        assert m[24:40, 24:40].all() and m.sum() > 0.9 * projected_area_px(SQUARE * [1, 1, 0], 64)


def test_front_back_colour_by_winding_and_by_flip(one):
    flipped = ClothRenderer(TRIS[:, ::-1], 1, len(POS), device="cpu", rest_positions=POS)
    base = one.render_numpy(shifted(z=0.01), CAM, 32, FRONT, BACK)["rgb"][0, 16, 16].astype(int)
    wound = flipped.render_numpy(shifted(z=0.01), CAM, 32, FRONT, BACK)["rgb"][0, 16, 16].astype(int)
    upside_down = POS * np.array([1, -1, -1], np.float32) + np.array([0, 0, 0.01], np.float32)
    turned = one.render_numpy(upside_down[None], CAM, 32, FRONT, BACK)["rgb"][0, 16, 16].astype(int)
    assert base[0] > base[2] + 50
    assert wound[2] > wound[0] + 50 and turned[2] > turned[0] + 50
    # Same geometry, same lighting: the back view is the front view with the colours swapped.
    np.testing.assert_array_equal(wound, base[::-1])
    np.testing.assert_array_equal(turned, wound)


def test_depth(one):
    z = 0.05
    out = one.render_numpy(shifted(z=z), CAM, 33, FRONT, BACK)
    d = out["depth"][0]
    assert abs(d[16, 16] - (EYE_Z - z)) < 1e-4
    assert abs(d[0, 0] - EYE_Z) < 1e-4
    assert d.dtype == np.float32
    # A camera looking up sees nothing: far depth, empty mask, black.
    sky_cam = Camera(CameraConfig(eye=(0.0, 0.0, 1.5), target=(0.0, 0.0, 3.0)))
    sky = one.render_numpy(shifted(z=z), sky_cam, 8, FRONT, BACK)
    assert np.all(sky["depth"] == one.cfg.far_depth) and sky["mask"].sum() == 0 and sky["rgb"].max() == 0


def test_box_hides_cloth_and_rotation_convention():
    r = ClothRenderer(TRIS, 1, len(POS), device="cpu", max_boxes=2, rest_positions=POS)
    size = 64
    # A long thin finger rotated 90 degrees about z (MuJoCo quaternion order w, x, y, z): it lies along y.
    boxes = pack_boxes([[0.0, 0.0, 0.3], [0.0, 0.0, 0.0]], [[np.sqrt(0.5), 0, 0, np.sqrt(0.5)], [1, 0, 0, 0]],
                       [[0.15, 0.02, 0.02], [0.0, 0.0, 0.0]])[None]
    assert boxes.shape == (1, 2, BOX_STRIDE)
    out = r.render_numpy(shifted(z=0.01), CAM, size, FRONT, BACK, boxes=boxes)
    plain = r.render_numpy(shifted(z=0.01), CAM, size, FRONT, BACK)
    hidden = (plain["mask"][0] == 1) & (out["mask"][0] == 0)
    rows, cols = np.nonzero(hidden)
    assert len(rows) > 20
    assert np.ptp(rows) > 3 * np.ptp(cols)  # footprint runs along image rows, i.e. world y
    assert np.allclose(out["depth"][0][hidden], EYE_Z - 0.32, atol=1e-4)
    grip = np.asarray(r.cfg.gripper_color) * 255
    assert np.all(np.abs(out["rgb"][0][hidden].astype(float) - grip).max(-1) < 80)
    assert np.array_equal(out["mask"][0][~hidden], plain["mask"][0][~hidden])


def test_batch_is_bit_identical_to_single_envs(one):
    rng = np.random.default_rng(0)
    folded = POS.copy()
    right = folded[:, 0] > 0
    folded[right, 0] *= -1
    folded[right, 2] = 0.02
    poses = np.stack([
        POS + rng.normal(0, 0.01, POS.shape).astype(np.float32) + [0, 0, 0.03],
        folded + [0.1, -0.05, 0.0],
        POS * [1, -1, -1] + rng.normal(0, 0.02, POS.shape).astype(np.float32) + [-0.1, 0.1, 0.05],
    ]).astype(np.float32)
    fronts = rng.uniform(0, 1, (3, 3))
    backs = rng.uniform(0, 1, (3, 3))
    lights = np.concatenate([rng.normal(0, 1, (3, 3)) + [0, 0, 3], rng.uniform(0.3, 0.8, (3, 1))], 1)
    boxes = pack_boxes(rng.uniform(-0.1, 0.1, (3, 1, 3)) + [0, 0, 0.2], [[[0.9, 0.1, 0.3, 0.2]]] * 3,
                       [[[0.03, 0.05, 0.02]]] * 3)
    batch = ClothRenderer(TRIS, 3, len(POS), device="cpu", max_boxes=1, rest_positions=POS)
    single = ClothRenderer(TRIS, 1, len(POS), device="cpu", max_boxes=1, rest_positions=POS)
    out = batch.render_numpy(poses, CAM, 40, fronts, backs, lights, boxes, supersample=2)
    for e in range(3):
        alone = single.render_numpy(poses[e:e + 1], CAM, 40, fronts[e:e + 1], backs[e:e + 1],
                                    lights[e:e + 1], boxes[e:e + 1], supersample=2)
        for k in ("rgb", "depth", "mask"):
            assert np.array_equal(out[k][e], alone[k][0]), (e, k)
    assert not np.array_equal(out["mask"][0], out["mask"][1])


def test_supersampling_keeps_mask_and_depth_smooths_rgb():
    plain_table = RenderConfig(table_checker=0.0)
    r = ClothRenderer(TRIS, 1, len(POS), device="cpu", cfg=plain_table, rest_positions=POS)
    pos = shifted(0.013, 0.007, 0.01)
    a = r.render_numpy(pos, CAM, 32, FRONT, BACK, supersample=1)
    m = a["mask"][0].astype(bool)
    edge = m ^ (np.roll(m, 1, 0) & np.roll(m, -1, 0) & np.roll(m, 1, 1) & np.roll(m, -1, 1))
    edge |= ~m & (np.roll(m, 1, 0) | np.roll(m, -1, 0) | np.roll(m, 1, 1) | np.roll(m, -1, 1))
    for ss in (2, 3):
        b = r.render_numpy(pos, CAM, 32, FRONT, BACK, supersample=ss)
        assert np.array_equal(a["mask"], b["mask"]) and np.array_equal(a["depth"], b["depth"])
        changed = np.any(a["rgb"] != b["rgb"], -1)[0]
        assert changed.sum() > 20 and not np.any(changed & ~edge)  # antialiasing touches the outline only


def test_non_finite_particles_do_not_break_other_envs():
    r = ClothRenderer(TRIS, 2, len(POS), device="cpu", rest_positions=POS)
    bad = POS.copy()
    bad[5] = np.nan
    out = r.render_numpy(np.stack([bad, POS]), CAM, 32, FRONT, BACK)
    ref = r.render_numpy(np.stack([POS, POS]), CAM, 32, FRONT, BACK)
    for k in ("rgb", "depth", "mask"):
        assert np.array_equal(out[k][1], ref[k][1])
    assert out["mask"][0].sum() > 0.8 * ref["mask"][0].sum()


def test_errors_name_the_problem(one):
    with pytest.raises(ConfigError, match="supersample"):
        RenderConfig(supersample=0)
    with pytest.raises(ConfigError, match="ambient"):
        from_dict(RenderConfig, {"ambient": 2.0})
    with pytest.raises(ConfigError, match="shading"):
        from_dict(RenderConfig, {"shading": 1})
    with pytest.raises(ValueError, match="triangles"):
        ClothRenderer(TRIS, 1, 10, device="cpu")
    with pytest.raises(ValueError, match="positions"):
        one.render_numpy(POS[None, :-1], CAM, 8, FRONT, BACK)
    e = one.render_numpy  # the wp.array path checks each argument by name
    with pytest.raises(ValueError, match="box"):
        e(shifted(), CAM, 8, FRONT, BACK, boxes=np.zeros((1, 5, BOX_STRIDE)))
    arr = lambda shape, dt: wp.zeros(shape, dtype=dt, device="cpu")  # noqa: E731
    with pytest.raises(ValueError, match="depth"):
        one.render(arr(len(POS), wp.vec3), CAM, 8, arr(1, wp.vec3), arr(1, wp.vec3), arr(1, wp.vec4),
                   arr((1, 8, 8, 3), wp.uint8), arr((1, 4, 4), wp.float32), arr((1, 8, 8), wp.uint8))


# ----------------------------------------------------------------------------------------------- raster


@pytest.fixture(scope="module")
def raster():
    return TopDownRaster(TRIS, 1, len(POS), half_extent=0.4, resolution=200, device="cpu")


def test_flat_square_coverage(raster):
    occ, h = raster.rasterize_numpy(shifted(0.0123, -0.0071, pts=rotz(POS, 20)))
    assert abs(raster.coverage_numpy(occ)[0] - SIDE**2) / SIDE**2 < 0.01
    assert np.all(h[occ == 0] == -1.0)
    # Orientation: a square in the +x, +y quadrant fills the top-right of the grid (row 0 = +y edge).
    occ, _ = raster.rasterize_numpy((POS * 0.25 + [0.2, 0.2, 0.0])[None])
    rows, cols = np.nonzero(occ[0])
    assert rows.max() < 100 and cols.min() >= 100


def test_stacked_squares_count_once_and_keep_the_top():
    two = np.concatenate([POS, POS + [SIDE / 2, 0, 0.01]]).astype(np.float32)
    tris = np.concatenate([TRIS, TRIS + len(POS)])
    r = TopDownRaster(tris, 1, len(two), half_extent=0.6, resolution=240, device="cpu")
    occ, h = r.rasterize_numpy(two[None])
    assert abs(r.coverage_numpy(occ)[0] - 1.5 * SIDE**2) / (1.5 * SIDE**2) < 0.01
    x = -0.6 + (np.arange(240) + 0.5) * r.cell
    overlap = (x > 0.01) & (x < SIDE / 2 - 0.01)
    assert np.allclose(h[0, 110:130][:, overlap], 0.01, atol=1e-6)


def test_lifted_square_height(raster):
    occ, h = raster.rasterize_numpy(shifted(z=0.137))
    assert occ.sum() > 0
    assert np.allclose(h[occ == 1], 0.137, atol=1e-6)


def test_folded_square_has_half_coverage(raster):
    folded = POS.copy()
    right = folded[:, 0] > 1e-6
    folded[right, 0] *= -1
    folded[right, 2] = 0.01
    occ, _ = raster.rasterize_numpy(folded[None])
    assert abs(raster.coverage_numpy(occ)[0] / SIDE**2 - 0.5) < 0.01


def test_raster_lines_up_with_camera_mask(one):
    # Cloth on the table: pixel-centre rays of the top-down camera land on the raster's cell centres.
    size = 96
    r = TopDownRaster(TRIS, 1, len(POS), half_extent=CAM.table_half_extent(), resolution=size, device="cpu")
    pos = (POS * [1.2, 0.6, 0] + [0.1, 0.15, 0]).astype(np.float32)
    occ, _ = r.rasterize_numpy(pos[None])
    mask = one.render_numpy(pos[None], CAM, size, FRONT, BACK)["mask"]
    assert occ.sum() > 500
    assert np.mean(occ != mask) < 0.002
