"""simcloth physics and env behaviour on tiny towels (CPU)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import warp as wp

import simcloth
from simcloth.cloth import ClothConfig, ClothSolver
from simcloth.garments import make_garment
from simcloth.topology import STRETCH, build_springs, rest_geodesics

RES = 16  # particles per side of the test towel


def _solver_case(res=RES, height=0.0, self_collision=True, **cloth):
    mesh = make_garment("towel", resolution=res)
    springs = build_springs(mesh.vertices, mesh.triangles)
    cfg = ClothConfig(self_collision=self_collision, **cloth)
    fh = np.array([0.005, 0.01, 0.02], np.float32)
    solver = ClothSolver(mesh.vertices, springs, 1, cfg, 0.02, fh, fh, rest_geodesics(mesh.vertices, mesh.triangles, True))
    n = mesh.num_particles
    x = wp.array(mesh.vertices + np.array([0, 0, solver.thickness / 2 + height], np.float32), dtype=wp.vec3)
    mass = cfg.mass_per_area * mesh.area()
    one = lambda val: wp.array(np.array([val], np.float32), dtype=float)
    params = dict(scale=one(1.0), inv_mass=one(n / mass), stretch_alpha=one(cfg.stretch_compliance),
                  bend_alpha=one(cfg.bend_compliance), table_mu=one(0.75), self_mu=one(cfg.self_friction))
    return mesh, springs, solver, x, wp.zeros(n, dtype=wp.vec3), params


def _run(solver, x, v, params, tip, hold, on_step=None, active=None, attach=0):
    t = tip.shape[1]
    args = dict(
        tip=wp.array(tip.astype(np.float32), dtype=wp.vec3),
        gap=wp.zeros((1, t), dtype=float),
        hold=wp.array(hold.astype(np.int32), dtype=wp.int32),
        active=wp.array((hold if active is None else active).astype(np.int32), dtype=wp.int32),
    )
    frozen, steps, grasped = (wp.zeros(1, dtype=wp.int32) for _ in range(3))
    solver.simulate(x, v, params, args["tip"], args["gap"], args["hold"], args["active"],
                    wp.array(np.array([attach], np.int32), dtype=wp.int32), wp.zeros(1, dtype=wp.int32),
                    frozen, steps, grasped, on_step=on_step)
    return int(steps.numpy()[0]), int(grasped.numpy()[0])


def test_free_fall_matches_half_g_t_squared():
    _, _, solver, x, v, params = _solver_case(height=1.0, self_collision=False, damping=0.0, max_settle_steps=20)
    z0 = x.numpy()[:, 2].mean()
    steps, _ = _run(solver, x, v, params, np.zeros((1, 2, 3)), np.zeros((1, 2)))
    t = steps * 0.02
    drop = z0 - x.numpy()[:, 2].mean()
    assert steps == 20  # no primitive: 20 settle steps, never at rest while falling
    assert drop == pytest.approx(0.5 * 9.81 * t**2, rel=0.02)


def test_flat_towel_left_alone_stays_flat():
    mesh, _, solver, x, v, params = _solver_case(height=0.02, max_settle_steps=100, settle_steps=1000)
    energy = []
    _run(solver, x, v, params, np.zeros((1, 2, 3)), np.zeros((1, 2)),
         on_step=lambda k: energy.append(float((v.numpy() ** 2).sum())))
    p = x.numpy()
    assert len(energy) == 100  # 2 s
    assert max(energy) > 0 and energy[-1] < 1e-3 * max(energy)
    assert p[:, 2].min() >= 0.0
    assert np.ptp(p[:, 2]) < 1e-3
    span = np.ptp(p[:, :2], axis=0)
    assert np.all(span >= 0.99 * np.ptp(mesh.vertices[:, :2], axis=0))


def test_towel_hung_by_one_corner_stretches_no_spring_over_10_percent():
    mesh, springs, solver, x, v, params = _solver_case(res=24, max_settle_steps=0)
    corner = mesh.keypoints["corner_00"]
    t = 75  # 1.5 s hanging
    start = x.numpy()[corner]
    tip = np.repeat((start + np.array([0, 0, 0.6]))[None, None], t, axis=1)
    tip[0, :12, 2] = start[2] + np.concatenate([[0.0, 0.0], np.linspace(0.06, 0.6, 10)])
    hold = np.ones((1, t))
    hold[0, 0] = 0
    steps, grasped = _run(solver, x, v, params, tip, hold, active=np.ones((1, t)))
    assert grasped == 1
    p = x.numpy()
    i = np.repeat(np.arange(mesh.num_particles), springs.max_degree)
    j = springs.neighbor.ravel()
    keep = (j >= 0) & (springs.kind.ravel() == STRETCH)
    strain = np.linalg.norm(p[i[keep]] - p[j[keep]], axis=1) / springs.rest.ravel()[keep] - 1.0
    assert p[:, 2].min() > 0.02  # hanging free of the table (the diagonal is 0.57 m)
    assert strain.max() < 0.10


@pytest.mark.parametrize("window", [1, 5])
def test_dropped_towel_settles_in_whole_windows_and_then_stays_put(window):
    mesh, _, solver, x, v, params = _solver_case(settle_window=window)
    corner = mesh.keypoints["corner_00"]
    start = x.numpy()[corner]
    tip = np.repeat((start + np.array([0, 0, 0.3]))[None, None], 30, axis=1)  # lift a corner 0.3 m ...
    tip[0, :12, 2] = start[2] + np.concatenate([[0.0, 0.0], np.linspace(0.03, 0.3, 10)])
    hold = np.ones((1, 30))
    hold[0, 0], hold[0, 25:] = 0, 0  # ... and let go at step 25
    steps, grasped = _run(solver, x, v, params, tip, hold, active=np.arange(30)[None] < 25)
    assert grasped == 1
    settle = steps - 25
    assert 10 <= settle < solver.cfg.max_settle_steps and settle % window == 0
    p0 = x.numpy().copy()
    after = _solver_case(settle_steps=1000, max_settle_steps=25)[2]  # keep simulating 0.5 s
    _run(after, x, v, params, np.zeros((1, 2, 3)), np.zeros((1, 2)))
    assert np.linalg.norm(x.numpy() - p0, axis=-1).max() < 1e-3


@pytest.fixture(scope="module")
def flat_env():
    # 24 per side: on coarser meshes (16) a fold/unfold is chaotic -- the grasp box then spans whole cells
    return simcloth.make_env("towel", num_envs=1, init="flat", garment_params={"resolution": 24},
                             crumple={"rotate": False, "placement_radius": 0.0})


def _uv(env, point):
    return np.asarray(env.camera.point_to_uv(jnp.asarray(point)))


def test_fold_diagonal_then_unfold(flat_env):
    env = flat_env
    s = env.reset(jax.random.key(0))
    assert float(s.metrics["nc"][0]) > 0.99
    kp = env.mesh.keypoints
    x = np.asarray(s.x[0])
    c00, c11 = x[kp["corner_00"]], x[kp["corner_11"]]
    inward = 0.02 * (c11 - c00) / np.linalg.norm(c11 - c00)
    action = np.concatenate([_uv(env, c00 + inward), _uv(env, c11)])[None]
    s = env.step(s, action)
    nc_folded = float(s.metrics["nc"][0])
    assert int(s.info["grasped"][0]) > 0
    assert 0.45 <= nc_folded <= 0.6
    # layers do not interpenetrate: seen from above, the folded flap (its back side) hides the lower half's front
    rgb = np.asarray(s.obs["rgb"][0]).astype(int)
    cloth = np.asarray(s.obs["mask"][0]).astype(bool)
    front_visible = (rgb[..., 0] > rgb[..., 2]) & cloth
    assert front_visible.sum() < 0.15 * cloth.sum()
    # unfold: pick the folded corner where it now lies and put it back
    corner_now = np.asarray(s.x[0, kp["corner_00"]])
    action = np.concatenate([_uv(env, corner_now - inward), _uv(env, c00)])[None]
    s = env.step(s, action)
    assert float(s.metrics["nc"][0]) > 0.95


def test_pick_at_pixel_lands_at_that_pixels_table_point(flat_env):
    """The cloth held by the jaw is carried rigidly from the pick pixel's table point to the place pixel's."""
    env = flat_env
    s = env.reset(jax.random.key(1))
    size = env.cfg.image_size
    pick_pix = np.array([size // 2 - 3, size // 2 + 2])
    place_pix = np.array([size // 2 + 6, size // 2 - 4])
    pick_uv, place_uv = (np.asarray(env.camera.pixel_to_uv(p, size)) for p in (pick_pix, place_pix))
    pick, place = (np.asarray(env.camera.uv_to_table(jnp.asarray(uv)))[:2] for uv in (pick_uv, place_uv))
    x0 = np.asarray(s.x[0])
    half = np.array([env.solver.grasp_half[0], env.solver.grasp_half[1]])
    held = np.all(np.abs(x0[:, :2] - pick) <= half, axis=1)
    action = np.concatenate([pick_uv, place_uv])[None]
    s2, rec = env.step_with_frames(s, action, every=1)
    assert int(s2.info["grasped"][0]) == held.sum() > 0
    # the moment the jaw lets go (after it, the cloth may still relax a little)
    _, _, traj = env._plan(s, jnp.asarray(action))
    release = int(np.nonzero(np.diff(np.asarray(traj.holding[0]).astype(int)) == -1)[0][0])
    moved = (rec["positions"][release, 0, :, :2] - x0[:, :2])[held].mean(axis=0)
    half_pixel = env.camera.table_half_extent() / size
    assert np.linalg.norm(moved - (place - pick)) < half_pixel
    landed = np.append(pick + moved, 0.0)
    assert tuple(np.asarray(env.camera.uv_to_pixel(env.camera.point_to_uv(jnp.asarray(landed)), size))) == tuple(place_pix)


@pytest.fixture(scope="module")
def batch_env():
    return simcloth.make_env("towel", num_envs=3, garment_params={"resolution": 12})


@pytest.fixture(scope="module")
def single_env():
    return simcloth.make_env("towel", num_envs=1, garment_params={"resolution": 12})


def test_crumpling_varies_across_seeds(batch_env):
    s = batch_env.reset(jax.random.key(3))
    nc = np.asarray(s.metrics["nc"])
    assert nc.mean() < 0.95
    assert np.ptp(nc) > 0.02
    assert np.all(np.asarray(s.obs["mask"]).sum(axis=(1, 2)) > 0)


def test_same_key_and_actions_give_identical_observations(batch_env):
    actions = np.array([[0.1, -0.1, 0.3, 0.2], [0.0, 0.0, -0.2, 0.1], [-0.1, 0.05, 0.1, -0.3]], np.float32)
    a = batch_env.step(batch_env.reset(jax.random.key(7)), actions)
    b = batch_env.step(batch_env.reset(jax.random.key(7)), actions)
    for k in ("rgb", "depth", "mask"):
        np.testing.assert_array_equal(np.asarray(a.obs[k]), np.asarray(b.obs[k]))
    np.testing.assert_array_equal(np.asarray(a.x), np.asarray(b.x))


def test_batch_equals_envs_one_by_one(batch_env, single_env):
    keys = jax.random.split(jax.random.key(11), 3)
    actions = np.array([[0.05, 0.0, 0.3, 0.2], [0.0, 0.05, -0.2, 0.1], [-0.05, 0.0, 0.1, -0.3]], np.float32)
    batch = batch_env.step(batch_env.reset(keys), actions)
    for e in range(3):
        one = single_env.step(single_env.reset(keys[e : e + 1]), actions[e : e + 1])
        np.testing.assert_array_equal(np.asarray(batch.x[e]), np.asarray(one.x[0]))
        np.testing.assert_array_equal(np.asarray(batch.obs["rgb"][e]), np.asarray(one.obs["rgb"][0]))
        assert float(batch.metrics["nc"][e]) == float(one.metrics["nc"][0])


def _box_distance(points, centre, half):
    """Distance from points (N, 3) to an axis-aligned box."""
    return np.linalg.norm(np.maximum(np.abs(points - centre) - half, 0.0), axis=-1)


def test_the_cloth_skips_only_approach_steps_in_which_no_finger_can_touch_it(batch_env):
    env = batch_env
    s = env.reset(jax.random.key(4))
    actions = np.array([[0.0, 0.0, 0.3, 0.2], [0.05, -0.05, -0.2, 0.1], [0.95, 0.95, 0.9, 0.9]], np.float32)
    # The same env that simulates the whole descent (no sample is 1 m above the cloth): its plan is uncut.
    whole = simcloth.make_env("towel", num_envs=3, garment_params={"resolution": 12}, approach_margin=1.0)
    _, _, full = whole._plan(s, jnp.asarray(actions))
    cut = env._skip_approach(full, s.x, s.params["scale"])
    skip = np.asarray(full.num_steps - cut.num_steps)
    assert skip[2] >= 8  # a pick on the bare table corner: the descent to a collision distance (36 mm) above it
    tip, gap, x = np.asarray(full.tip), np.asarray(full.gap), np.asarray(s.x)
    for e in range(3):
        np.testing.assert_array_equal(np.asarray(cut.tip[e, : 300]), tip[e, skip[e] : skip[e] + 300])
        h = env.thickness * float(s.params["scale"][e])
        boxes = np.asarray(env.gripper.finger_boxes(jnp.asarray(tip[e]), jnp.asarray(gap[e])))
        dist = lambda k: min(_box_distance(x[e], c, env.gripper.finger_half_extents).min() for c in boxes[k])  # noqa: E731
        assert all(dist(k) > h for k in range(skip[e] + 1))  # every dropped control step is clear of the cloth
    # simulating the whole approach instead changes the result only by the cloth's rest drift
    s_cut, s_whole = env.step(s, actions), whole.step(whole.reset(jax.random.key(4)), actions)
    steps_whole, steps_cut = np.asarray(s_whole.info["sim_steps"]), np.asarray(s_cut.info["sim_steps"])
    assert np.all(steps_whole >= steps_cut) and steps_whole[2] >= steps_cut[2] + 8
    drift = np.abs(np.asarray(s_cut.x) - np.asarray(s_whole.x))[2].max()  # the missed grasp's env
    assert drift < 0.05 * env.thickness


def test_nan_action_raises_and_out_of_range_is_clipped_and_flagged(single_env):
    s = single_env.reset(jax.random.key(0))
    with pytest.raises(ValueError, match="not finite"):
        single_env.step(s, np.array([[0.0, np.nan, 0.1, 0.1]], np.float32))
    with pytest.raises(ValueError, match="shape"):
        single_env.step(s, np.zeros((2, 4), np.float32))
    s2 = single_env.step(s, np.array([[0.0, 0.0, 3.0, -0.2]], np.float32))
    assert bool(s2.info["clipped"][0])
    assert np.all(np.isfinite(np.asarray(s2.x)))
    assert float(s2.metrics["reward"][0]) == -0.5  # max |a| > 0.7


def test_jit_step_runs(single_env):
    s = single_env.reset(jax.random.key(2))
    s2 = jax.jit(single_env.step)(s, jnp.array([[0.0, 0.0, 0.2, 0.2]]))
    assert int(s2.info["step"][0]) == 1
    assert s2.obs["rgb"].shape == (1, 64, 64, 3) and s2.obs["rgb"].dtype == jnp.uint8
    frames = single_env.render(s2, size=96)
    assert frames.shape == (1, 96, 96, 3) and frames.dtype == jnp.uint8


@pytest.mark.slow
def test_200_random_actions_stay_finite_and_bounded():
    env = simcloth.make_env("towel", num_envs=8, garment_params={"resolution": 8})
    s = env.reset(jax.random.key(5))
    key = jax.random.key(6)
    for _ in range(25):  # 8 envs x 25 steps = 200 actions, some outside [-1, 1]
        key, k = jax.random.split(key)
        s = env.step(s, jax.random.uniform(k, (8, 4), minval=-1.2, maxval=1.2))
        x = np.asarray(s.x)
        assert np.all(np.isfinite(x))
        assert np.abs(x[..., :2]).max() < 1.5 and x[..., 2].min() >= 0.0 and x[..., 2].max() < 0.5
        assert np.all(np.isfinite(np.asarray(s.obs["depth"])))


def test_coloured_launches_equal_the_serial_sweep():
    """The GPU path (one launch per colour) and the CPU path (one serial sweep) give the same positions."""
    from simcloth.cloth import _constraints

    mesh, _, solver, x, _, params = _solver_case(res=10)
    rng = np.random.default_rng(0)
    start = (mesh.vertices * 0.9 + rng.normal(0, 0.003, mesh.vertices.shape)).astype(np.float32)
    args = lambda p: [p, solver.ci, solver.cj, solver.crest, solver.ckind, solver.attached,
                      wp.zeros(1, dtype=wp.int32), params["scale"], params["inv_mass"], params["stretch_alpha"],
                      params["bend_alpha"], mesh.num_particles, 1.0 / (0.02 / 16) ** 2]
    serial = wp.array(start, dtype=wp.vec3)
    wp.launch(_constraints, dim=1, inputs=args(serial) + [1, 0, 0])
    coloured = wp.array(start, dtype=wp.vec3)
    for first, count in solver.colors:
        wp.launch(_constraints, dim=count, inputs=args(coloured) + [0, first, count])
    np.testing.assert_array_equal(serial.numpy(), coloured.numpy())
    assert not np.array_equal(serial.numpy(), start)


def _simulator_kernels(caps=(1024,), resident_caps=(1024,)):
    """Every Warp kernel of the simulator: the modules' own, the fused ones for each tile capacity in ``caps`` and
    the resident one for each in ``resident_caps``."""
    from simcloth import cloth, raster, render
    kernels = [k for m in (cloth, render, raster) for k in vars(m).values() if isinstance(k, wp.Kernel)]
    for cap in caps:
        kernels += [cloth._solve_kernel(cap), cloth._contact_kernel(cap), cloth._grid_kernel(1024)]
    return kernels + [cloth._resident_kernel(cap, 1024, 256) for cap in resident_caps]


def test_simulator_kernels_compile_no_adjoints():
    """Nothing differentiates through the Warp kernels, so none builds its adjoint (most of their compile time on
    a fresh machine)."""
    kernels = _simulator_kernels()
    assert len(kernels) > 10
    for k in kernels:
        assert k.options.get("enable_backward", k.module.options["enable_backward"]) is False, k.key


@pytest.mark.skipif(90 not in wp.get_cuda_supported_archs(), reason="this Warp build cannot compile for CUDA")
def test_kernels_compile_for_an_h100_without_one(tmp_path):
    """The CUDA build of every simulator kernel -- the block kernels' shared-memory tiles and barriers only exist
    there -- compiles for sm_90 ahead of time (NVRTC, no GPU needed); the largest tiles that ``solver: fused`` or
    ``resident`` may use stay within an H100's 227 kB of shared memory per block, and two resident blocks of the
    64x64 towel's tile fit one multiprocessor."""
    import json
    from simcloth.cloth import FUSED_MAX_CAPACITY, BLOCK_EXTRA_SHARED, RESIDENT_MAX_CAPACITY, _resident_blocks
    kernels = _simulator_kernels((1024, FUSED_MAX_CAPACITY), (RESIDENT_MAX_CAPACITY,))
    modules = {k.module.name: k.module for k in kernels}
    for name, module in modules.items():
        assert wp.compile_aot_module(module, arch=90, module_dir=tmp_path / name), name
    smem = {k: v for f in tmp_path.glob("*/*.meta") for k, v in json.loads(f.read_text()).items()}
    assert smem and not any("backward" in k for k in smem)
    assert 12 * FUSED_MAX_CAPACITY <= max(smem.values()) <= 12 * FUSED_MAX_CAPACITY + BLOCK_EXTRA_SHARED <= 227 * 1024
    # the resident kernel's two tiles and a few bytes more: what _resident_blocks assumes
    (resident,) = [v for k, v in smem.items() if "resident" in k]
    assert 24 * RESIDENT_MAX_CAPACITY < resident <= 24 * RESIDENT_MAX_CAPACITY + BLOCK_EXTRA_SHARED
    assert _resident_blocks(4096) == 2 and _resident_blocks(RESIDENT_MAX_CAPACITY) == 1


