"""Cross-entropy method over pick-and-place plans: one jitted function, a fixed population, explicit keys.

A plan is (horizon, 4) actions (pick u, pick v, place u, place v) in [-1, 1]. Each iteration draws ``population``
candidates from a diagonal Gaussian, clips them to [-action_limit, action_limit] (ClothMaskPick: 1), scores them
with ``cost_fn``, and refits the Gaussian to the ``elites`` cheapest *valid* candidates. Invalid candidates (first
pick off the cloth mask) never become elites; when fewer than ``elites`` are valid, all valid ones are used; when
none is, the Gaussian is kept.
ClothMaskPick drops invalid candidates, so its population shrinks; keeping it fixed and masking is the same
selection with static shapes (REFERENCE §6). The result is the clipped mean of the last Gaussian -- unless its
pick is off the mask (the mask need not be convex), when the cheapest valid candidate seen is returned instead.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Literal

import jax
import jax.numpy as jnp

from clothwm.config import check


@dataclasses.dataclass(frozen=True)
class CEMConfig:
    """The defaults are ClothMaskPick-MPC's planner (REFERENCE §6)."""

    population: int = 5000  # candidates drawn per iteration (fixed; invalid ones are masked out)
    iterations: int = 100  # CEM rounds: draw, score, refit the Gaussian
    elite_fraction: float = 0.1  # of the drawn population: 500 elites of 5000
    horizon: int = 1  # actions per plan; only the first is executed (MPC)
    init_std: float = 1.0  # std of the initial Gaussian in every action dimension
    pick_sampling: Literal["gaussian", "mask"] = "gaussian"  # "mask": first picks drawn from cloth pixels
    off_mask: Literal["exclude", "snap", "allow"] = "exclude"  # what happens to a first pick off the mask
    warm_start: bool = False  # start from the previous plan shifted by one step instead of mean 0
    sample_imagination: bool = False  # score candidates on sampled (True) or mean (False) prior states
    unroll: int = 1  # iterations per trip of the compiled loop: fewer trips and fusion across them (a GPU knob)
    # Candidates and the plan are clipped to [-action_limit, action_limit]. ClothMaskPick uses 1; the eval configs
    # use 0.7, the box every scripted policy of our datasets acts in (simcloth.policies.ACTION_LIMIT, where the
    # reward starts to penalise): a model never trained beyond it only extrapolates there.
    action_limit: float = 1.0

    def __post_init__(self):
        check(self.population >= 2, "population", "must be >= 2")
        check(self.iterations >= 1, "iterations", "must be >= 1")
        check(0.0 < self.elite_fraction <= 1.0, "elite_fraction", "must be in (0, 1]")
        check(self.horizon >= 1, "horizon", "must be >= 1")
        check(self.init_std > 0, "init_std", "must be > 0")
        check(self.unroll >= 1, "unroll", "must be >= 1")
        check(0.0 < self.action_limit <= 1.0, "action_limit", "must be in (0, 1]")

    @property
    def elites(self) -> int:
        return max(1, int(round(self.elite_fraction * self.population)))


def pick_pixels(uv, size: int):
    """(row, col) int32 of normalised image coordinates uv (..., 2); the dataset's int((a + 1) * H / 2) rule."""
    px = jnp.clip(jnp.floor((uv + 1.0) * (size / 2.0)).astype(jnp.int32), 0, size - 1)
    return px[..., 1], px[..., 0]


def on_mask(mask, uv):
    """Whether each pick uv (N, 2) lands on a cloth pixel of ``mask`` (H, W)."""
    row, col = pick_pixels(uv, mask.shape[0])
    return mask[row, col] > 0


def pixel_centres(size: int):
    """(size², 2) normalised (u, v) of every pixel centre in row-major order."""
    c = (jnp.arange(size) + 0.5) * (2.0 / size) - 1.0
    v, u = jnp.meshgrid(c, c, indexing="ij")
    return jnp.stack([u.ravel(), v.ravel()], -1)


def nearest_cloth_pixel(mask):
    """(H·W,) flat index of the nearest cloth pixel to every pixel (itself when on cloth; 0 if no cloth)."""
    size = mask.shape[0]
    uv = pixel_centres(size)
    cloth = mask.ravel() > 0

    def one(p):
        d = jnp.sum((uv - p) ** 2, -1)
        return jnp.argmin(jnp.where(cloth, d, jnp.inf))

    return jax.lax.map(one, uv, batch_size=256)


def _sample_mask_picks(key, mask, mean, std, n):
    """n picks drawn from cloth pixels weighted by the Gaussian (mean, std) (2,), jittered inside the pixel."""
    size = mask.shape[0]
    uv = pixel_centres(size)
    logp = -0.5 * jnp.sum(((uv - mean) / std) ** 2, -1)
    logits = jnp.where(mask.ravel() > 0, logp, -jnp.inf)
    logits = jnp.where(jnp.any(mask > 0), logits, 0.0)  # no cloth: uniform over the image
    k1, k2 = jax.random.split(key)
    idx = jax.random.categorical(k1, logits, shape=(n,))
    jitter = jax.random.uniform(k2, (n, 2), minval=-1.0, maxval=1.0) / size
    return uv[idx] + jitter


