"""Scripted policies acting on simcloth states (privileged: they may read particles and the flat pose).

The keypoint-matching flattener and keypoint folds are batched JAX functions returning (E, 4) actions; the
data-generation policies below act for one env at a time with that episode's own RNG. Actions are normalised
image coordinates (pick u, pick v, place u, place v).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from simcloth import metrics


def keypoint_targets(env, state) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Keypoints now (E, K, 3) and their xy (E, K, 2) on the flat cloth laid at its best-fit pose."""
    fitted = metrics.fit_flat(jnp.asarray(env.mesh.vertices[:, :2]), state.x[..., :2], state.params["scale"])
    return state.x[:, env.keypoint_index], fitted[:, env.keypoint_index]


def flatten_action(env, state) -> jnp.ndarray:
    """Drag the keypoint farthest from its flat-pose target onto that target."""
    now, target = keypoint_targets(env, state)
    err = jnp.linalg.norm(now[..., :2] - target, axis=-1)
    k = jnp.argmax(err, axis=1)
    pick = jnp.take_along_axis(now, k[:, None, None], axis=1)[:, 0]
    place = jnp.take_along_axis(target, k[:, None, None], axis=1)[:, 0]
    place = jnp.concatenate([place, jnp.zeros_like(place[:, :1])], -1)
    return jnp.clip(jnp.concatenate([env.camera.point_to_uv(pick), env.camera.point_to_uv(place)], -1), -1.0, 1.0)


def fold_action(env, state, source: str, dest: str) -> jnp.ndarray:
    """Pick keypoint ``source`` and place it on keypoint ``dest`` (E, 4)."""
    names = list(env.keypoint_names)
    a, b = names.index(source), names.index(dest)
    p = state.x[:, env.keypoint_index]
    return jnp.clip(jnp.concatenate([env.camera.point_to_uv(p[:, a]), env.camera.point_to_uv(p[:, b])], -1), -1.0, 1.0)


# --- scripted policies for data generation ----------------------------------------------------------------
# Each returns the (4,) float32 action of env ``e`` and draws only from that episode's own NumPy generator, so an
# episode depends on its seed alone, whatever batch it runs in.

ACTION_LIMIT = 0.7  # the PlaNet-ClothPick reward penalises |a| > 0.7 (REFERENCE §3): scripted actions stay inside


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
    """Keypoint-matching expert (privileged): drag the keypoint farthest from its flat-pose target onto it.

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