def _tile_element_writes(source: str) -> list[str]:
    """Subscript assignments to shared tiles in Warp code: to a name bound to ``wp.tile_zeros/ones/empty`` or to a
    generic (``Any``) parameter, which the block kernels hand tiles through."""
    import ast
    bad = []
    for fn in ast.walk(ast.parse(source)):
        if not isinstance(fn, ast.FunctionDef):
            continue
        tiles = {a.arg for a in fn.args.args if isinstance(a.annotation, ast.Name) and a.annotation.id == "Any"}
        for node in ast.walk(fn):
            if isinstance(node, ast.Assign) and isinstance(node.value, ast.Call) and \
                    getattr(node.value.func, "attr", "") in ("tile_zeros", "tile_ones", "tile_empty"):
                tiles |= {t.id for t in node.targets if isinstance(t, ast.Name)}
        for node in ast.walk(fn):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target] \
                if isinstance(node, ast.AugAssign) else []
            bad += [f"{fn.name}:{node.lineno}" for t in targets
                    if isinstance(t, ast.Subscript) and isinstance(t.value, ast.Name) and t.value.id in tiles]
    return bad


def test_block_kernels_write_tiles_only_in_lockstep():
    """``tile[i] = v`` on a shared tile is a block barrier; in a loop whose trip count differs between threads it
    deadlocks a GPU (and the CPU, one thread per block, cannot show it). The simulator's kernels write tiles only
    through wp.tile_scatter_masked in lockstep rounds (docs/simcloth.md, "Writing shared memory")."""
    import inspect
    from simcloth import cloth
    assert _tile_element_writes(inspect.getsource(cloth)) == []
    assert _tile_element_writes("def k(q: Any):\n    q[0] = 1\n") == ["k:2"]
    assert _tile_element_writes("def k():\n    t = wp.tile_zeros(shape=4)\n    t[1] += 2.0\n") == ["k:3"]
    assert _tile_element_writes("def k(a: wp.array):\n    a[0] = 1\n") == []


