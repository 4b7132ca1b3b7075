"""Batched position-based cloth solver in Warp kernels.

Model: particles joined by stretch/shear and bend distance constraints, solved with XPBD "small steps" (many
substeps, one Gauss-Seidel sweep each; Macklin et al. 2019, "Small Steps in Physics Simulation"). Every substep
predicts positions under gravity, sweeps the constraints colour by colour (no two constraints of a colour share a
particle), applies long-range attachments to a grasped particle, resolves particle self-collision (neighbour
lists), one-way collision with the gripper's finger boxes and table contact with Coulomb friction in one Jacobi
pass, then derives velocities from the position change. Three solvers run these passes with the same arithmetic
(``ClothConfig.solver``): a launch per pass and, on a GPU, per colour (split); four launches per substep with a
thread block per env and its positions in shared memory (fused, :func:`_solve_kernel`); or one such launch per
control step (resident, :func:`_resident_kernel`). Contact pushes are capped per substep so a deep overlap never
launches the cloth. No float atomics touch positions, so a batch is bit-identical to its envs stepped alone on the
CPU.

All envs share one topology; env e owns particles ``[e*N, (e+1)*N)`` of flat arrays. Per-env parameters (scale,
inverse mass, compliance, friction) are arrays of length E. Self-collision walks per-particle neighbour (Verlet)
lists: every partner within h + skin that the rest-pose filter allows, sorted by id. An env's lists are rebuilt
once two of its particles may have approached by more than the skin since the last build (the box of their
displacements has a diagonal longer than the skin; a block-wide reduction per env), so no contact within h
is missed and the result does not depend on the skin. Rebuilds counting-sort the particles into a per-env hash of
cells (key = env · T + bucket): envs never share a bucket, so the cost does not grow with the batch. (``wp.HashGrid``
wraps cell coordinates modulo its dimensions, which made every env of a batch land in the same buckets.)

One call of :meth:`ClothSolver.simulate` runs one primitive: control steps follow a precomputed gripper trajectory
(finger poses interpolated linearly across substeps), particles in the jaw are attached when it closes and
released when it opens, and once an env's primitive is over it settles until no particle's net speed over windows
of ``settle_window`` control steps exceeded ``settle_speed`` for ``settle_steps`` control steps (at most
``max_settle_steps``); settled envs are frozen.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import warp as wp

from clothwm.config import check
from simcloth.topology import SpringTable, color_constraints, particle_spacing, springs_rest

wp.set_module_options({"enable_backward": False})  # nothing differentiates through them; adjoints cost compile time


SOLVERS = ("auto", "resident", "fused", "split")


@dataclasses.dataclass(frozen=True)
class ClothConfig:
    """Cloth physics, SI units. Defaults and reasons are in docs/simcloth.md."""

    substeps: int = 16  # per control step; with control_dt = 0.02 s this is a 1.25 ms substep
    gravity: float = -9.81  # m/s^2 along z
    damping: float = 1.0  # 1/s, linear velocity damping (air drag and internal friction stand-in)
    stretch_compliance: float = 0.0  # m/N; 0 = as inextensible as the substeps allow
    bend_compliance: float = 2.0e-4  # m/N; resistance to folding (small = drapes like fabric)
    thickness: float = 0.0  # collision distance between particles (m); 0 = the particle spacing (as SoftGym: radius = spacing)
    self_friction: float = 0.6  # Coulomb-like coefficient between touching cloth particles
    self_collision: bool = True
    self_collision_every: int = 1  # resolve cloth-cloth contacts every N-th substep (N > 1 trades accuracy for speed)
    self_collision_skin: float = 0.5  # neighbour-list margin in contact distances (0.5: fastest on GPUs)
    # neighbour-list capacity per particle (overflow is counted: skin_stats); 64 overflowed on crumpled 64x64 towels
    self_collision_neighbors: int = 128
    # "resident": a control step in one launch, an env's cloth in one block's shared memory; "fused": a substep in
    # four such launches; "split": a launch per pass; "auto": resident on the CPU, split on a GPU (docs/simcloth.md)
    solver: str = "auto"
    solver_threads: int = 256  # threads per env (one block) of the resident / fused kernels on a GPU
    separation_speed: float = 1.0  # m/s: cap on how fast contacts (cloth-cloth, fingers) push particles out
    mass_per_area: float = 3.125  # kg/m^2 -> a 0.4 m towel weighs 0.5 kg as in the benchmark
    settle_speed: float = 0.03  # m/s: at rest below this for settle_steps control steps (0.6 mm per control step)
    settle_steps: int = 10
    settle_window: int = 5  # control steps per speed measurement (net displacement, so contact jitter cancels)
    max_settle_steps: int = 200
    max_speed: float = 10.0  # m/s clamp that keeps a bad grasp from launching particles

    def __post_init__(self):
        check(self.substeps >= 1, "substeps", "must be >= 1")
        check(self.stretch_compliance >= 0, "stretch_compliance", "must be >= 0")
        check(self.bend_compliance >= 0, "bend_compliance", "must be >= 0")
        check(self.thickness >= 0, "thickness", "must be >= 0")
        check(self.self_friction >= 0, "self_friction", "must be >= 0")
        check(self.mass_per_area > 0, "mass_per_area", "must be > 0")
        check(self.damping >= 0, "damping", "must be >= 0")
        check(self.settle_speed > 0, "settle_speed", "must be > 0")
        check(self.settle_steps >= 1, "settle_steps", "must be >= 1")
        check(self.settle_window >= 1, "settle_window", "must be >= 1")
        check(self.max_settle_steps >= 0, "max_settle_steps", "must be >= 0")
        check(self.max_speed > 0, "max_speed", "must be > 0")
        check(self.separation_speed > 0, "separation_speed", "must be > 0")
        check(self.self_collision_every >= 1, "self_collision_every", "must be >= 1")
        check(self.self_collision_skin > 0, "self_collision_skin", "must be > 0")
        check(self.self_collision_neighbors >= 1, "self_collision_neighbors", "must be >= 1")
        check(self.solver in SOLVERS, "solver", f"must be one of {', '.join(SOLVERS)}, got {self.solver!r}")
        check(1 <= self.solver_threads <= 1024, "solver_threads",
              f"must be 1..1024 (threads of a CUDA block), got {self.solver_threads}")


FUSED_MAX_SHARED_BYTES = 160 * 1024  # shared memory the block kernels may use per env on a GPU (H100: 227 kB)
# ... which holds this many particles' positions (12 bytes each; tiles come in multiples of 1,024): 13,312 for the
# fused substep kernels, 6,144 for the resident control step (two positions a particle)
FUSED_MAX_CAPACITY = FUSED_MAX_SHARED_BYTES // 12 // 1024 * 1024
RESIDENT_MAX_CAPACITY = FUSED_MAX_SHARED_BYTES // 24 // 1024 * 1024
BLOCK_EXTRA_SHARED = 64  # bytes a block kernel uses beside its position tiles (barrier tile, block reductions)
ROW = wp.constant(16)  # hash buckets per row of cells along x: a row's neighbouring cells are neighbouring buckets


@wp.func
def _row_base(e: int, cy: int, cz: int, table: int):
    """First bucket of the cell row (*, cy, cz) in env e's table of ``table`` (a power of two) buckets.

    Cell (cx, cy, cz) goes to bucket base + cx mod ROW, so the three x-neighbours of a cell are (up to a wrap at
    the row's end) three consecutive buckets -- one contiguous range of the counting-sorted ids.
    """
    h = (wp.uint32(cy) * wp.uint32(19349663)) ^ (wp.uint32(cz) * wp.uint32(83492791))
    return e * table + wp.int32(h & wp.uint32(table // ROW - 1)) * ROW


@wp.func
def _cell_of(q: wp.vec3, inv_cell: float):
    return wp.vec3i(int(wp.floor(q[0] * inv_cell)), int(wp.floor(q[1] * inv_cell)), int(wp.floor(q[2] * inv_cell)))


@wp.func
def _lerp_tip(tip: wp.array2d(dtype=wp.vec3), e: int, k: int, a: float):
    return tip[e, wp.max(k - 1, 0)] * (1.0 - a) + tip[e, k] * a


@wp.func
def _lerp_gap(gap: wp.array2d(dtype=float), e: int, k: int, a: float):
    return gap[e, wp.max(k - 1, 0)] * (1.0 - a) + gap[e, k] * a


@wp.func
def _predicted(x: wp.vec3, v: wp.vec3, dt: float, gravity: float, damping: float, max_speed: float):
    """A free particle's position after one substep of gravity and damping (speed clamped)."""
    vel = (v + wp.vec3(0.0, 0.0, gravity * dt)) * wp.max(0.0, 1.0 - damping * dt)
    s = wp.length(vel)
    if s > max_speed:
        vel = vel * (max_speed / s)
    return x + vel * dt


@wp.kernel
def _predict(
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    frozen: wp.array(dtype=wp.int32),
    attached: wp.array(dtype=wp.int32),
    attach_offset: wp.array(dtype=wp.vec3),
    tip: wp.array2d(dtype=wp.vec3),
    n: int,
    k: int,
    a: float,
    dt: float,
    gravity: float,
    damping: float,
    max_speed: float,
    p: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    e = i // n
    if frozen[e] != 0:
        p[i] = x[i]
    elif attached[i] != 0:
        p[i] = _lerp_tip(tip, e, k, a) + attach_offset[i]
    else:
        p[i] = _predicted(x[i], v[i], dt, gravity, damping, max_speed)


@wp.func
def _may_touch(rest_pos: wp.array(dtype=wp.vec3), li: int, lj: int, s_e: float, h: float, layer_dz: float):
    """Static pair filter: particles this close in the rest pose are mesh neighbours, not contacts -- unless they
    lie on different layers of a garment (front vs back), which must never pass through each other."""
    dr = rest_pos[li] - rest_pos[lj]
    far = wp.sqrt(dr[0] * dr[0] + dr[1] * dr[1]) * s_e > 1.5 * h
    return far or wp.abs(dr[2]) > layer_dz


NO_SPREAD = 1.0e30  # an empty displacement box: lo = +NO_SPREAD, hi = -NO_SPREAD


@wp.func
def _block_max(x: float):
    return wp.tile_extract(wp.tile_max(wp.tile(x)), 0)


@wp.func
def _block_outgrew(lo: wp.vec3, hi: wp.vec3, skin: float):
    """Whether an env's lists are stale, from each thread's box (componentwise ``lo``..``hi``) of the
    displacements of its particles since the last build; every thread of the block must call it, and every
    thread gets the answer. Stale once the box over the whole block has a diagonal longer than the skin: two
    particles then may have approached by more than the skin, and before that a pair farther apart than h + skin
    at the build is still at least h apart (no contact). A displacement common to all particles (cloth carried by
    the gripper) does not count, where a per-particle test (|d| > skin / 2) would rebuild after half the skin."""
    d = wp.vec3(_block_max(hi[0]) + _block_max(-lo[0]), _block_max(hi[1]) + _block_max(-lo[1]),
                _block_max(hi[2]) + _block_max(-lo[2]))
    return wp.length(d) > skin


@wp.kernel(module="unique", enable_backward=False)
def _skin_check(
    p: wp.array(dtype=wp.vec3),
    x_build: wp.array(dtype=wp.vec3),
    frozen: wp.array(dtype=wp.int32),
    scale: wp.array(dtype=float),
    n: int,
    skin: float,
    parity: int,
    stale: wp.array2d(dtype=wp.int32),
):
    """The split launches' staleness check (_block_outgrew), a thread block per env. (A thread per particle
    with min/max atomics into a per-env box took 1.05 s of a 256-env step on an H100 where the test on single
    displacements had taken 0.05 s: every thread of an env hit the same address.)

    ``stale`` has two rows used on alternate checks: a check sets row ``parity`` and clears the other one for the
    next check, so no separate clearing launch (and no host sync) is needed.
    """
    e, lane = wp.tid()
    if lane == 0:
        stale[1 - parity, e] = 0
    if frozen[e] != 0:  # the same for the whole block
        return
    lo = wp.vec3(NO_SPREAD)
    hi = wp.vec3(-NO_SPREAD)
    for li in range(lane, n, wp.block_dim()):
        d = p[e * n + li] - x_build[e * n + li]
        lo = wp.min(lo, d)
        hi = wp.max(hi, d)
    outgrew = _block_outgrew(lo, hi, skin * scale[e])
    if lane == 0 and outgrew:
        stale[parity, e] = 1


@wp.kernel
def _grid_clear(stale: wp.array2d(dtype=wp.int32), parity: int, table: int, count: wp.array(dtype=wp.int32)):
    b = wp.tid()
    if stale[parity, b // table] != 0:
        count[b] = 0


@wp.func
def _count_into_bucket(
    q: wp.vec3,
    i: int,
    e: int,
    scale: wp.array(dtype=float),
    inv_cell: float,
    table: int,
    cell: wp.array(dtype=wp.vec3i),
    key: wp.array(dtype=wp.int32),
    slot: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
):
    """Counting sort, pass 1 for particle i of env e at q: its cell, bucket and place in the bucket."""
    c = _cell_of(q, inv_cell / scale[e])
    cell[i] = c
    k = _row_base(e, c[1], c[2], table) + (c[0] & (ROW - 1))
    key[i] = k
    slot[i] = wp.atomic_add(count, k, 1)


@wp.kernel
def _grid_count(
    p: wp.array(dtype=wp.vec3),
    stale: wp.array2d(dtype=wp.int32),
    parity: int,
    scale: wp.array(dtype=float),
    n: int,
    inv_cell: float,
    table: int,
    cell: wp.array(dtype=wp.vec3i),
    key: wp.array(dtype=wp.int32),
    slot: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
):
    """Counting sort, pass 1: each particle's cell, bucket and place in its bucket (envs that need a rebuild)."""
    i = wp.tid()
    e = i // n
    if stale[parity, e] == 0:
        return
    _count_into_bucket(p[i], i, e, scale, inv_cell, table, cell, key, slot, count)


@wp.kernel
def _grid_scatter(
    stale: wp.array2d(dtype=wp.int32),
    parity: int,
    n: int,
    key: wp.array(dtype=wp.int32),
    slot: wp.array(dtype=wp.int32),
    start: wp.array(dtype=wp.int32),
    items: wp.array(dtype=wp.int32),
):
    """Counting sort, pass 2 (after an exclusive scan of the counts): particle ids grouped by bucket. The order
    inside a bucket follows the atomics and may vary on the GPU; the lists built from it are sorted."""
    i = wp.tid()
    if stale[parity, i // n] != 0:
        items[start[key[i]] + slot[i]] = i


SCAN_CHUNK = 1024  # buckets per tile of the fused bucket scan (8 kB of shared memory: the tile and its scan)


def _sort_func(chunk: int):
    """Counting sort of env e's n particles (positions ``p[e * n + li - off]``) into its ``table`` buckets (a
    multiple of ``chunk``) by the threads of one block: clear, count, exclusive scan (in tiles of ``chunk``
    buckets) and scatter, with block barriers (``sync``: any shared tile) between them. Writes what _grid_clear ..
    _grid_scatter do."""

    @wp.func
    def sort_env(
        e: int,
        lane: int,
        p: Any,
        off: int,
        scale: wp.array(dtype=float),
        inv_cell: float,
        n: int,
        table: int,
        sync: Any,
        cell: wp.array(dtype=wp.vec3i),
        key: wp.array(dtype=wp.int32),
        slot: wp.array(dtype=wp.int32),
        count: wp.array(dtype=wp.int32),
        start: wp.array(dtype=wp.int32),
        items: wp.array(dtype=wp.int32),
    ):
        bd = wp.block_dim()
        base = e * table
        for b in range(lane, table, bd):
            count[base + b] = 0
        wp.tile_scatter_masked(sync, 0, sync[0], False)  # barrier: the block's global writes are visible after it
        for li in range(lane, n, bd):
            i = e * n + li
            _count_into_bucket(p[i - off], i, e, scale, inv_cell, table, cell, key, slot, count)
        wp.tile_scatter_masked(sync, 0, sync[0], False)
        carry = e * n  # items of the envs before this one (each env has n): the global scan's offset
        for o in range(0, table, chunk):
            t = wp.tile_load(count, shape=chunk, offset=base + o)
            scan = wp.tile_scan_exclusive(t) + wp.tile_full(chunk, carry, dtype=wp.int32)
            wp.tile_store(start, scan, offset=base + o)
            carry += wp.tile_sum(t)[0]
        wp.tile_scatter_masked(sync, 0, sync[0], False)
        for li in range(lane, n, bd):
            i = e * n + li
            items[start[key[i]] + slot[i]] = i

    return sort_env


def _grid_kernel(chunk: int):
    """The counting sort of every stale env in one launch, a thread block per env (see _sort_func). Envs that are
    not stale return at once, so the cost follows the rebuilds, not the batch (the split form clears and scans
    every env's table on every contact substep)."""
    sort_env = _sort_func(chunk)

    @wp.kernel(module="unique", enable_backward=False)
    def grid(
        p: wp.array(dtype=wp.vec3),
        stale: wp.array2d(dtype=wp.int32),
        parity: int,
        scale: wp.array(dtype=float),
        inv_cell: float,
        n: int,
        table: int,
        cell: wp.array(dtype=wp.vec3i),
        key: wp.array(dtype=wp.int32),
        slot: wp.array(dtype=wp.int32),
        count: wp.array(dtype=wp.int32),
        start: wp.array(dtype=wp.int32),
        items: wp.array(dtype=wp.int32),
    ):
        e, lane = wp.tid()
        if stale[parity, e] == 0:  # the same for the whole block
            return
        sync = wp.tile_zeros(shape=1, dtype=wp.int32, storage="shared")  # only for barriers
        sort_env(e, lane, p, 0, scale, inv_cell, n, table, sync, cell, key, slot, count, start, items)

    return grid


@wp.func
def _build_row(
    i: int,
    e: int,
    li: int,
    p: Any,
    off: int,
    rest_pos: wp.array(dtype=wp.vec3),
    scale: wp.array(dtype=float),
    cell: wp.array(dtype=wp.vec3i),
    items: wp.array(dtype=wp.int32),
    start: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    table: int,
    thickness: float,
    reach: float,
    layer_dz: float,
    x_build: wp.array(dtype=wp.vec3),
    nbr: wp.array2d(dtype=wp.int32),
    nbr_count: wp.array(dtype=wp.int32),
    rebuilds: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
    peak: wp.array(dtype=wp.int32),
):
    """Row i (particle li of env e, at ``p[i - off]``) of the neighbour list: every j within ``reach`` (= h + skin)
    that may touch i, in increasing j.

    Each thread writes only its own row, and a row's content and order depend only on positions, so the list is
    deterministic on every device. A full row keeps its lowest ids and counts the particle in ``overflow``.
    """
    if li == 0:
        wp.atomic_add(rebuilds, e, 1)
    s_e = scale[e]
    h = thickness * s_e
    r2 = reach * s_e * reach * s_e
    cap = nbr.shape[1]
    pi = p[i - off]
    c = cell[i]
    cnt = int(0)
    lost = int(0)
    for row in range(9):
        cy = c[1] + row % 3 - 1
        cz = c[2] + row // 3 - 1
        base = _row_base(e, cy, cz, table)
        lo = (c[0] - 1) & (ROW - 1)
        hi = lo + 2  # the row's buckets lo..hi, wrapping past ROW - 1 to 0..hi - ROW
        for part in range(2):
            a = lo
            b = wp.min(hi, ROW - 1)
            if part == 1:
                a = 0
                b = hi - ROW
            if b < a:
                continue
            for s in range(start[base + a], start[base + b] + count[base + b]):
                j = items[s]
                cj = cell[j]
                # skip i itself and particles of other cells that share these buckets (hash collisions): each
                # candidate is then seen exactly once
                if j == i or cj[1] != cy or cj[2] != cz or wp.abs(cj[0] - c[0]) > 1:
                    continue
                d = pi - p[j - off]
                if wp.dot(d, d) >= r2:  # (Warp's `or` does not short-circuit: test the cheap part first)
                    continue
                if not _may_touch(rest_pos, li, j - (i - li), s_e, h, layer_dz):
                    continue
                k = cnt
                if cnt == cap:
                    lost = 1
                    if j > nbr[i, cap - 1]:
                        continue
                    k = cap - 1  # drop the largest id for j
                else:
                    cnt += 1
                while k > 0:  # insertion sort: keep the row in increasing j
                    if nbr[i, k - 1] < j:
                        break
                    nbr[i, k] = nbr[i, k - 1]
                    k -= 1
                nbr[i, k] = j
    nbr_count[i] = cnt
    x_build[i] = pi
    wp.atomic_max(peak, e, cnt)
    if lost != 0:
        wp.atomic_add(overflow, e, 1)


@wp.kernel
def _skin_build(
    p: wp.array(dtype=wp.vec3),
    rest_pos: wp.array(dtype=wp.vec3),
    stale: wp.array2d(dtype=wp.int32),
    parity: int,
    scale: wp.array(dtype=float),
    cell: wp.array(dtype=wp.vec3i),
    items: wp.array(dtype=wp.int32),
    start: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    n: int,
    table: int,
    thickness: float,
    reach: float,
    layer_dz: float,
    x_build: wp.array(dtype=wp.vec3),
    nbr: wp.array2d(dtype=wp.int32),
    nbr_count: wp.array(dtype=wp.int32),
    rebuilds: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
    peak: wp.array(dtype=wp.int32),
):
    """The neighbour lists of the stale envs, a thread per row (see _build_row)."""
    i = wp.tid()
    e = i // n
    if stale[parity, e] == 0:
        return
    _build_row(i, e, i - e * n, p, 0, rest_pos, scale, cell, items, start, count, table, thickness, reach, layer_dz,
               x_build, nbr, nbr_count, rebuilds, overflow, peak)


@wp.func
def _xpbd_shift(pi: wp.vec3, pj: wp.vec3, wi: float, wj: float, alpha: float, rest: float, inv_dt2: float):
    """XPBD distance constraint between two particles (one iteration, lambda starting at 0): the shift of i
    (subtract it) and of j (add it)."""
    denom = wi + wj + alpha * inv_dt2
    d = pi - pj
    dist = wp.length(d)
    lam = float(0.0)
    if denom > 0.0 and dist > 1.0e-9:
        lam = (dist - rest) / (denom * dist)
    return d * (wi * lam), d * (wj * lam)


@wp.func
def _constraint_terms(c: int, i: int, j: int, ckind: wp.array(dtype=wp.int32), attached: wp.array(dtype=wp.int32),
                      w: float, stretch_alpha: float, bend_alpha: float):
    """Inverse masses (0 when attached to the jaw) and compliance of constraint c between particles i, j."""
    wi = w
    wj = w
    if attached[i] != 0:
        wi = 0.0
    if attached[j] != 0:
        wj = 0.0
    alpha = stretch_alpha
    if ckind[c] == 1:
        alpha = bend_alpha
    return wi, wj, alpha


@wp.func
def _project(
    p: wp.array(dtype=wp.vec3),
    c: int,
    e: int,
    ci: wp.array(dtype=wp.int32),
    cj: wp.array(dtype=wp.int32),
    crest: wp.array(dtype=float),
    ckind: wp.array(dtype=wp.int32),
    attached: wp.array(dtype=wp.int32),
    scale: float,
    w: float,
    stretch_alpha: float,
    bend_alpha: float,
    n: int,
    inv_dt2: float,
):
    """Constraint c of env e on the flat position array."""
    i = e * n + ci[c]
    j = e * n + cj[c]
    wi, wj, alpha = _constraint_terms(c, i, j, ckind, attached, w, stretch_alpha, bend_alpha)
    si, sj = _xpbd_shift(p[i], p[j], wi, wj, alpha, crest[c] * scale, inv_dt2)
    p[i] = p[i] - si
    p[j] = p[j] + sj


@wp.kernel
def _constraints(
    p: wp.array(dtype=wp.vec3),
    ci: wp.array(dtype=wp.int32),
    cj: wp.array(dtype=wp.int32),
    crest: wp.array(dtype=float),
    ckind: wp.array(dtype=wp.int32),
    attached: wp.array(dtype=wp.int32),
    frozen: wp.array(dtype=wp.int32),
    scale: wp.array(dtype=float),
    inv_mass: wp.array(dtype=float),
    stretch_alpha: wp.array(dtype=float),
    bend_alpha: wp.array(dtype=float),
    n: int,
    inv_dt2: float,
    serial: int,
    first: int,
    count: int,
):
    """Gauss-Seidel sweep over the colour-grouped constraints.

    GPU (serial = 0): one launch per colour [first, first + count), dim = E * count, a thread per constraint --
    no two constraints of a colour share a particle. CPU (serial = 1): one launch, dim = E, each thread walks all
    constraints in colour order: the same arithmetic in the same order, without a launch per colour.
    """
    tid = wp.tid()
    if serial != 0:
        if frozen[tid] == 0:
            for c in range(ci.shape[0]):
                _project(p, c, tid, ci, cj, crest, ckind, attached, scale[tid], inv_mass[tid],
                         stretch_alpha[tid], bend_alpha[tid], n, inv_dt2)
    else:
        e = tid // count
        if frozen[e] == 0:
            _project(p, first + tid - e * count, e, ci, cj, crest, ckind, attached, scale[e], inv_mass[e],
                     stretch_alpha[e], bend_alpha[e], n, inv_dt2)


@wp.func
def _tethered(pi: wp.vec3, pa: wp.vec3, limit: float):
    """pi pulled back to within ``limit`` (the rest-surface distance) of the grasped anchor at pa."""
    d = pi - pa
    dist = wp.length(d)
    if dist > limit:
        return pa + d * (limit / dist)
    return pi


@wp.kernel
def _tether(
    p: wp.array(dtype=wp.vec3),
    anchor: wp.array(dtype=wp.int32),
    attached: wp.array(dtype=wp.int32),
    frozen: wp.array(dtype=wp.int32),
    geodesic: wp.array2d(dtype=wp.float16),
    scale: wp.array(dtype=float),
    n: int,
):
    """Long-range attachment: no particle may be farther from the grasped anchor than along the rest surface.

    Without it the whole weight of a hanging cloth rests on the few springs next to the grasp and those stretch
    far more than fabric does (Kim et al. 2012, "Long Range Attachments").
    """
    i = wp.tid()
    e = i // n
    la = anchor[e]
    if frozen[e] != 0 or la >= n or attached[i] != 0:
        return
    p[i] = _tethered(p[i], p[e * n + la], float(geodesic[la, i - e * n]) * scale[e])


# Writes into shared-memory tiles: Warp's element assignment ``tile[i] = v`` ends in a block barrier, so in a loop
# whose trip count differs between a block's threads it deadlocks on a GPU (NVIDIA/warp#1298), and even in
# step it costs a barrier per element. The block kernels therefore write tiles only with wp.tile_scatter_masked in
# lockstep rounds: every thread runs the same number of rounds, a thread whose slot is past the end computes on a
# clamped index and writes nothing. The CPU runs a block as one thread, where rounds are the serial loop.


@wp.func
def _rounds(count: int, bd: int):
    return (count + bd - 1) // bd


@wp.func
def _slot(r: int, lane: int, count: int):
    """This thread's item in lockstep round r: its index, clamped to the last item, and whether it is a real one."""
    j = r * wp.block_dim() + lane
    return wp.min(j, count - 1), j < count


@wp.func
def _predict_into(
    q: Any,
    xsrc: Any,
    xoff: int,
    v: wp.array(dtype=wp.vec3),
    attached: wp.array(dtype=wp.int32),
    attach_offset: wp.array(dtype=wp.vec3),
    held: wp.vec3,
    base: int,
    n: int,
    lane: int,
    dt: float,
    gravity: float,
    damping: float,
    max_speed: float,
):
    """Predicted positions of env particles base..base + n - 1 into tile q (positions at ``xsrc[i - xoff]``)."""
    bd = wp.block_dim()
    for r in range(_rounds(n, bd)):
        li, on = _slot(r, lane, n)
        i = base + li
        pi = wp.vec3(0.0)
        if attached[i] != 0:
            pi = held + attach_offset[i]
        else:
            pi = _predicted(xsrc[i - xoff], v[i], dt, gravity, damping, max_speed)
        wp.tile_scatter_masked(q, li, pi, on)


@wp.func
def _sweep(
    q: Any,
    base: int,
    lane: int,
    ci: wp.array(dtype=wp.int32),
    cj: wp.array(dtype=wp.int32),
    crest: wp.array(dtype=float),
    ckind: wp.array(dtype=wp.int32),
    color_first: wp.array(dtype=wp.int32),
    color_count: wp.array(dtype=wp.int32),
    attached: wp.array(dtype=wp.int32),
    s_e: float,
    w: float,
    stretch_alpha: float,
    bend_alpha: float,
    inv_dt2: float,
):
    """One Gauss-Seidel sweep of the constraints over the env's positions in tile q, colour by colour. A colour's
    constraints share no particle, so its threads never touch the same entry; the rounds' barriers separate the
    colours."""
    bd = wp.block_dim()
    for col in range(color_first.shape[0]):
        first = color_first[col]
        count = color_count[col]
        for r in range(_rounds(count, bd)):
            slot, on = _slot(r, lane, count)
            c = first + slot
            li = ci[c]
            lj = cj[c]
            wi, wj, alpha = _constraint_terms(c, base + li, base + lj, ckind, attached, w, stretch_alpha, bend_alpha)
            si, sj = _xpbd_shift(q[li], q[lj], wi, wj, alpha, crest[c] * s_e, inv_dt2)
            pi = q[li] - si
            pj = q[lj] + sj
            wp.tile_scatter_masked(q, li, pi, on)
            wp.tile_scatter_masked(q, lj, pj, on)


def _tile_capacity(n: int) -> int:
    """Shared-memory positions per block for n particles: n rounded up to a multiple of 1,024, so that meshes of
    similar size share one compiled kernel (a tile's size is a compile-time constant)."""
    return -(-n // 1024) * 1024


def _solve_kernel(cap: int):
    """The predict, constraint-sweep, tether and skin-check passes of one substep fused into one kernel: a thread
    block per env keeps the env's n <= ``cap`` predicted positions in shared memory through the colour-by-colour sweep
    (block barriers instead of launches), then writes them to ``p``. The same arithmetic in the same
    order as the separate kernels, so results are identical; on the CPU a block is one thread (the serial sweep).
    """

    @wp.kernel(module="unique", enable_backward=False)
    def solve(
        x: wp.array(dtype=wp.vec3),
        v: wp.array(dtype=wp.vec3),
        frozen: wp.array(dtype=wp.int32),
        attached: wp.array(dtype=wp.int32),
        attach_offset: wp.array(dtype=wp.vec3),
        tip: wp.array2d(dtype=wp.vec3),
        k: int,
        a: float,
        dt: float,
        gravity: float,
        damping: float,
        max_speed: float,
        ci: wp.array(dtype=wp.int32),
        cj: wp.array(dtype=wp.int32),
        crest: wp.array(dtype=float),
        ckind: wp.array(dtype=wp.int32),
        color_first: wp.array(dtype=wp.int32),
        color_count: wp.array(dtype=wp.int32),
        scale: wp.array(dtype=float),
        inv_mass: wp.array(dtype=float),
        stretch_alpha: wp.array(dtype=float),
        bend_alpha: wp.array(dtype=float),
        inv_dt2: float,
        anchor: wp.array(dtype=wp.int32),
        geodesic: wp.array2d(dtype=wp.float16),
        x_build: wp.array(dtype=wp.vec3),
        skin: float,
        parity: int,
        check: int,
        stale: wp.array2d(dtype=wp.int32),
        n: int,
        p: wp.array(dtype=wp.vec3),
    ):
        e, lane = wp.tid()
        bd = wp.block_dim()
        base = e * n
        if check != 0 and lane == 0:
            stale[1 - parity, e] = 0  # see _skin_check
        if frozen[e] != 0:  # the same for the whole block, so no thread misses a barrier below
            for li in range(lane, n, bd):
                p[base + li] = x[base + li]
            return
        q = wp.tile_zeros(shape=cap, dtype=wp.vec3, storage="shared")
        _predict_into(q, x, 0, v, attached, attach_offset, _lerp_tip(tip, e, k, a), base, n, lane, dt, gravity,
                      damping, max_speed)
        s_e = scale[e]
        _sweep(q, base, lane, ci, cj, crest, ckind, color_first, color_count, attached, s_e, inv_mass[e],
               stretch_alpha[e], bend_alpha[e], inv_dt2)
        la = anchor[e]
        lo = wp.vec3(NO_SPREAD)
        hi = wp.vec3(-NO_SPREAD)
        for li in range(lane, n, bd):
            i = base + li
            pi = q[li]
            if la < n and attached[i] == 0:
                pi = _tethered(pi, q[la], float(geodesic[la, li]) * s_e)
            p[i] = pi
            if check != 0:
                d = pi - x_build[i]
                lo = wp.min(lo, d)
                hi = wp.max(hi, d)
        if check != 0:  # the same for the whole block
            outgrew = _block_outgrew(lo, hi, skin * s_e)
            if lane == 0 and outgrew:
                stale[parity, e] = 1

    return solve


@wp.func
def _contact(
    i: int,
    e: int,
    x: Any,
    p: Any,
    off: int,
    scale: wp.array(dtype=float),
    table_mu: wp.array(dtype=float),
    self_mu: wp.array(dtype=float),
    fingers_on: wp.array(dtype=wp.int32),
    tip: wp.array2d(dtype=wp.vec3),
    gap: wp.array2d(dtype=float),
    finger_half: wp.vec3,
    nbr: wp.array2d(dtype=wp.int32),
    nbr_count: wp.array(dtype=wp.int32),
    self_collision: int,
    k: int,
    a: float,
    thickness: float,
    max_push: float,
):
    """Free particle i's position after its contacts: cloth-cloth (neighbour list), gripper fingers (one-way),
    table with friction; and its number of cloth-cloth contacts (0 on substeps that do not resolve them).
    Particle j's positions are ``x[j - off]`` (start of the substep) and ``p[j - off]`` (predicted)."""
    pi = p[i - off]
    xi = x[i - off]
    s_e = scale[e]
    touching = int(0)
    h = thickness * s_e
    if self_collision != 0:
        push = wp.vec3(0.0)
        ncontact = float(0.0)
        disp_i = pi - xi
        # the list holds every partner that may touch i (static filter applied) within h + skin
        for slot in range(nbr_count[i]):
            j = nbr[i, slot]
            pj = p[j - off]
            d = pi - pj
            dist = wp.length(d)
            if dist < h and dist > 1.0e-9:
                nrm = d / dist
                pen = h - dist
                push = push + nrm * (0.5 * pen)
                # friction: damp the relative tangential motion over this substep
                rel = disp_i - (pj - x[j - off])
                tang = rel - nrm * wp.dot(rel, nrm)
                tl = wp.length(tang)
                if tl > 1.0e-12:
                    push = push - tang * (0.5 * wp.min(1.0, self_mu[e] * pen / tl))
                ncontact += 1.0
        touching = int(ncontact)
        if ncontact > 0.0:
            # Average over contacts and cap the separation per substep: resolving a deep overlap at once would
            # turn into a velocity of pen / dt and launch the cloth.
            push = push / ncontact
            pl = wp.length(push)
            if pl > max_push:
                push = push * (max_push / pl)
            pi = pi + push

    if fingers_on[e] != 0:
        t = _lerp_tip(tip, e, k, a)
        g = _lerp_gap(gap, e, k, a)
        r = 0.5 * h
        for side in range(2):
            sign = float(2 * side - 1)
            fc = t + wp.vec3(sign * (0.5 * g + finger_half[0]), 0.0, finger_half[2])
            q = pi - fc
            ex = finger_half[0] + r - wp.abs(q[0])
            ey = finger_half[1] + r - wp.abs(q[1])
            ez = finger_half[2] + r - wp.abs(q[2])
            if ex > 0.0 and ey > 0.0 and ez > 0.0:
                # out through the nearest face, at most max_push per substep (see self-collision)
                if ex <= ey and ex <= ez:
                    pi = pi + wp.vec3(wp.sign(q[0]) * wp.min(ex, max_push), 0.0, 0.0)
                elif ey <= ez:
                    pi = pi + wp.vec3(0.0, wp.sign(q[1]) * wp.min(ey, max_push), 0.0)
                else:
                    pi = pi + wp.vec3(0.0, 0.0, wp.sign(q[2]) * wp.min(ez, max_push))

    floor = 0.5 * h
    if pi[2] < floor:
        pen = floor - pi[2]
        pi = wp.vec3(pi[0], pi[1], floor)
        dx = pi[0] - xi[0]
        dy = pi[1] - xi[1]
        tl = wp.sqrt(dx * dx + dy * dy)
        mu = table_mu[e]
        if tl < mu * pen:
            pi = wp.vec3(xi[0], xi[1], floor)
        elif tl > 1.0e-12:
            f = 1.0 - mu * pen / tl
            pi = wp.vec3(xi[0] + dx * f, xi[1] + dy * f, floor)
    return pi, touching


@wp.kernel
def _collide(
    x: wp.array(dtype=wp.vec3),
    p: wp.array(dtype=wp.vec3),
    attached: wp.array(dtype=wp.int32),
    frozen: wp.array(dtype=wp.int32),
    scale: wp.array(dtype=float),
    table_mu: wp.array(dtype=float),
    self_mu: wp.array(dtype=float),
    fingers_on: wp.array(dtype=wp.int32),
    tip: wp.array2d(dtype=wp.vec3),
    gap: wp.array2d(dtype=float),
    finger_half: wp.vec3,
    nbr: wp.array2d(dtype=wp.int32),
    nbr_count: wp.array(dtype=wp.int32),
    self_collision: int,
    n: int,
    k: int,
    a: float,
    thickness: float,
    max_push: float,
    p_out: wp.array(dtype=wp.vec3),
    contacts: wp.array(dtype=wp.int32),
):
    """Jacobi pass over contacts (see _contact); ``contacts[i]`` gets particle i's cloth-cloth contacts."""
    i = wp.tid()
    e = i // n
    if frozen[e] != 0 or attached[i] != 0:
        p_out[i] = p[i]
        contacts[i] = 0
        return
    pi, touching = _contact(i, e, x, p, 0, scale, table_mu, self_mu, fingers_on, tip, gap, finger_half, nbr, nbr_count,
                            self_collision, k, a, thickness, max_push)
    p_out[i] = pi
    contacts[i] = touching


def _contact_kernel(cap: int):
    """Collide and update of one substep fused, a thread block per env: every particle's contact-resolved
    position goes to shared memory, and only after a block barrier (all reads of the old positions done) are the
    positions and velocities written. Same arithmetic as _collide then _update (no contact counts are kept)."""

    @wp.kernel(module="unique", enable_backward=False)
    def contact(
        x: wp.array(dtype=wp.vec3),
        p: wp.array(dtype=wp.vec3),
        attached: wp.array(dtype=wp.int32),
        frozen: wp.array(dtype=wp.int32),
        scale: wp.array(dtype=float),
        table_mu: wp.array(dtype=float),
        self_mu: wp.array(dtype=float),
        fingers_on: wp.array(dtype=wp.int32),
        tip: wp.array2d(dtype=wp.vec3),
        gap: wp.array2d(dtype=float),
        finger_half: wp.vec3,
        nbr: wp.array2d(dtype=wp.int32),
        nbr_count: wp.array(dtype=wp.int32),
        self_collision: int,
        k: int,
        a: float,
        thickness: float,
        max_push: float,
        inv_dt: float,
        n: int,
        v: wp.array(dtype=wp.vec3),
    ):
        e, lane = wp.tid()
        bd = wp.block_dim()
        base = e * n
        if frozen[e] != 0:  # the same for the whole block
            for li in range(lane, n, bd):
                v[base + li] = wp.vec3(0.0)
            return
        q = wp.tile_zeros(shape=cap, dtype=wp.vec3, storage="shared")
        for r in range(_rounds(n, bd)):
            li, on = _slot(r, lane, n)
            i = base + li
            pi = p[i]
            if attached[i] == 0:
                pi, touching = _contact(i, e, x, p, 0, scale, table_mu, self_mu, fingers_on, tip, gap, finger_half, nbr,
                                        nbr_count, self_collision, k, a, thickness, max_push)
            wp.tile_scatter_masked(q, li, pi, on)  # the last round's barrier: all reads are done
        for li in range(lane, n, bd):
            i = base + li
            v[i] = (q[li] - x[i]) * inv_dt
            x[i] = q[li]

    return contact


def _resident_blocks(cap: int) -> int:
    """Thread blocks of the resident kernel one multiprocessor should hold: 2 where two tiles fit its 227 kB of
    shared memory (up to 4,096 particles), else 1. Unbounded, the compiler gives the kernel 175 registers per thread
    (sm_90), so only one 256-thread block would run per multiprocessor and it would idle at each of the ~230 block
    barriers of a substep; for two it caps them at 128 (120 bytes spilled)."""
    return 2 if 2 * (24 * cap + BLOCK_EXTRA_SHARED) <= 227 * 1024 else 1


def _resident_kernel(cap: int, chunk: int, threads: int):
    """A whole control step in one launch, a thread block per env: the env's positions at the start of the substep
    and predicted (two tiles of ``cap`` >= n) stay in shared memory through all its substeps -- predict, constraint
    sweep, tether, skin check, list rebuild (_sort_func, _build_row), contacts, update -- and only the velocities
    (each thread its own particles), the new contact positions between the Jacobi pass's barrier and the update,
    and the neighbour lists go through global memory. The same arithmetic in the same order as the fused and split
    substeps, so results are identical. ``force``: rebuild the lists at the first substep (the positions changed
    since they were built).

    On a GPU the block has ``threads`` threads, and the kernel is compiled for two blocks per multiprocessor where
    their shared memory fits (see _resident_blocks)."""
    sort_env = _sort_func(chunk)

    @wp.kernel(module="unique", enable_backward=False, launch_bounds=(threads, _resident_blocks(cap)))
    def step(
        x: wp.array(dtype=wp.vec3),
        v: wp.array(dtype=wp.vec3),
        frozen: wp.array(dtype=wp.int32),
        attached: wp.array(dtype=wp.int32),
        attach_offset: wp.array(dtype=wp.vec3),
        tip: wp.array2d(dtype=wp.vec3),
        gap: wp.array2d(dtype=float),
        k: int,
        moving: int,
        substeps: int,
        dt: float,
        gravity: float,
        damping: float,
        max_speed: float,
        ci: wp.array(dtype=wp.int32),
        cj: wp.array(dtype=wp.int32),
        crest: wp.array(dtype=float),
        ckind: wp.array(dtype=wp.int32),
        color_first: wp.array(dtype=wp.int32),
        color_count: wp.array(dtype=wp.int32),
        scale: wp.array(dtype=float),
        inv_mass: wp.array(dtype=float),
        stretch_alpha: wp.array(dtype=float),
        bend_alpha: wp.array(dtype=float),
        inv_dt2: float,
        anchor: wp.array(dtype=wp.int32),
        geodesic: wp.array2d(dtype=wp.float16),
        table_mu: wp.array(dtype=float),
        self_mu: wp.array(dtype=float),
        fingers_on: wp.array(dtype=wp.int32),
        finger_half: wp.vec3,
        self_collision: int,
        every: int,
        force: int,
        rest_pos: wp.array(dtype=wp.vec3),
        skin: float,
        inv_cell: float,
        table: int,
        thickness: float,
        reach: float,
        layer_dz: float,
        max_push: float,
        inv_dt: float,
        n: int,
        cell: wp.array(dtype=wp.vec3i),
        key: wp.array(dtype=wp.int32),
        slot: wp.array(dtype=wp.int32),
        count: wp.array(dtype=wp.int32),
        start: wp.array(dtype=wp.int32),
        items: wp.array(dtype=wp.int32),
        x_build: wp.array(dtype=wp.vec3),
        nbr: wp.array2d(dtype=wp.int32),
        nbr_count: wp.array(dtype=wp.int32),
        rebuilds: wp.array(dtype=wp.int32),
        overflow: wp.array(dtype=wp.int32),
        peak: wp.array(dtype=wp.int32),
        p_out: wp.array(dtype=wp.vec3),
    ):
        e, lane = wp.tid()
        bd = wp.block_dim()
        base = e * n
        if frozen[e] != 0:  # the same for the whole block, so no thread misses a barrier below
            for li in range(lane, n, bd):
                v[base + li] = wp.vec3(0.0)
            return
        xs = wp.tile_zeros(shape=cap, dtype=wp.vec3, storage="shared")
        ps = wp.tile_zeros(shape=cap, dtype=wp.vec3, storage="shared")
        sync = wp.tile_zeros(shape=1, dtype=wp.int32, storage="shared")  # only for barriers
        rounds = _rounds(n, bd)
        for r in range(rounds):
            li, on = _slot(r, lane, n)
            wp.tile_scatter_masked(xs, li, x[base + li], on)
        s_e = scale[e]
        w = inv_mass[e]
        sa = stretch_alpha[e]
        ba = bend_alpha[e]
        la = anchor[e]
        for s in range(substeps):
            a = float(1.0)
            if moving != 0:
                a = float(s + 1) / float(substeps)
            grid_now = int(0)
            if self_collision != 0 and s % every == 0:
                grid_now = 1
            _predict_into(ps, xs, base, v, attached, attach_offset, _lerp_tip(tip, e, k, a), base, n, lane, dt,
                          gravity, damping, max_speed)
            _sweep(ps, base, lane, ci, cj, crest, ckind, color_first, color_count, attached, s_e, w, sa, ba, inv_dt2)
            pa = wp.vec3(0.0)
            if la < n:
                pa = ps[la]  # the grasped anchor: attached, so the tether below never writes it
            lo = wp.vec3(NO_SPREAD)
            hi = wp.vec3(-NO_SPREAD)
            for r in range(rounds):
                li, on = _slot(r, lane, n)
                i = base + li
                pi = ps[li]
                pulled = la < n and attached[i] == 0
                if pulled:
                    pi = _tethered(pi, pa, float(geodesic[la, li]) * s_e)
                if grid_now != 0:  # (x_build is a stub without lists)
                    d = pi - x_build[i]
                    lo = wp.min(lo, d)
                    hi = wp.max(hi, d)
                wp.tile_scatter_masked(ps, li, pi, pulled and on)
            stale = int(0)
            if grid_now != 0:  # the same for the whole block, as are the branches on ``stale`` below
                if _block_outgrew(lo, hi, skin * s_e) or (s == 0 and force != 0):
                    stale = 1
            if stale != 0:
                sort_env(e, lane, ps, base, scale, inv_cell, n, table, sync, cell, key, slot, count, start, items)
                wp.tile_scatter_masked(sync, 0, 0, False)  # barrier: the sorted buckets are visible to every thread
                for li in range(lane, n, bd):
                    _build_row(base + li, e, li, ps, base, rest_pos, scale, cell, items, start, count, table,
                               thickness, reach, layer_dz, x_build, nbr, nbr_count, rebuilds, overflow, peak)
            for li in range(lane, n, bd):
                i = base + li
                pi = ps[li]
                if attached[i] == 0:
                    pi, touching = _contact(i, e, xs, ps, base, scale, table_mu, self_mu, fingers_on, tip, gap,
                                            finger_half, nbr, nbr_count, grid_now, k, a, thickness, max_push)
                p_out[i] = pi
            wp.tile_scatter_masked(sync, 0, 0, False)  # barrier: all reads of the substep's positions are done
            for r in range(rounds):
                li, on = _slot(r, lane, n)
                i = base + li
                pi = p_out[i]
                if on:
                    v[i] = (pi - xs[li]) * inv_dt
                wp.tile_scatter_masked(xs, li, pi, on)
        for li in range(lane, n, bd):
            x[base + li] = xs[li]

    return step


@wp.kernel
def _update(
    x: wp.array(dtype=wp.vec3),
    p: wp.array(dtype=wp.vec3),
    frozen: wp.array(dtype=wp.int32),
    n: int,
    inv_dt: float,
    v: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    if frozen[i // n] != 0:
        v[i] = wp.vec3(0.0)
        return
    v[i] = (p[i] - x[i]) * inv_dt
    x[i] = p[i]


@wp.func
def _running(active: wp.array2d(dtype=wp.int32), e: int, k: int):
    running = int(0)
    if k < active.shape[1]:
        running = active[e, k]
    return running


@wp.kernel
def _motion(
    x: wp.array(dtype=wp.vec3),
    active: wp.array2d(dtype=wp.int32),
    k: int,
    window: int,
    frozen: wp.array(dtype=wp.int32),
    since: wp.array(dtype=wp.int32),
    n: int,
    inv_dt: float,
    x_start: wp.array(dtype=wp.vec3),
    max_speed_env: wp.array(dtype=float),
):
    """After control step k: per-env max particle speed over a settle window that ends here, from the net
    displacement (SoftGym's settle test over a longer time: contact jitter cancels instead of keeping the cloth
    "moving"), then where each particle is if step k + 1 starts a window."""
    i = wp.tid()
    e = i // n
    if frozen[e] != 0:
        return
    running = _running(active, e, k)
    nxt = since[e] + 1 - running  # settle steps at the start of step k + 1 (_settle counts this one after us)
    if running == 0 and nxt % window == 0:
        wp.atomic_max(max_speed_env, e, wp.length(x[i] - x_start[i]) * inv_dt)
    if _running(active, e, k + 1) != 0 or nxt % window == 0:
        x_start[i] = x[i]


@wp.kernel
def _grasp(
    x: wp.array(dtype=wp.vec3),
    hold: wp.array2d(dtype=wp.int32),
    tip: wp.array2d(dtype=wp.vec3),
    gap: wp.array2d(dtype=float),
    attach_index: wp.array(dtype=wp.int32),
    frozen: wp.array(dtype=wp.int32),
    grasp_half: wp.vec3,
    n: int,
    k: int,
    attached: wp.array(dtype=wp.int32),
    attach_offset: wp.array(dtype=wp.vec3),
    grasped: wp.array(dtype=wp.int32),
    anchor: wp.array(dtype=wp.int32),
):
    """Attach on the jaw's closing edge, release on its opening edge (control step k)."""
    i = wp.tid()
    e = i // n
    if frozen[e] != 0:
        return
    prev = hold[e, wp.max(k - 1, 0)]
    if k == 0:
        prev = 0
    now = hold[e, k]
    if now != 0 and prev == 0:
        t = tip[e, k]
        idx = attach_index[e]
        take = int(0)
        if idx >= 0:
            if i - e * n == idx:
                take = 1
        else:
            q = x[i] - t
            if wp.abs(q[0]) <= grasp_half[0] and wp.abs(q[1]) <= grasp_half[1] and q[2] >= -grasp_half[2]:
                if q[2] <= grasp_half[2]:
                    take = 1
        if take != 0:
            attached[i] = 1
            attach_offset[i] = x[i] - t
            wp.atomic_add(grasped, e, 1)
            wp.atomic_min(anchor, e, i - e * n)
    if now == 0 and prev != 0:
        attached[i] = 0
        anchor[e] = n


@wp.kernel
def _settle(
    active: wp.array2d(dtype=wp.int32),
    k: int,
    window: int,
    settle_speed: float,
    settle_steps: int,
    max_settle: int,
    max_speed_env: wp.array(dtype=float),
    calm: wp.array(dtype=wp.int32),
    since: wp.array(dtype=wp.int32),
    frozen: wp.array(dtype=wp.int32),
    steps: wp.array(dtype=wp.int32),
):
    e = wp.tid()
    if frozen[e] != 0:
        return
    steps[e] = k + 1
    if _running(active, e, k) != 0:
        calm[e] = 0
        return
    since[e] = since[e] + 1
    if since[e] % window == 0:  # a settle window ended
        if max_speed_env[e] < settle_speed:
            calm[e] = calm[e] + window
        else:
            calm[e] = 0
        max_speed_env[e] = 0.0
    if calm[e] >= settle_steps or since[e] >= max_settle:
        frozen[e] = 1


def _solver_mode(solver: str, cap: int, cpu: bool) -> str:
    """The solver a ``ClothConfig.solver`` means for a tile of ``cap`` particles. "auto": on the CPU the resident
    step (the fewest launches: measured 10-40 % faster than fused there); on a GPU the fused substeps where the
    tile fits a block (on an H100, 64x64 towel at 1,024 envs: fused 133, split 127, resident 90 transitions/s), else
    the split launches (docs/benchmarks.md). An explicit block solver whose tile cannot fit a GPU block is an error
    (the launch would fail with an unhelpful message)."""
    limit = {"resident": RESIDENT_MAX_CAPACITY, "fused": FUSED_MAX_CAPACITY}
    if solver == "auto":
        return "resident" if cpu else "fused" if cap <= FUSED_MAX_CAPACITY else "split"
    if solver in limit and not cpu and cap > limit[solver]:
        raise ValueError(f"cloth.solver: {solver!r} holds at most {limit[solver]} particles per env in a GPU block's "
                         f"shared memory, this mesh needs a tile of {cap}; 'split' has no limit")
    return solver


class ClothSolver:
    """Cloth of ``num_envs`` envs sharing ``springs``; ``simulate`` runs one primitive along a gripper trajectory."""

    def __init__(
        self,
        rest_positions: np.ndarray,
        springs: SpringTable,
        num_envs: int,
        cfg: ClothConfig,
        control_dt: float,
        finger_half: np.ndarray,
        grasp_half: np.ndarray,
        geodesic: np.ndarray,
        device=None,
    ):
        self.cfg = cfg
        self.num_envs = num_envs
        self.n = len(rest_positions)
        self.control_dt = float(control_dt)
        self.device = wp.get_device(device)
        self.finger_half = wp.vec3(*map(float, finger_half))
        self.grasp_half = wp.vec3(*map(float, grasp_half))
        self.thickness = cfg.thickness if cfg.thickness > 0 else particle_spacing(springs)
        dev = self.device
        self.rest_pos = wp.array(rest_positions.astype(np.float32), dtype=wp.vec3, device=dev)
        # Two-layer garments rest with their layers apart in z; pairs farther apart than this in z are on
        # different layers (towels: 0, every pair is on the one layer).
        z = rest_positions[:, 2]
        self.layer_dz = float(0.75 * (z.max() - z.min())) if z.max() - z.min() > 1e-9 else 1.0e9
        cons, self.colors = color_constraints(springs)
        self.color_first = wp.array([f for f, _ in self.colors], dtype=wp.int32, device=dev)
        self.color_count = wp.array([c for _, c in self.colors], dtype=wp.int32, device=dev)
        # The block kernels keep an env's positions in one block's shared memory.
        cap = _tile_capacity(self.n)
        self.mode = _solver_mode(cfg.solver, cap, dev.is_cpu)
        self.block_threads = 1 if dev.is_cpu else cfg.solver_threads  # per env in the block kernels
        self._solve = _solve_kernel(cap) if self.mode == "fused" else None
        self._contact = _contact_kernel(cap) if self.mode == "fused" else None
        self.ci = wp.array(cons[:, 0].astype(np.int32), dtype=wp.int32, device=dev)
        self.cj = wp.array(cons[:, 1].astype(np.int32), dtype=wp.int32, device=dev)
        self.ckind = wp.array(cons[:, 2].astype(np.int32), dtype=wp.int32, device=dev)
        self.crest = wp.array(springs_rest(springs, cons), dtype=float, device=dev)
        m = num_envs * self.n
        self.p = wp.zeros(m, dtype=wp.vec3, device=dev)
        self.p2 = wp.zeros(m, dtype=wp.vec3, device=dev)
        self.x_start = wp.zeros(m, dtype=wp.vec3, device=dev)
        self.attached = wp.zeros(m, dtype=wp.int32, device=dev)
        self.attach_offset = wp.zeros(m, dtype=wp.vec3, device=dev)
        self.max_speed_env = wp.zeros(num_envs, dtype=float, device=dev)
        self.calm = wp.zeros(num_envs, dtype=wp.int32, device=dev)
        self.since = wp.zeros(num_envs, dtype=wp.int32, device=dev)
        self.anchor = wp.zeros(num_envs, dtype=wp.int32, device=dev)
        # Symmetric, so the tether reads the anchor's row: neighbouring threads read neighbouring entries.
        geodesic = np.minimum(geodesic, geodesic.T).astype(np.float16)
        self.geodesic = wp.array(geodesic, dtype=wp.float16, device=dev)
        # Self-collision neighbour (Verlet) lists, built from a per-env hash of cells of size h + skin: a table of
        # a power of two >= 2N buckets per env, filled by a counting sort. Buffers are 1 long when unused.
        self.table = 1 << max(6, int(np.ceil(np.log2(4 * self.n))))
        chunk = min(SCAN_CHUNK, self.table)
        self._grid = _grid_kernel(chunk) if self.mode == "fused" and cfg.self_collision else None
        self._step = _resident_kernel(cap, chunk, self.block_threads) if self.mode == "resident" else None
        sc = cfg.self_collision
        ms, tb = (m, num_envs * self.table) if sc else (1, 1)
        self.skin = cfg.self_collision_skin * self.thickness
        self.grid_cell = wp.zeros(ms, dtype=wp.vec3i, device=dev)
        self.grid_key = wp.zeros(ms, dtype=wp.int32, device=dev)
        self.grid_slot = wp.zeros(ms, dtype=wp.int32, device=dev)
        self.grid_items = wp.zeros(ms, dtype=wp.int32, device=dev)
        self.grid_count = wp.zeros(tb, dtype=wp.int32, device=dev)
        self.grid_start = wp.zeros(tb, dtype=wp.int32, device=dev)
        # rows: a particle's partners contiguous (slot k of all particles contiguous instead, the transposed view,
        # made the fused contact kernel 34 % slower on an H200; docs/benchmarks.md)
        self.nbr = wp.zeros((ms, cfg.self_collision_neighbors if sc else 1), dtype=wp.int32, device=dev)
        self.nbr_count = wp.zeros(ms, dtype=wp.int32, device=dev)
        self.x_build = wp.zeros(ms, dtype=wp.vec3, device=dev)
        self.stale = wp.ones((2, num_envs), dtype=wp.int32, device=dev)
        self.contacts = wp.zeros(m, dtype=wp.int32, device=dev)
        # diagnostics over the solver's life, per env (see skin_stats)
        self.rebuilds = wp.zeros(num_envs, dtype=wp.int32, device=dev)
        self.overflow = wp.zeros(num_envs, dtype=wp.int32, device=dev)
        self.peak = wp.zeros(num_envs, dtype=wp.int32, device=dev)

    def skin_stats(self) -> dict[str, np.ndarray]:
        """Per-env neighbour-list counters since construction: ``rebuilds`` (list builds), ``overflow`` (particle
        rows that hit the capacity and lost candidates; 0 on normal scenes) and ``peak`` (longest row)."""
        return {"rebuilds": self.rebuilds.numpy(), "overflow": self.overflow.numpy(), "peak": self.peak.numpy()}

    def _skin_launches(self, p: wp.array, frozen: wp.array, scale: wp.array, parity: int, rec: dict) -> tuple:
        """``(check, rebuild)``: the recorded staleness check, and the steps (callables) that rebuild
        stale envs' lists from ``p``: the counting sort of their particles into buckets, then the lists."""
        n, m, cfg = self.n, self.num_envs * self.n, self.cfg
        reach = (1.0 + cfg.self_collision_skin) * self.thickness
        threads = self.block_threads
        check = wp.launch(_skin_check, dim=(self.num_envs, threads), block_dim=threads,
                          inputs=[p, self.x_build, frozen, scale, n, self.skin, parity], outputs=[self.stale], **rec)
        if self.mode == "fused":
            sort = [wp.launch(self._grid, dim=(self.num_envs, threads), block_dim=threads,
                              inputs=[p, self.stale, parity, scale, 1.0 / reach, n, self.table],
                              outputs=[self.grid_cell, self.grid_key, self.grid_slot, self.grid_count,
                                       self.grid_start, self.grid_items], **rec).launch]
        else:
            clear = wp.launch(_grid_clear, dim=self.grid_count.shape[0], inputs=[self.stale, parity, self.table],
                              outputs=[self.grid_count], **rec)
            count = wp.launch(_grid_count, dim=m, inputs=[p, self.stale, parity, scale, n, 1.0 / reach, self.table],
                              outputs=[self.grid_cell, self.grid_key, self.grid_slot, self.grid_count], **rec)
            scatter = wp.launch(_grid_scatter, dim=m, inputs=[self.stale, parity, n, self.grid_key, self.grid_slot,
                                                              self.grid_start], outputs=[self.grid_items], **rec)
            sort = [clear.launch, count.launch,
                    lambda: wp.utils.array_scan(self.grid_count, self.grid_start, inclusive=False), scatter.launch]
        build = wp.launch(_skin_build, dim=m, inputs=[p, self.rest_pos, self.stale, parity, scale, self.grid_cell,
                                                      self.grid_items, self.grid_start, self.grid_count, n,
                                                      self.table, self.thickness, reach, self.layer_dz],
                          outputs=[self.x_build, self.nbr, self.nbr_count, self.rebuilds, self.overflow, self.peak],
                          **rec)
        return check, [*sort, build.launch]

    def _run_skin(self, cmds: tuple, parity: int, checked: bool = False) -> None:
        """Rebuild stale envs' lists; ``checked``: the staleness flags were already set (by the fused solve)."""
        check, rebuild = cmds
        if not checked:
            check.launch()
        # On the CPU kernels run synchronously, so reading the flags costs nothing and skips the rebuild launches
        # (each costs a few us even when every thread exits at once). GPUs never wait: stale envs rebuild on the
        # device and the others' threads return early.
        if self.device.is_cpu and not self.stale.numpy()[parity].any():
            return
        for run in rebuild:
            run()

    def _resident_step(self, x, v, pr, tip, gap, fingers_on, frozen, rec):
        """``advance(k, moving)``: the cloth through control step k -- the jaw moves from trajectory sample k - 1 to
        k, or (``moving`` False) holds at k -- in one launch of the resident kernel."""
        cfg, n, threads = self.cfg, self.n, self.block_threads
        sub_dt = self.control_dt / cfg.substeps
        reach = (1.0 + cfg.self_collision_skin) * self.thickness
        step = wp.launch(self._step, dim=(self.num_envs, threads), block_dim=threads, inputs=[
            x, v, frozen, self.attached, self.attach_offset, tip, gap, 0, 0, cfg.substeps, sub_dt, cfg.gravity,
            cfg.damping, cfg.max_speed, self.ci, self.cj, self.crest, self.ckind, self.color_first, self.color_count,
            pr["scale"], pr["inv_mass"], pr["stretch_alpha"], pr["bend_alpha"], 1.0 / (sub_dt * sub_dt), self.anchor,
            self.geodesic, pr["table_mu"], pr["self_mu"], fingers_on, self.finger_half, int(cfg.self_collision),
            cfg.self_collision_every, 0, self.rest_pos, self.skin, 1.0 / reach, self.table, self.thickness,
            reach, self.layer_dz, cfg.separation_speed * sub_dt, 1.0 / sub_dt, n, self.grid_cell, self.grid_key,
            self.grid_slot, self.grid_count, self.grid_start, self.grid_items, self.x_build, self.nbr, self.nbr_count,
            self.rebuilds, self.overflow, self.peak], outputs=[self.p2], **rec)

        first = True

        def advance(k: int, moving: bool) -> None:
            nonlocal first
            step.set_param_by_name("k", k)
            step.set_param_by_name("moving", int(moving))
            step.set_param_by_name("force", int(first))  # positions changed since the last call: rebuild the lists
            step.launch()
            first = False

        return advance

    def _substeps(self, x, v, pr, tip, gap, fingers_on, frozen, rec):
        """``advance(k, moving)`` as :meth:`_resident_step`, in a few launches per substep (fused or split)."""
        cfg, n, dev, num_envs = self.cfg, self.n, self.device, self.num_envs
        m = num_envs * n
        sub_dt = self.control_dt / cfg.substeps
        inv_dt2 = 1.0 / (sub_dt * sub_dt)
        h = self.thickness
        fused = self.mode == "fused"
        threads = self.block_threads
        if fused:
            solve = wp.launch(self._solve, dim=(num_envs, threads), block_dim=threads, inputs=[
                x, v, frozen, self.attached, self.attach_offset, tip, 0, 0.0, sub_dt, cfg.gravity, cfg.damping,
                cfg.max_speed, self.ci, self.cj, self.crest, self.ckind, self.color_first, self.color_count,
                pr["scale"], pr["inv_mass"], pr["stretch_alpha"], pr["bend_alpha"], inv_dt2, self.anchor,
                self.geodesic, self.x_build, self.skin, 0, 0, self.stale, n], outputs=[self.p], **rec)
            solve_passes = [solve]  # the skin check runs inside it
        else:
            predict = wp.launch(_predict, dim=m, inputs=[x, v, frozen, self.attached, self.attach_offset, tip, n, 0,
                                                         0.0, sub_dt, cfg.gravity, cfg.damping, cfg.max_speed],
                                outputs=[self.p], **rec)
            cons_args = [self.p, self.ci, self.cj, self.crest, self.ckind, self.attached, frozen, pr["scale"],
                         pr["inv_mass"], pr["stretch_alpha"], pr["bend_alpha"], n, inv_dt2]
            if dev.is_cpu:
                constraints = [wp.launch(_constraints, dim=num_envs, inputs=cons_args + [1, 0, 0], **rec)]
            else:
                constraints = [wp.launch(_constraints, dim=num_envs * count, inputs=cons_args + [0, first, count],
                                         **rec) for first, count in self.colors]
            tether = wp.launch(_tether, dim=m, inputs=[self.p, self.anchor, self.attached, frozen, self.geodesic,
                                                       pr["scale"], n], **rec)
            solve_passes = [predict, *constraints, tether]
        use_grid = cfg.self_collision
        if use_grid:
            self.stale.fill_(1)  # positions changed since the last call: every env rebuilds its list first
            skin = [self._skin_launches(self.p, frozen, pr["scale"], parity, rec) for parity in (0, 1)]
        contact_args = [pr["scale"], pr["table_mu"], pr["self_mu"], fingers_on, tip, gap, self.finger_half, self.nbr,
                        self.nbr_count, int(use_grid)]
        push = cfg.separation_speed * sub_dt
        if fused:
            collide = wp.launch(self._contact, dim=(num_envs, threads), block_dim=threads, outputs=[v], inputs=[
                x, self.p, self.attached, frozen, *contact_args, 0, 0.0, h, push, 1.0 / sub_dt, n], **rec)
            contact_passes = [collide]
        else:
            collide = wp.launch(_collide, dim=m, inputs=[x, self.p, self.attached, frozen, *contact_args, n, 0, 0.0, h,
                                                         push], outputs=[self.p2, self.contacts], **rec)
            update = wp.launch(_update, dim=m, inputs=[x, self.p2, frozen, n, 1.0 / sub_dt], outputs=[v], **rec)
            contact_passes = [collide, update]
        checks = 0  # skin checks so far: selects the parity of the staleness flags

        def advance(k: int, moving: bool) -> None:
            nonlocal checks
            for s in range(cfg.substeps):
                a = float(s + 1) / cfg.substeps if moving else 1.0
                grid_now = use_grid and s % cfg.self_collision_every == 0
                for cmd in (solve_passes[0], collide):
                    cmd.set_param_by_name("k", k)
                    cmd.set_param_by_name("a", a)
                if fused:
                    solve.set_param_by_name("parity", checks % 2)
                    solve.set_param_by_name("check", int(grid_now))
                for cmd in solve_passes:
                    cmd.launch()
                if grid_now:
                    self._run_skin(skin[checks % 2], checks % 2, checked=fused)
                    checks += 1
                collide.set_param_by_name("self_collision", int(grid_now))
                for cmd in contact_passes:
                    cmd.launch()

        return advance

    def simulate(
        self,
        x: wp.array,
        v: wp.array,
        params: dict[str, wp.array],
        tip: wp.array,
        gap: wp.array,
        hold: wp.array,
        active: wp.array,
        attach_index: wp.array,
        fingers_on: wp.array,
        frozen: wp.array,
        steps: wp.array,
        grasped: wp.array,
        on_step=None,
    ) -> None:
        """Advance ``x``/``v`` in place through one primitive; ``frozen``/``steps``/``grasped`` are (E,) outputs.

        ``frozen`` must come in zeroed (or 1 for envs to leave untouched). ``params`` holds per-env arrays
        ``scale``, ``inv_mass``, ``stretch_alpha``, ``bend_alpha``, ``table_mu``, ``self_mu``. The trajectory
        arrays are (E, T): finger tip, jaw gap, holding and active flags (see simcloth.gripper).
        ``on_step(k)``, if given, is called after every control step k (used to record video frames).
        """
        cfg, n, m = self.cfg, self.n, self.num_envs * self.n
        for arr in (self.attached, self.calm, self.since, self.max_speed_env, grasped):
            arr.zero_()
        self.anchor.fill_(n)
        traj_len = tip.shape[1]
        # Launches are recorded once per call and relaunched with new scalars: Python launch overhead dominates
        # small CPU batches otherwise.
        rec = dict(device=self.device, record_cmd=True)
        grasp = wp.launch(_grasp, dim=m, inputs=[x, hold, tip, gap, attach_index, frozen, self.grasp_half, n, 0],
                          outputs=[self.attached, self.attach_offset, grasped, self.anchor], **rec)
        advance = (self._resident_step if self.mode == "resident" else self._substeps)(
            x, v, params, tip, gap, fingers_on, frozen, rec)
        w = cfg.settle_window
        motion = wp.launch(_motion, dim=m, inputs=[x, active, 0, w, frozen, self.since, n, 1.0 / (w * self.control_dt)],
                           outputs=[self.x_start, self.max_speed_env], **rec)
        settle = wp.launch(_settle, dim=self.num_envs, inputs=[active, 0, w, cfg.settle_speed, cfg.settle_steps,
                                                          cfg.max_settle_steps, self.max_speed_env],
                           outputs=[self.calm, self.since, frozen, steps], **rec)
        wp.copy(self.x_start, x)  # step 0 starts a settle window (or the primitive)
        for k in range(traj_len + cfg.max_settle_steps):
            kk = min(k, traj_len - 1)
            if k < traj_len:
                grasp.set_param_by_name("k", kk)
                grasp.launch()
            advance(kk, k < traj_len)
            motion.set_param_by_name("k", k)
            motion.launch()
            settle.set_param_by_name("k", k)
            settle.launch()
            if on_step is not None:
                on_step(k)
            if int(frozen.numpy().min()) == 1:
                break
