"""CEM: convergence, agreement with a plain NumPy reference on the same noise, the mask constraint, keys."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from clothwm.config import ConfigError
from planners.cem import CEMConfig, cem, nearest_cloth_pixel, on_mask, pick_pixels, refit, top_k_by_rank

TARGET = jnp.array([-0.6, 0.6, 0.3, -0.4])  # pick off _mask()'s cloth


def quadratic(cand, key):
    return jnp.sum((cand - TARGET) ** 2, axis=(1, 2))


def test_converges_on_a_quadratic():
    cfg = CEMConfig(population=400, iterations=15)
    plan, info = jax.jit(lambda k: cem(quadratic, k, cfg))(jax.random.key(0))
    assert plan.shape == (1, 4)
    np.testing.assert_allclose(plan[0], TARGET, atol=0.02)
    assert float(info["std"].max()) < 0.05  # the Gaussian collapsed onto the optimum


def numpy_cem(cost, key, cfg: CEMConfig, mask=None):
    """The algorithm written out plainly in NumPy, drawing the same normal noise as planners.cem."""
    shape = (cfg.horizon, 4)
    mean, std = np.zeros(shape), np.full(shape, cfg.init_std)
    for k in jax.random.split(key, cfg.iterations):
        k1, _, _ = jax.random.split(k, 3)
        eps = np.asarray(jax.random.normal(k1, (cfg.population,) + shape), np.float64)
        cand = np.clip(mean + std * eps, -1, 1)
        c = np.asarray(cost(cand), np.float64)
        if mask is not None:
            px = np.clip(np.floor((cand[:, 0, :2] + 1) * mask.shape[0] / 2).astype(int), 0, mask.shape[0] - 1)
            keep = mask[px[:, 1], px[:, 0]] > 0
        else:
            keep = np.ones(len(c), bool)
        idx = np.nonzero(keep)[0]
        if len(idx) == 0:
            continue
        elite = cand[idx[np.argsort(c[idx], kind="stable")[: cfg.elites]]]
        mean, std = elite.mean(0), elite.std(0)
    return np.clip(mean, -1, 1)


@pytest.mark.parametrize("n_valid", [0, 3, 40, 200])
def test_refit_takes_the_cheapest_valid_ties_by_index(n_valid):
    """Integer costs tie often: the elites must be exactly the stable argsort's first ones among the valid."""
    rng = np.random.default_rng(n_valid)
    cand = rng.normal(size=(200, 2, 4)).astype(np.float32)
    cost = rng.integers(0, 6, 200).astype(np.float32)
    valid = np.zeros(200, bool)
    valid[rng.permutation(200)[:n_valid]] = True
    mean0, std0 = np.full((2, 4), 0.5, np.float32), np.full((2, 4), 2.0, np.float32)
    mean, std = jax.jit(refit, static_argnums=3)(cand, cost, valid, 20, mean0, std0)
    idx = np.nonzero(valid)[0]
    elite = cand[idx[np.argsort(cost[idx], kind="stable")[:20]]]
    want = (elite.mean(0), elite.std(0)) if n_valid else (mean0, std0)
    np.testing.assert_allclose(mean, want[0], atol=1e-6)
    np.testing.assert_allclose(std, want[1], atol=1e-6)


@pytest.mark.parametrize("n_valid", [0, 3, 40, 200])
def test_top_k_by_rank_is_top_k(n_valid):
    """The same values and indices as lax.top_k, which are the stable argsort's first: ties (integer scores) to
    the lower index, -inf (invalid) last."""
    rng = np.random.default_rng(n_valid)
    score = rng.integers(0, 6, 200).astype(np.float32)
    score[rng.permutation(200)[n_valid:]] = -np.inf
    top, idx = jax.jit(top_k_by_rank, static_argnums=1)(score, 20)
    want_top, want_idx = jax.lax.top_k(score, 20)
    np.testing.assert_array_equal(idx, want_idx)
    np.testing.assert_array_equal(idx, np.argsort(-score, kind="stable")[:20])
    np.testing.assert_array_equal(top, want_top)


def test_refit_selects_elites_by_rank_on_a_cuda_gpu_only_when_asked():
    """With rank_elites the sort behind top_k is left out of the CUDA program (see top_k_by_rank) and kept in
    the CPU one; without it both programs sort."""
    args = (np.zeros((50, 1, 4), np.float32), np.zeros(50, np.float32), np.ones(50, bool), 5,
            np.zeros((1, 4), np.float32), np.ones((1, 4), np.float32))
    for rank in (True, False):
        traced = jax.jit(refit, static_argnums=(3, 6)).trace(*args, rank)
        assert ("top_k" in traced.lower(lowering_platforms=("cuda",)).as_text()) is not rank
        assert "top_k" in traced.lower(lowering_platforms=("cpu",)).as_text()


def _mask():
    m = np.zeros((16, 16), np.uint8)
    m[2:9, 9:15] = 1  # cloth in the upper right
    return m