def test_solver_choice():
    """``auto`` is the resident step on the CPU and on a GPU the fused substeps (the fastest there) while the tile
    fits a block, else the split launches; an explicit block solver whose tile cannot fit a GPU block is refused
    up front with the reason."""
    from simcloth.cloth import FUSED_MAX_CAPACITY, RESIDENT_MAX_CAPACITY, _solver_mode
    assert _solver_mode("auto", 4096, cpu=False) == "fused"
    assert _solver_mode("auto", FUSED_MAX_CAPACITY + 1024, cpu=False) == "split"
    assert _solver_mode("auto", FUSED_MAX_CAPACITY + 1024, cpu=True) == "resident"
    assert _solver_mode("fused", FUSED_MAX_CAPACITY, cpu=False) == "fused"
    assert _solver_mode("resident", RESIDENT_MAX_CAPACITY, cpu=False) == "resident"
    assert _solver_mode("resident", 10**6, cpu=True) == "resident"
    with pytest.raises(ValueError, match="resident.*6144 particles.*7168"):
        _solver_mode("resident", RESIDENT_MAX_CAPACITY + 1024, cpu=False)
    with pytest.raises(ValueError, match="fused"):
        _solver_mode("fused", FUSED_MAX_CAPACITY + 1024, cpu=False)
    assert _solver_mode("split", 10**6, cpu=False) == "split"


