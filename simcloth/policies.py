"""Scripted policies acting on simcloth states (privileged: they may read particles and the flat pose).

The flattening expert and keypoint folds are batched JAX functions returning (E, 4) actions; the
data-generation policies below act for one env at a time with that episode's own RNG. Actions are normalised
image coordinates (pick u, pick v, place u, place v).
"""

from __future__ import annotations

import functools
import weakref

import jax
import jax.numpy as jnp
import numpy as np

from simcloth import garments, metrics

ACTION_LIMIT = 0.7  # the PlaNet-ClothPick reward penalises |a| > 0.7 (REFERENCE §3): scripted actions stay inside


def keypoint_targets(env, state) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Keypoints now (E, K, 3) and their xy (E, K, 2) on the flat cloth laid at its best-fit pose."""
    fitted = metrics.fit_flat(jnp.asarray(env.mesh.vertices[:, :2]), state.x[..., :2], state.params["scale"])
    return state.x[:, env.keypoint_index], fitted[:, env.keypoint_index]


# The flattening expert's knobs (see flatten_action).
TARGET_MARGIN = 0.05  # targets are kept this far (normalised image units) inside ACTION_LIMIT
TOLERANCE = 0.01  # m (x garment scale): a point this close to its target needs no drag
GRASP_SLACK = 1.0  # x the grasp box's half height: how far below the jaw's tip a point still counts as pinched


def flatten_action(env, state) -> jnp.ndarray:
    """The flattening expert (E, 4): drag a point of the outline that the jaw can pinch onto its flat-pose target.

    Targets are the particles' places on the flat cloth at its best-fit pose (``metrics.fit_flat``), shifted as
    a whole to lie inside the action limit (:func:`_keep_inside`). The pick, in order of preference:

    1. the keypoint (towel corner) farthest from its target among those within reach (the pick inside
       ``ACTION_LIMIT``: a cloth can hang out of the allowed box), more than ``TOLERANCE`` from it, and whose
       grasp would pinch some cloth (:func:`pinches`: a corner under another layer drags that layer, which
       uncovers it; a grasp beside a higher layer would close on nothing);
    2. otherwise the outline particle farthest from its target among those within reach that the jaw would
       pinch themselves (an edge folded under, once the corners are in place);
    3. otherwise the keypoint farthest from its target (the plain keypoint-matching expert).

    After an action that grasped nothing (``state.info["grasped"] == 0``) the best pick would fail again on the
    unchanged cloth, so the 2nd or 3rd best (alternating with ``state.info["step"]``) is taken instead.

    The pick is the particle's own table point (so the jaw comes down right over it, not where the camera ray
    through a raised particle meets the table). Actions stay within ``ACTION_LIMIT``. Batched and jitted per env.
    """
    return _flatten(env, state)


@functools.partial(jax.jit, static_argnums=0)
def _flatten(env, state) -> jnp.ndarray:
    cand = _candidates(env)
    scale = state.params["scale"]
    fitted = metrics.fit_flat(jnp.asarray(env.mesh.vertices[:, :2]), state.x[..., :2], scale)
    target = fitted[:, cand]
    target = target + _keep_inside(env, target)[:, None]
    now = state.x[:, cand]
    err = jnp.linalg.norm(now[..., :2] - target, axis=-1)
    is_kp = jnp.arange(len(cand)) < len(env.keypoint_index)
    on_table = lambda xy: env.camera.point_to_uv(jnp.concatenate([xy, jnp.zeros_like(xy[..., :1])], -1))
    reachable = jnp.all(jnp.abs(on_table(now[..., :2])) <= ACTION_LIMIT, axis=-1)
    far = reachable & (err > TOLERANCE * scale[:, None])
    self_in, any_in = pinches(env, state.x, now, scale)
    failed = (state.info["grasped"] == 0) & (state.info["step"] > 0)
    rule1 = is_kp & far & any_in
    rule2 = far & self_in
    score = jnp.where(rule1, err + 10.0, jnp.where(rule2, err, -1.0))  # + 10 m: rule 1 beats rule 2
    score = jnp.where((rule1 | rule2).any(axis=1, keepdims=True), score, jnp.where(is_kp, err, -1.0))  # rule 3
    # After a grasp of nothing the cloth is as it was and the best pick would fail again: take the 2nd or 3rd
    # best instead, alternating with the step count.
    rank = jnp.where(failed, 1 + state.info["step"] % 2, 0)
    rank = jnp.minimum(rank, jnp.maximum((score >= 0).sum(axis=1) - 1, 0))
    i = jnp.take_along_axis(jnp.argsort(-score, axis=1), rank[:, None], axis=1)[:, :, None]
    pick = jnp.take_along_axis(now[..., :2], i, axis=1)[:, 0]
    place = jnp.take_along_axis(target, i, axis=1)[:, 0]
    return jnp.clip(jnp.concatenate([on_table(pick), on_table(place)], -1), -ACTION_LIMIT, ACTION_LIMIT)


_CANDIDATES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _candidates(env) -> np.ndarray:
    """Particles the expert may pick: the keypoints first (towel corners), then the rest of the mesh outline."""
    if env not in _CANDIDATES:
        rim = np.concatenate(garments.boundary_loops(env.mesh))
        kp = np.asarray(env.keypoint_index)
        _CANDIDATES[env] = np.concatenate([kp, np.setdiff1d(rim, kp)]).astype(np.int32)
    return _CANDIDATES[env]


def pinches(env, x: jnp.ndarray, points: jnp.ndarray, scale: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """What a grasp at the xy of particles ``points`` (E, C, 3) would pinch, predicted from the env's grasp rule
    on the cloth ``x`` (E, N, 3): (E, C) bool the point itself, (E, C) bool any cloth at all.

    The env closes the jaw just below the highest cloth within its reach of the pick point
    (``ClothEnv.surface_height``) and pinches the particles in a box about the tip. A point under another layer
    is not pinched itself; when that layer lies beside the jaw rather than between its fingers, nothing is. The
    descending fingers press the cloth, so a point up to ``GRASP_SLACK`` box half-heights below the tip still
    counts as pinched.
    """
    half = jnp.asarray(np.array(env.solver.grasp_half, np.float32))
    surface = jax.vmap(lambda p: env.surface_height(x, p, scale), in_axes=1, out_axes=1)(points[..., :2])
    tip = jnp.concatenate([points[..., :2], env.gripper.grasp_height(surface)[..., None]], -1)
    self_in = points[..., 2] >= tip[..., 2] - GRASP_SLACK * half[2]
    in_box = jnp.all(jnp.abs(x[:, None, :, :] - tip[:, :, None, :]) <= half, axis=-1)  # (E, C, N)
    return self_in, in_box.any(axis=-1)


def _keep_inside(env, targets: jnp.ndarray) -> jnp.ndarray:
    """(E, 2) table shift that brings the targets (E, C, 2) inside ``ACTION_LIMIT - TARGET_MARGIN``.

    The best-fit pose follows the cloth, and dragging corners outwards drags the cloth along, so without this
    the targets creep off-centre until they fall outside the allowed actions, get clipped and crumple the cloth.
    (Assumes the default camera looking straight down at the origin.)
    """
    lim = jnp.abs(env.camera.uv_to_table(jnp.full((2,), ACTION_LIMIT - TARGET_MARGIN))[:2])
    high = jnp.maximum(targets.max(axis=1) - lim, 0.0)
    low = jnp.maximum(-lim - targets.min(axis=1), 0.0)
    return low - high


def fold_action(env, state, source: str, dest: str) -> jnp.ndarray:
    """Pick keypoint ``source`` and place it on keypoint ``dest`` (E, 4)."""
    names = list(env.keypoint_names)
    a, b = names.index(source), names.index(dest)
    p = state.x[:, env.keypoint_index]
    return jnp.clip(jnp.concatenate([env.camera.point_to_uv(p[:, a]), env.camera.point_to_uv(p[:, b])], -1), -1.0, 1.0)


# --- scripted policies for data generation ----------------------------------------------------------------
# Each returns the (4,) float32 action of env ``e`` and draws only from that episode's own NumPy generator, so an
# episode depends on its seed alone, whatever batch it runs in.

def _clip(a) -> np.ndarray:
    return np.clip(np.asarray(a, np.float32), -ACTION_LIMIT, ACTION_LIMIT)


def random_action(env, state, e: int, rng) -> np.ndarray:
    """Uniform over the allowed action box."""
    return rng.uniform(-ACTION_LIMIT, ACTION_LIMIT, 4).astype(np.float32)


def _pixel_uv(col, row, size: int) -> np.ndarray:
    return (np.array([col, row], np.float64) + 0.5) * 2.0 / size - 1.0


def random_on_mask_action(env, state, e: int, rng) -> np.ndarray:
    """Pick a random visible cloth pixel, place uniformly in the box."""
    a = random_action(env, state, e, rng)
    mask = np.asarray(state.obs["mask"][e])
    rows, cols = np.nonzero(mask)
    if len(rows):
        k = rng.integers(len(rows))
        a[:2] = _pixel_uv(cols[k], rows[k], mask.shape[0])
    return _clip(a)


def corner_biased_action(env, state, e: int, rng) -> np.ndarray:
    """Pick near a keypoint (corners on towels) or at an extreme cloth pixel; place uniformly."""
    a = random_action(env, state, e, rng)
    if rng.random() < 0.7:
        kp = np.asarray(env.camera.point_to_uv(state.x[e, env.keypoint_index]))
        a[:2] = kp[rng.integers(len(kp))] + rng.normal(0.0, 0.02, 2)
    else:
        mask = np.asarray(state.obs["mask"][e])
        rows, cols = np.nonzero(mask)
        if len(rows):
            d = rng.normal(size=2)
            k = int(np.argmax(cols * d[0] + rows * d[1]))  # the extreme mask point in a random direction
            a[:2] = _pixel_uv(cols[k], rows[k], mask.shape[0])
    return _clip(a)


def oracle_action(env, state, e: int, rng, noise: float = 0.0, expert=None) -> np.ndarray:
    """The flattening expert (privileged, :func:`flatten_action`) for env ``e``, plus optional Gaussian noise.

    ``expert`` may carry ``flatten_action(env, state)`` already computed for the batch.
    """
    a = np.asarray(flatten_action(env, state) if expert is None else expert)[e].astype(np.float32)
    if noise > 0:
        a = a + rng.normal(0.0, noise, 4).astype(np.float32)
    return _clip(a)


def random_fold_action(env, state, e: int, rng) -> np.ndarray:
    """Pick a random keypoint and place it on another one (a fold)."""
    p = np.asarray(env.camera.point_to_uv(state.x[e, env.keypoint_index]))
    i, j = rng.choice(len(p), 2, replace=False)
    return _clip(np.concatenate([p[i], p[j]]))