@pytest.mark.parametrize("masked", [False, True])
def test_matches_numpy_reference(masked):
    cfg = CEMConfig(population=300, iterations=6, elite_fraction=0.1, horizon=2)
    mask = _mask() if masked else None
    target = np.array([[-0.5, 0.5, 0.2, 0.1], [0.0, -0.3, 0.4, 0.6]])
    cost_np = lambda c: ((c - target) ** 2).sum((1, 2))
    cost_j = lambda c, k: jnp.sum((c - target) ** 2, axis=(1, 2))
    key = jax.random.key(3)
    ours, _ = cem(cost_j, key, cfg, None if mask is None else jnp.asarray(mask))
    ref = numpy_cem(cost_np, key, cfg, mask)
    np.testing.assert_allclose(np.asarray(ours), ref, atol=1e-4)


def test_action_limit_bounds_every_candidate_and_the_plan():
    far = jnp.array([[0.9, -0.95, 0.8, 0.0]])  # the optimum lies outside the box
    seen = []

    def cost(c, k):
        jax.debug.callback(lambda x: seen.append(np.asarray(x)), c)  # every candidate scored
        return jnp.sum((c - far) ** 2, axis=(1, 2))

    plan, _ = cem(cost, jax.random.key(0), CEMConfig(population=200, iterations=6, action_limit=0.7))
    jax.effects_barrier()
    assert len(seen) == 6 and max(float(np.abs(c).max()) for c in seen) <= 0.7
    np.testing.assert_allclose(np.asarray(plan[0]), [0.7, -0.7, 0.7, 0.0], atol=0.05)
    free, _ = cem(cost, jax.random.key(0), CEMConfig(population=200, iterations=6))
    assert float(np.abs(free).max()) > 0.75  # the default (ClothMaskPick) box is [-1, 1]


def test_mask_keeps_picks_on_cloth_even_when_cost_prefers_off_cloth():
    mask = _mask()
    cfg = CEMConfig(population=300, iterations=8)
    plan, info = cem(quadratic, jax.random.key(1), cfg, jnp.asarray(mask))  # the target pick is off the cloth
    assert bool(on_mask(jnp.asarray(mask), plan[:, :2])[0])
    assert int(info["valid"][0]) > 0
    free, _ = cem(quadratic, jax.random.key(1), cfg, None)
    assert not bool(on_mask(jnp.asarray(mask), free[:, :2])[0])  # unconstrained it goes off the cloth


def test_nonconvex_mask_still_returns_an_on_cloth_pick():
    ring = np.zeros((16, 16), np.uint8)
    ring[2:14, 2:14] = 1
    ring[5:11, 5:11] = 0  # a hole in the middle: the mean of ring picks lands in it
    cost = lambda c, k: jnp.sum(c[:, 0, :2] ** 2, -1)  # prefers the centre (the hole)
    plan, _ = cem(cost, jax.random.key(0), CEMConfig(population=400, iterations=10), jnp.asarray(ring))
    assert bool(on_mask(jnp.asarray(ring), plan[:, :2])[0])


@pytest.mark.parametrize("option", [{"pick_sampling": "mask"}, {"off_mask": "snap"}])
def test_mask_options_only_draw_cloth_picks(option):
    mask = jnp.asarray(_mask())
    cfg = CEMConfig(population=200, iterations=3, **option)
    plan, info = cem(quadratic, jax.random.key(2), cfg, mask)
    assert np.all(np.asarray(info["valid"]) == cfg.population)  # every candidate's pick is on the cloth
    assert bool(on_mask(mask, plan[:, :2])[0])


def test_nearest_cloth_pixel():
    mask = np.zeros((8, 8), np.uint8)
    mask[1, 6] = mask[6, 1] = 1
    table = np.asarray(nearest_cloth_pixel(jnp.asarray(mask)))
    assert table[1 * 8 + 6] == 1 * 8 + 6 and table[0 * 8 + 7] == 1 * 8 + 6 and table[7 * 8 + 0] == 6 * 8 + 1


def test_pick_pixel_rule_matches_the_dataset():
    a = jnp.array([[-1.0, -1.0], [1.0, 1.0], [0.0, -0.01]])
    row, col = pick_pixels(a, 64)
    assert row.tolist() == [0, 63, 31] and col.tolist() == [0, 63, 32]


def test_same_key_same_plan_and_batched_equals_single():
    cfg = CEMConfig(population=100, iterations=3)
    run = jax.jit(lambda k, t: cem(lambda c, _: jnp.sum((c - t) ** 2, axis=(1, 2)), k, cfg)[0])
    keys = jax.random.split(jax.random.key(5), 3)
    targets = jnp.array([[0.1, 0.2, 0.3, 0.4], [-0.5, 0.0, 0.5, 0.0], [0.9, -0.9, 0.0, 0.2]])
    batched = jax.vmap(run)(keys, targets)
    for i in range(3):
        np.testing.assert_allclose(batched[i], run(keys[i], targets[i]), atol=1e-6)
    np.testing.assert_array_equal(run(keys[0], targets[0]), run(keys[0], targets[0]))
    unrolled = dataclasses.replace(cfg, unroll=2)  # 3 iterations in trips of 2: the same algorithm
    plan = jax.jit(lambda k, t: cem(lambda c, _: jnp.sum((c - t) ** 2, axis=(1, 2)), k, unrolled)[0])
    np.testing.assert_allclose(plan(keys[1], targets[1]), run(keys[1], targets[1]), atol=1e-6)


def test_bad_config_names_the_key():
    with pytest.raises(ConfigError, match="elite_fraction"):
        CEMConfig(elite_fraction=0.0)