@pytest.mark.parametrize("cloth, solvers", [({}, ("resident", "fused")), ({"self_collision": False}, ("resident",)),
                                            ({"self_collision_every": 2}, ("resident",))])
def test_block_solvers_equal_the_split_launches(cloth, solvers):
    """The resident control step (one launch) and the fused substeps (four launches each) change no bit of the
    split kernels' result: a crumpled reset and two pick-and-places of a batch, with grasps, self-collision (on,
    off, every second substep) and list rebuilds."""
    def run(solver):
        env = simcloth.make_env("towel", num_envs=2, garment_params={"resolution": 12},
                                cloth={"solver": solver, **cloth})
        assert env.solver.mode == solver
        s = env.reset(jax.random.key(3))
        for k in range(2):
            s = env.step(s, jax.random.uniform(jax.random.key(k), (2, 4), minval=-0.4, maxval=0.4))
        return s, env.solver.skin_stats()

    split, split_stats = run("split")
    assert np.any(np.asarray(split.info["grasped"]) > 0)
    assert np.all(split_stats["rebuilds"] > 1) == cloth.get("self_collision", True)
    for solver in solvers:
        s, stats = run(solver)
        np.testing.assert_array_equal(np.asarray(s.x), np.asarray(split.x), err_msg=solver)
        np.testing.assert_array_equal(np.asarray(s.v), np.asarray(split.v), err_msg=solver)
        for key in ("rebuilds", "peak"):
            np.testing.assert_array_equal(stats[key], split_stats[key], err_msg=f"{solver} {key}")


