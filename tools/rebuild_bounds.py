"""How often must the self-collision neighbour lists be rebuilt? Shadow staleness tests beside a CPU run.

A crumpled reset and ACTIONS pick-and-places (oracle and random, alternating) of ENVS towels run with the split
solver; at every self-collision check the predicted positions are read and each shadow test decides, from its own
last build, whether it would rebuild now (counted per env; the physics is the solver's own):

* ``box``: the solver's test (the box of displacements since the build has a diagonal > skin * h); its count must
  equal the solver's, a check of the hook.
* ``need``: rebuild only once a pair that may touch is within h now but missing from the list built at the last
  rebuild (scipy's KD-tree over all particles): the lower bound of every exact test.
* ``local-c``: build-time cells of side c * h; stale once the union box of two neighbouring cells' displacements has
  a diagonal > skin * h, or the whole env's box one > c * h - h. Exact: a pair missing from the list and within h
  now was within h + |d_i - d_j| <= c * h at the build, so in neighbouring cells, and then |d_i - d_j| <= skin * h
  would have kept it farther than (1 + skin) h - skin * h = h.
* ``clear-c``: as ``local-c`` with each cell allowed its particles' clearance (the distance at the build to the
  nearest non-listed particle that may touch, less h, capped at c * h - h) instead of skin * h.

    python tools/rebuild_bounds.py RESOLUTION ENVS ACTIONS [CELL ...]    # e.g. 16 2 2 2 3 4

One JSON line per phase (reset, step0, ...) with the cumulative counts.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

import simcloth  # noqa: E402
from simcloth import policies  # noqa: E402

OFFSETS = [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)]


def main():
    res, envs, actions = (int(a) for a in sys.argv[1:4])
    cells = [float(c) for c in sys.argv[4:]]
    env = simcloth.make_env("towel", num_envs=envs, garment_params={"resolution": res}, init="crumpled",
                            cloth={"solver": "split"})
    solver = env.solver
    n, h0, skin = solver.n, solver.thickness, solver.cfg.self_collision_skin
    rest, layer_dz = solver.rest_pos.numpy(), solver.layer_dz
    tests = ["box", "need"] + [f"{kind}-{c:g}" for c in cells for kind in ("local", "clear")]
    counts = {k: np.zeros(envs, int) for k in tests}
    builds = {k: [None] * envs for k in tests}
    call = {}

    def touching(P, r):  # pairs (i < j) within r that may touch (simcloth.cloth._may_touch)
        pr = cKDTree(P).query_pairs(r, output_type="ndarray")
        dr = rest[pr[:, 0]] - rest[pr[:, 1]]
        keep = (np.hypot(dr[:, 0], dr[:, 1]) > 1.5 * h0) | (np.abs(dr[:, 2]) > layer_dz)
        return pr[keep]

    def clearance(P, cap, reach, h):
        pr = touching(P, cap)
        d = np.linalg.norm(P[pr[:, 0]] - P[pr[:, 1]], axis=1)
        out = np.full(len(P), cap)
        far = d > reach
        np.minimum.at(out, pr[far, 0], d[far])
        np.minimum.at(out, pr[far, 1], d[far])
        return out - h

    def diag(D):
        return float(np.linalg.norm(D.max(0) - D.min(0)))

    def cells_outgrew(D, cell, limit):
        keys, inv = np.unique(cell, axis=0, return_inverse=True)
        inv = inv.ravel()
        lo, hi = np.full((len(keys), 3), np.inf), np.full((len(keys), 3), -np.inf)
        np.minimum.at(lo, inv, D)
        np.maximum.at(hi, inv, D)
        lim = np.full(len(keys), np.inf)
        np.minimum.at(lim, inv, limit)
        keys = [tuple(int(v) for v in k) for k in keys]
        index = {k: i for i, k in enumerate(keys)}
        for a, (x, y, z) in enumerate(keys):
            for dx, dy, dz in OFFSETS:
                b = index.get((x + dx, y + dy, z + dz))
                if b is not None and b >= a and \
                        np.linalg.norm(np.maximum(hi[a], hi[b]) - np.minimum(lo[a], lo[b])) > min(lim[a], lim[b]):
                    return True
        return False

    def build(k, P, h):
        if k in ("box", "need"):
            return P.copy(), {tuple(p) for p in touching(P, (1 + skin) * h)} if k == "need" else None
        c = float(k.split("-")[1]) * h
        limit = clearance(P, c, (1 + skin) * h, h) if k.startswith("clear") else np.full(len(P), skin * h)
        return P.copy(), np.floor(P / c).astype(int), limit, c

    def stale(k, b, P, h):
        if k == "box":
            return diag(P - b[0]) > skin * h
        if k == "need":
            return any(tuple(p) not in b[1] for p in touching(P, h))
        _, cell, limit, c = b
        return diag(P - b[0]) > c - h or cells_outgrew(P - b[0], cell, limit)

    def analyse():
        P_all, frozen = solver.p.numpy().reshape(envs, n, 3), call["frozen"].numpy()
        for e in np.flatnonzero(frozen == 0):
            P, h = P_all[e], h0 * float(call["scale"][e])
            for k in tests:
                b = builds[k][e]
                if call["fresh"] or stale(k, b, P, h):  # every call starts with a build, as the solver's
                    counts[k][e] += 1
                    builds[k][e] = build(k, P, h)
        call["fresh"] = False

    run_skin, simulate = solver._run_skin, solver.simulate

    def hooked_run_skin(*a, **kw):
        analyse()
        return run_skin(*a, **kw)

    def hooked_simulate(x, v, params, tip, gap, hold, active, attach_index, fingers_on, frozen, *a, **kw):
        call.update(scale=params["scale"].numpy(), frozen=frozen, fresh=True)
        return simulate(x, v, params, tip, gap, hold, active, attach_index, fingers_on, frozen, *a, **kw)

    solver._run_skin, solver.simulate = hooked_run_skin, hooked_simulate

    def report(phase):
        print(json.dumps({"phase": phase, "resolution": res, "solver": solver.skin_stats()["rebuilds"].tolist(),
                          **{k: v.tolist() for k, v in counts.items()}}), flush=True)

    state = env.reset(jax.random.key(0))
    report("reset")
    for t in range(actions):
        a = policies.flatten_action(env, state) if t % 2 == 0 else \
            jax.random.uniform(jax.random.key(t), (envs, 4), minval=-0.6, maxval=0.6)
        state = env.step(state, a)
        report(f"step{t}")


if __name__ == "__main__":
    main()
