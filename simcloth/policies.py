"""Scripted, batched policies acting on simcloth states (privileged: they may read particles and the flat pose).

So far: the keypoint-matching flattener that the oracle builds on, and a fold. Each returns (E, 4) actions in
normalised image coordinates.
"""

from __future__ import annotations

import jax.numpy as jnp

from simcloth import metrics


def keypoint_targets(env, state) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Keypoints now (E, K, 3) and their xy (E, K, 2) on the flat cloth laid at its best-fit pose."""
    flat = jnp.asarray(env.mesh.vertices[:, :2])
    rot, _ = metrics.best_fit_pose(flat, state.x[..., :2])
    c0, c1 = flat.mean(axis=0), state.x[..., :2].mean(axis=1)
    rel = (flat[env.keypoint_index] - c0)[None] * state.params["scale"][:, None, None]
    target = jnp.einsum("eij,ekj->eki", rot, rel) + c1[:, None, :]
    return state.x[:, env.keypoint_index], target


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