def cem(cost_fn: Callable, key, cfg: CEMConfig, mask=None, mean=None, rank_elites: bool = False):
    """Plan (horizon, 4) minimising ``cost_fn(candidates (P, horizon, 4), key) -> (P,)``.

    ``mask`` (H, W) is the current cloth mask (None: no pick constraint); ``mean`` an initial mean (warm start);
    ``rank_elites``: on a CUDA GPU select the elites by rank (see :data:`RANK_MAX_ENVS`); the same elites.
    Returns (plan, info) with the final mean, std and the number of valid candidates per iteration.
    """
    shape = (cfg.horizon, 4)
    mean = jnp.zeros(shape) if mean is None else jnp.asarray(mean, jnp.float32).reshape(shape)
    std = jnp.full(shape, cfg.init_std)
    constrained = mask is not None and cfg.off_mask != "allow"
    lim = cfg.action_limit
    table = nearest_cloth_pixel(mask) if mask is not None and cfg.off_mask == "snap" else None

    def iteration(carry, key):
        mean, std, best, best_cost = carry
        k1, k2, k3 = jax.random.split(key, 3)
        cand = mean + std * jax.random.normal(k1, (cfg.population,) + shape)
        cand = jnp.clip(cand, -lim, lim)
        if mask is not None and cfg.pick_sampling == "mask":
            cand = cand.at[:, 0, :2].set(_sample_mask_picks(k2, mask, mean[0, :2], std[0, :2], cfg.population))
        if table is not None:
            row, col = pick_pixels(cand[:, 0, :2], mask.shape[0])
            snapped = pixel_centres(mask.shape[0])[table[row * mask.shape[0] + col]]
            keep = mask[row, col] > 0
            cand = cand.at[:, 0, :2].set(jnp.where(keep[:, None], cand[:, 0, :2], snapped))
        cost = cost_fn(cand, k3)
        valid = on_mask(mask, cand[:, 0, :2]) if constrained else jnp.ones(cfg.population, bool)
        valid = valid & jnp.isfinite(cost)
        mean, std = refit(cand, cost, valid, cfg.elites, mean, std, rank_elites)
        i = jnp.argmin(jnp.where(valid, cost, jnp.inf))
        better = valid[i] & (cost[i] < best_cost)
        best = jnp.where(better, cand[i], best)
        return (mean, std, best, jnp.where(better, cost[i], best_cost)), valid.sum()

    keys = jax.random.split(key, cfg.iterations)
    init = (mean, std, jnp.clip(mean, -lim, lim), jnp.asarray(jnp.inf))
    (mean, std, best, best_cost), n_valid = jax.lax.scan(iteration, init, keys, unroll=cfg.unroll)
    plan = jnp.clip(mean, -lim, lim)
    if constrained:
        # The mean of on-cloth picks can fall off a non-convex mask: then return the best valid candidate seen.
        off = ~on_mask(mask, plan[None, 0, :2])[0] & jnp.isfinite(best_cost)
        plan = jnp.where(off, best, plan)
    return plan, {"mean": mean, "std": std, "valid": n_valid, "best_cost": best_cost}


def top_k_by_rank(score, k: int):
    """``lax.top_k(score, k)`` from each score's rank, counted against all others at once: the same values and
    indices (ties to the lower index), without a sort.

    P² comparisons and two reductions: on a GPU fused kernels, where top_k's sort of 5000 scores took ≈ 44 µs of
    every CEM iteration (H200 profile); on a CPU the sort is far cheaper (≈ 58× on a 2-core Zen 5).
    """
    i = jnp.arange(score.shape[0])
    beats = (score[None, :] > score[:, None]) | ((score[None, :] == score[:, None]) & (i[None, :] < i[:, None]))
    rank = beats.sum(1)  # a permutation of 0..P-1: the position in top_k's order
    idx = jnp.where(rank[None, :] == jnp.arange(k)[:, None], i[None, :], 0).sum(1)
    return score[idx], idx


# Envs planning at once up to which a planner selects elites by rank on a CUDA GPU: the rank form's work grows with
# the envs, the batched sort's barely (one H200, refit in 100 iterations of 5000, ms by rank against by top_k:
# 1 env 3.3 / 6.6, 4 envs 6.1 / 6.9, 8 envs 17.0 / 7.1, 40 envs 41.5 / 7.5; tools/gpu/elite_bench.py).
RANK_MAX_ENVS = 4


def refit(cand, cost, valid, elites: int, mean, std, rank_elites: bool = False):
    """Mean and (biased) std of the ``elites`` cheapest valid candidates; unchanged when none is valid.
    ``rank_elites``: found by :func:`top_k_by_rank` on a CUDA GPU, else by ``lax.top_k``."""
    score = jnp.where(valid, -cost, -jnp.inf)

    def top_k(s):  # a tuple: lax.top_k returns a list, and platform_dependent's branches must return one type
        return tuple(jax.lax.top_k(s, elites))

    if rank_elites:
        top, idx = jax.lax.platform_dependent(score, cuda=lambda s: top_k_by_rank(s, elites), default=top_k)
    else:
        top, idx = top_k(score)
    w = jnp.isfinite(top).astype(cand.dtype)  # an elite slot filled by an invalid candidate counts for nothing
    n = w.sum()
    x = cand[idx]
    wx = w[:, None, None]
    new_mean = (wx * x).sum(0) / jnp.maximum(n, 1.0)
    new_std = jnp.sqrt((wx * (x - new_mean) ** 2).sum(0) / jnp.maximum(n, 1.0))
    ok = n > 0
    return jnp.where(ok, new_mean, mean), jnp.where(ok, new_std, std)
