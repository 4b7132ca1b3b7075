"""Flattening metrics (REFERENCE §2) and the PlaNet-ClothPick reward (REFERENCE §3), in JAX.

Coverage is measured on a top-down orthographic rasterisation of the cloth triangles (``simcloth.raster``) over a
fixed square of the table, not from the camera image, so it is in m² and independent of perspective:

- coverage = covered cells x cell area; NC = coverage / coverage of the same cloth laid flat (rasterised the
  same way, so a flat cloth has NC = 1 up to edge cells);
- NI = (coverage - initial coverage) / (flat coverage - initial coverage), 0 when the episode started flat;
- IoU with the goal: the flat cloth (or its mirror image, whichever fits better: a cloth lying flat back side up
  is flat) is laid at the rigid 2-D pose that best fits the current particles (Kabsch on x, y), rasterised, and
  intersected with the current coverage — a translation- and rotation-invariant "IoU with the goal mask";
- a keypoint is visible when nothing covers it from above (its height is within a cloth thickness of the
  highest cloth over its cell);
- success: towels NC >= 0.99 with all four corners visible; garments NC > 0.9 and IoU > 0.8.
"""

from __future__ import annotations

import jax.numpy as jnp

FLAT_NC = 0.98  # NC above which the reward counts the cloth as flat (+0.5), and leaving it costs -0.5


def fit_flat(flat_xy: jnp.ndarray, xy: jnp.ndarray, scale: jnp.ndarray) -> jnp.ndarray:
    """The flat cloth (N, 2), scaled per env, at the planar pose that best fits ``xy`` (E, N, 2) -> (E, N, 2).

    Both the cloth and its mirror image (lying back side up) are fitted; the closer one wins, so a cloth that is
    flat but upside down counts as flat.
    """
    c0 = flat_xy.mean(axis=0)
    rel = (flat_xy - c0)[None] * scale[:, None, None]
    best, best_err = None, None
    for sign in (1.0, -1.0):
        tmpl = rel * jnp.array([sign, 1.0])
        rot, trans = _kabsch(tmpl, xy)
        fitted = jnp.einsum("eij,enj->eni", rot, tmpl) + trans[:, None, :]
        err = jnp.sum((fitted - xy) ** 2, axis=(1, 2))
        if best is None:
            best, best_err = fitted, err
        else:
            better = (err < best_err)[:, None, None]
            best = jnp.where(better, fitted, best)
    return best


def _kabsch(a: jnp.ndarray, xy: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Rotation (E, 2, 2) and translation (E, 2) best mapping per-env points ``a`` (E, N, 2) onto ``xy``."""
    ca, c1 = a.mean(axis=1), xy.mean(axis=1)
    p, q = a - ca[:, None], xy - c1[:, None]
    s_cos = jnp.sum(p[..., 0] * q[..., 0] + p[..., 1] * q[..., 1], axis=1)
    s_sin = jnp.sum(p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0], axis=1)
    theta = jnp.arctan2(s_sin, s_cos)
    c, s = jnp.cos(theta), jnp.sin(theta)
    rot = jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)
    return rot, c1 - jnp.einsum("eij,ej->ei", rot, ca)


def keypoint_visible(
    points: jnp.ndarray, height: jnp.ndarray, half_extent: float, tolerance: float
) -> jnp.ndarray:
    """(E, K) bool: keypoints (E, K, 3) not covered from above in the raster height map (E, R, R)."""
    res = height.shape[-1]
    cell = 2.0 * half_extent / res
    col = jnp.floor((points[..., 0] + half_extent) / cell).astype(jnp.int32)
    row = jnp.floor((half_extent - points[..., 1]) / cell).astype(jnp.int32)
    inside = (col >= 0) & (col < res) & (row >= 0) & (row < res)
    col, row = jnp.clip(col, 0, res - 1), jnp.clip(row, 0, res - 1)
    top = jnp.take_along_axis(height.reshape(height.shape[0], -1), row * res + col, axis=1)
    return inside & (points[..., 2] >= top - tolerance)


def reward(prev_nc: jnp.ndarray, nc: jnp.ndarray, action: jnp.ndarray) -> jnp.ndarray:
    """PlaNet-ClothPick reward of the last action; rules applied in order, each overwriting the previous."""
    r = nc - prev_nc
    r = jnp.where((r < 1e-4) & (nc < 1.0), -0.5, r)
    r = jnp.where(jnp.max(jnp.abs(action), axis=-1) > 0.7, -0.5, r)
    r = jnp.where((prev_nc > FLAT_NC) & (nc < FLAT_NC), -0.5, r)
    r = jnp.where(nc > FLAT_NC, 0.5, r)
    return r.astype(jnp.float32)


def flattening_metrics(
    occupancy: jnp.ndarray,
    height: jnp.ndarray,
    fit_occupancy: jnp.ndarray,
    keypoints: jnp.ndarray,
    cell_area: float,
    half_extent: float,
    flat_coverage: jnp.ndarray,
    initial_coverage: jnp.ndarray,
    thickness: jnp.ndarray,
    is_towel: bool,
) -> dict[str, jnp.ndarray]:
    """All per-state metrics from the raster of the cloth (and of the best-fit flat cloth)."""
    occ = occupancy.astype(bool)
    fit = fit_occupancy.astype(bool)
    coverage = occ.sum(axis=(1, 2)).astype(jnp.float32) * cell_area
    nc = coverage / flat_coverage
    denom = flat_coverage - initial_coverage
    ni = jnp.where(jnp.abs(denom) > 1e-3 * flat_coverage, (coverage - initial_coverage) / denom, 0.0)
    inter = (occ & fit).sum(axis=(1, 2))
    union = (occ | fit).sum(axis=(1, 2))
    iou = inter / jnp.maximum(union, 1)
    visible = keypoint_visible(keypoints, height, half_extent, thickness[:, None])
    if is_towel:
        success = (nc >= 0.99) & jnp.all(visible, axis=1)
    else:
        success = (nc > 0.9) & (iou > 0.8)
    return {
        "coverage": coverage.astype(jnp.float32),
        "nc": nc.astype(jnp.float32),
        "ni": ni.astype(jnp.float32),
        "iou": iou.astype(jnp.float32),
        "keypoints_visible": visible.sum(axis=1).astype(jnp.int32),
        "success": success,
    }