def test_bad_solver_name_is_refused():
    with pytest.raises(ValueError, match="solver"):
        ClothConfig(solver="tiles")
    with pytest.raises(ValueError, match="solver_threads.*1..1024"):
        ClothConfig(solver_threads=2048)


def _folded_state(mesh, h, seed=0):
    """A towel folded onto itself with its layers 0.8 contact distances apart, jittered: many cloth contacts."""
    rng = np.random.default_rng(seed)
    p = mesh.vertices.astype(np.float64).copy()
    top = p[:, 0] > 0
    p[top, 0] = -p[top, 0]
    p[:, 2] = 0.5 * h + np.where(top, 0.8 * h, 0.0)
    return (p + rng.normal(0, 0.2 * h, p.shape)).astype(np.float32)


def _brute_force_contacts(solver, mesh, p):
    """Per particle, the partners within the contact distance that the rest-pose filter allows (O(N^2))."""
    h = solver.thickness
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    dr = mesh.vertices[:, None] - mesh.vertices[None]
    may = (np.hypot(dr[..., 0], dr[..., 1]) > 1.5 * h) | (np.abs(dr[..., 2]) > solver.layer_dz)
    return (d < h) & (d > 1e-9) & may


def test_neighbour_lists_find_every_contact_the_brute_force_finds():
    """Lists built on a folded towel hold every contact; after moves that bring no two particles closer by more
    than the skin they still do, without a rebuild -- and a move that may flags the env."""
    from simcloth.cloth import _collide

    mesh, _, solver, _, _, params = _solver_case(res=20)
    n, h = mesh.num_particles, solver.thickness
    zero = wp.zeros(1, dtype=wp.int32)
    rec = dict(record_cmd=True)
    skin = [solver._skin_launches(solver.p, zero, params["scale"], parity, rec) for parity in (0, 1)]
    p0 = _folded_state(mesh, h)
    x = wp.array(p0, dtype=wp.vec3)  # previous positions (friction only)

    def contacts(p):
        solver.p.assign(p)
        wp.launch(_collide, dim=n, inputs=[x, solver.p, solver.attached, zero, params["scale"], params["table_mu"],
                                           params["self_mu"], zero, wp.zeros((1, 1), dtype=wp.vec3),
                                           wp.zeros((1, 1), dtype=float), solver.finger_half, solver.nbr,
                                           solver.nbr_count, 1, n, 0, 0.0, h, 1e-3],
                  outputs=[solver.p2, solver.contacts])
        return solver.contacts.numpy()

    solver.p.assign(p0)
    solver.stale.fill_(1)
    solver._run_skin(skin[0], 0)
    truth = _brute_force_contacts(solver, mesh, p0)
    rows = solver.nbr.numpy()
    counts = solver.nbr_count.numpy()
    assert truth.sum() > n  # the fold really touches
    for i in range(n):
        row = rows[i, :counts[i]]
        assert np.all(np.diff(row) > 0)  # sorted, no duplicates
        assert set(np.flatnonzero(truth[i])) <= set(row)
    np.testing.assert_array_equal(contacts(p0), truth.sum(1))
    assert solver.skin_stats()["overflow"].sum() == 0

    def stale_after_check(p, parity):
        solver.p.assign(p)
        skin[parity][0].launch()  # the check alone
        return int(solver.stale.numpy()[parity, 0])

    # Every particle moves at random within a box of diagonal 0.95 skin, and all together 2 skins along x (a
    # common move changes no distance): still within the lists' guarantee, though most moved farther than skin/2.
    rng = np.random.default_rng(1)
    step = rng.uniform(-0.5, 0.5, p0.shape) * (0.95 * solver.skin / np.sqrt(3)) + [2 * solver.skin, 0, 0]
    p1 = (p0 + step).astype(np.float32)
    assert stale_after_check(p1, 1) == 0
    np.testing.assert_array_equal(contacts(p1), _brute_force_contacts(solver, mesh, p1).sum(1))
    # one particle 1.05 skins from where the others stay: two may have approached by more than the skin
    p2 = p0.copy()
    p2[7] += np.array([1.05 * solver.skin, 0, 0], np.float32)
    assert stale_after_check(p2, 0) == 1
    p2[7] = p0[7] + np.array([0.95 * solver.skin, 0, 0], np.float32)
    assert stale_after_check(p2, 1) == 0


