"""Spring topology of a cloth mesh: stretch/shear and bend constraints, coloured for parallel Gauss-Seidel.

``build_springs`` gives a padded per-particle neighbour table (each constraint in both endpoints' rows);
``color_constraints`` turns it into one list of constraints grouped so that no two of a group share a particle,
which the solver sweeps group by group. ``rest_geodesics`` gives the rest-surface distances used by the
long-range attachments.

- stretch/shear springs: the unique triangle edges (on a towel grid these are the grid lines and one diagonal
  per quad).
- bend springs: the two vertices opposite each interior edge (the "wing" vertices of its two triangles); on a grid
  these are the other diagonal and the second-neighbour pairs across each edge, which resist folding.
"""

from __future__ import annotations

import dataclasses

import numpy as np

STRETCH, BEND = 0, 1


@dataclasses.dataclass(frozen=True)
class SpringTable:
    """Per-particle padded constraint lists (rest lengths at scale 1)."""

    neighbor: np.ndarray  # (N, K) int32, -1 = padding
    rest: np.ndarray  # (N, K) float32 rest length in metres
    kind: np.ndarray  # (N, K) int32, STRETCH or BEND
    num_stretch: int
    num_bend: int

    @property
    def max_degree(self) -> int:
        return self.neighbor.shape[1]


def triangle_edges(triangles: np.ndarray) -> np.ndarray:
    """Unique undirected edges (M, 2), each row sorted."""
    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    e.sort(axis=1)
    return np.unique(e, axis=0).astype(np.int32)


def bend_pairs(triangles: np.ndarray) -> np.ndarray:
    """Pairs of vertices opposite each edge shared by exactly two triangles (M, 2), sorted, unique."""
    tri = np.asarray(triangles, np.int64)
    opp = {}
    pairs = []
    for t in tri:
        for k in range(3):
            a, b, c = t[k], t[(k + 1) % 3], t[(k + 2) % 3]
            key = (min(a, b), max(a, b))
            if key in opp:
                o = opp[key]
                if o != c:
                    pairs.append((min(o, c), max(o, c)))
            else:
                opp[key] = c
    if not pairs:
        return np.zeros((0, 2), np.int32)
    return np.unique(np.asarray(pairs), axis=0).astype(np.int32)


def build_springs(vertices: np.ndarray, triangles: np.ndarray) -> SpringTable:
    """Build the neighbour table from a rest-pose mesh."""
    n = len(vertices)
    stretch = triangle_edges(triangles)
    bend = bend_pairs(triangles)
    # A bend pair that is also an edge (possible on coarse garment meshes) is already constrained.
    edge_set = {tuple(e) for e in stretch.tolist()}
    bend = np.array([p for p in bend.tolist() if tuple(p) not in edge_set], np.int32).reshape(-1, 2)
    rows: list[list[tuple[int, float, int]]] = [[] for _ in range(n)]
    for kind, pairs in ((STRETCH, stretch), (BEND, bend)):
        lengths = np.linalg.norm(vertices[pairs[:, 0]] - vertices[pairs[:, 1]], axis=1)
        for (i, j), rest in zip(pairs.tolist(), lengths.tolist()):
            rows[i].append((j, rest, kind))
            rows[j].append((i, rest, kind))
    k = max(len(r) for r in rows)
    neighbor = np.full((n, k), -1, np.int32)
    rest = np.zeros((n, k), np.float32)
    kinds = np.zeros((n, k), np.int32)
    for i, r in enumerate(rows):
        r.sort()  # fixed gather order -> deterministic sums
        for s, (j, length, kind) in enumerate(r):
            neighbor[i, s], rest[i, s], kinds[i, s] = j, length, kind
    return SpringTable(neighbor, rest, kinds, len(stretch), len(bend))


def constraint_list(springs: SpringTable) -> np.ndarray:
    """Each spring once: (M, 3) int64 rows (i, j, kind) with i < j, from the per-particle table."""
    n, k = springs.neighbor.shape
    i = np.repeat(np.arange(n), k)
    j = springs.neighbor.ravel()
    kind = springs.kind.ravel()
    keep = j > i
    return np.stack([i[keep], j[keep], kind[keep]], axis=1).astype(np.int64)


def springs_rest(springs: SpringTable, cons: np.ndarray) -> np.ndarray:
    """Rest lengths (float32) of the constraints ``cons`` (rows i, j, kind)."""
    lookup = {}
    for i in range(springs.neighbor.shape[0]):
        for s in range(springs.neighbor.shape[1]):
            j = springs.neighbor[i, s]
            if j > i:
                lookup[(i, int(j))] = springs.rest[i, s]
    return np.array([lookup[(int(a), int(b))] for a, b, _ in cons], np.float32)


def color_constraints(springs: SpringTable) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Greedy colouring so no two constraints of a colour share a particle (for parallel Gauss-Seidel).

    Returns the constraints sorted by colour, (M, 3) rows (i, j, kind), and a list of (first, count) per colour.
    Stretch constraints come first so each sweep fixes lengths before bending.
    """
    cons = constraint_list(springs)
    cons = cons[np.lexsort((cons[:, 1], cons[:, 0], cons[:, 2]))]
    n = springs.neighbor.shape[0]
    used: list[set[int]] = [set() for _ in range(n)]
    color = np.zeros(len(cons), np.int64)
    for c, (i, j, kind) in enumerate(cons):
        taken = used[i] | used[j]
        col = 0
        while col in taken:
            col += 1
        color[c] = col + 1000 * kind  # keep kinds in separate colour groups
        used[i].add(col)
        used[j].add(col)
    order = np.argsort(color, kind="stable")
    cons, color = cons[order], color[order]
    groups = []
    for col in np.unique(color):
        idx = np.nonzero(color == col)[0]
        groups.append((int(idx[0]), int(len(idx))))
    return cons, groups


def rest_geodesics(vertices: np.ndarray, triangles: np.ndarray, flat_single_layer: bool) -> np.ndarray:
    """(N, N) float32 distances along the rest surface, used by the long-range attachment constraints.

    A flat single-layer convex sheet (towel) has geodesics equal to Euclidean distances. Otherwise (two-layer
    garments, non-convex outlines) use shortest paths over the stretch and bend springs, which overestimate the
    true geodesic by a few per cent at most -- a tether slightly too long, never one that pulls.
    """
    v = np.asarray(vertices, np.float64)
    if flat_single_layer:
        d = np.linalg.norm(v[:, None, :] - v[None, :, :], axis=-1)
        return d.astype(np.float32)
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    pairs = np.concatenate([triangle_edges(triangles), bend_pairs(triangles)])
    w = np.linalg.norm(v[pairs[:, 0]] - v[pairs[:, 1]], axis=1)
    n = len(v)
    graph = sp.coo_matrix((w, (pairs[:, 0], pairs[:, 1])), shape=(n, n)).tocsr()
    return dijkstra(graph, directed=False).astype(np.float32)


def particle_spacing(springs: SpringTable) -> float:
    """Typical distance between neighbouring particles: the median stretch rest length (grid lines on towels)."""
    return float(np.median(springs.rest[(springs.neighbor >= 0) & (springs.kind == STRETCH)]))