def _drop_folded(res, **cloth):
    """A towel folded in two (layers overlapping, jittered) dropped from 5 cm, its top layer dragged 12 cm by a
    corner, then left to settle: many cloth contacts (without self-collision the layers merge)."""
    mesh, _, solver, x, v, params = _solver_case(res=res, max_settle_steps=30, **cloth)
    p = _folded_state(mesh, solver.thickness) + np.array([0, 0, 0.05], np.float32)
    x.assign(p)
    corner = int(np.argmax(mesh.vertices[:, 0] + mesh.vertices[:, 1]))  # (+x, +y): folded onto the top layer
    t = 40
    tip = np.repeat(p[corner][None, None], t, axis=1)
    tip[0, :, 0] += np.clip(np.arange(t) - 10, 0, 20) * 0.006  # 12 cm drag after the fall
    tip[0, :, 2] = p[corner, 2] - 0.05 + np.clip(np.arange(t) - 8, 0, 2) * 0.01
    hold = np.zeros((1, t))
    hold[0, 8:32] = 1
    _, grasped = _run(solver, x, v, params, tip, hold, active=np.ones((1, t)), attach=corner)
    assert grasped == 1
    return x.numpy(), solver.skin_stats()


def test_skin_changes_speed_never_the_result():
    """Contacts within h are exact whatever the skin, and rows are sorted: bit-identical cloth."""
    a, stats_a = _drop_folded(16, self_collision_skin=0.25)
    b, stats_b = _drop_folded(16, self_collision_skin=1.0)
    assert stats_a["rebuilds"][0] > stats_b["rebuilds"][0] > 1
    assert stats_a["overflow"][0] == stats_b["overflow"][0] == 0
    np.testing.assert_array_equal(a, b)
    for other in (dict(self_collision=False), dict(self_collision_every=2)):  # contacts did shape the pile
        assert np.abs(_drop_folded(16, **other)[0] - a).max() > 1e-3


@pytest.mark.slow
def test_no_neighbour_list_overflow_on_crumpled_32_towels():
    env = simcloth.make_env("towel", num_envs=2, garment_params={"resolution": 32})
    s = env.reset(jax.random.key(3))  # lift-and-drop crumpling: the densest piles
    s = env.step(s, jnp.array([[0.0, 0.0, 0.3, 0.2], [0.1, -0.1, -0.3, 0.0]]))
    stats = env.solver.skin_stats()
    assert np.all(stats["overflow"] == 0)
    assert np.all(stats["peak"] <= 0.75 * env.cfg.cloth.self_collision_neighbors)
    assert np.all(stats["rebuilds"] > 0)
