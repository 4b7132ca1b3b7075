"""Scripted policies: the flattening expert's rules on made-up states, and the oracle against random on seeded
crumpled towels in the simulator (CPU)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import simcloth
from simcloth import metrics
from simcloth import policies as P


@pytest.fixture(scope="module")
def flat_env():
    """Two flat 8x8 towels (cheap: a flat reset simulates nothing)."""
    env = simcloth.make_env("towel", num_envs=2, init="flat", garment_params={"resolution": 8})
    return env, env.reset(jax.random.key(0))


def _table_xy(env, uv):
    return np.asarray(env.camera.uv_to_table(jnp.asarray(uv)))[..., :2]


def test_flatten_action_drags_the_stray_corner_onto_its_flat_pose_target(flat_env):
    env, state = flat_env
    x = np.asarray(state.x).copy()
    stray = env.keypoint_index[[0, 3]]
    x[[0, 1], stray, :2] *= 0.6  # one corner per towel dragged in, off the flat pose
    s = env.set_state(state, x)
    a = np.asarray(P.flatten_action(env, s))
    assert a.shape == (2, 4) and np.all(np.abs(a) <= P.ACTION_LIMIT)
    np.testing.assert_allclose(_table_xy(env, a[:, :2]), x[[0, 1], stray, :2], atol=1e-5)
    fit = np.asarray(metrics.fit_flat(jnp.asarray(env.mesh.vertices[:, :2]), s.x[..., :2], s.params["scale"]))
    np.testing.assert_allclose(_table_xy(env, a[:, 2:]), fit[[0, 1], stray], atol=1e-5)


def test_flatten_action_keeps_targets_inside_the_action_limit(flat_env):
    env, state = flat_env
    x = np.asarray(state.x).copy()
    x[:, :, :2] += np.array([0.25, -0.2])  # flat towels near the edge of the workspace, one corner off
    x[:, env.keypoint_index[0], :2] += np.array([0.03, 0.03])
    s = env.set_state(state, x)
    lim = np.abs(_table_xy(env, np.full(2, P.ACTION_LIMIT - P.TARGET_MARGIN)))
    fit = np.asarray(metrics.fit_flat(jnp.asarray(env.mesh.vertices[:, :2]), s.x[..., :2], s.params["scale"]))
    assert np.all((np.abs(fit[:, env.keypoint_index]) > lim).any(axis=(1, 2)))  # the best fit pokes out ...
    a = np.asarray(P.flatten_action(env, s))
    assert np.all(np.abs(a) <= P.ACTION_LIMIT)
    assert np.all(np.abs(_table_xy(env, a[:, 2:])) <= lim + 1e-5)  # ... the targets are shifted inside


def test_pinches_sees_a_corner_under_another_layer(flat_env):
    env, state = flat_env
    x = np.asarray(state.x).copy()
    c0, c1 = env.keypoint_index[:2]
    centre = int(np.argmin(np.linalg.norm(env.mesh.vertices[:, :2], axis=1)))
    x[0, centre] = x[0, c0] + np.array([0.0, 0.0, 0.03])  # towel 0: a layer over corner 0; towel 1 stays flat
    pts = jnp.asarray(x[:, [c0, c1]])
    itself, anything = (np.asarray(v) for v in P.pinches(env, jnp.asarray(x), pts, state.params["scale"]))
    np.testing.assert_array_equal(itself, [[False, True], [True, True]])  # the jaw closes on the top layer
    np.testing.assert_array_equal(anything, [[True, True], [True, True]])
    s = env.set_state(state, x)
    a = np.asarray(P.flatten_action(env, s))
    assert np.all(np.abs(a) <= P.ACTION_LIMIT)


SEEDS = [0, 1, 2, 3, 5, 6]  # crumpled 16x16 towels: seeds 0-6 less 4, which starts almost flat (NC 0.94)
STEPS = 20
STOP_NC = 0.99  # the oracle's null action from here on, as datagen's oracle_stop_nc


def _run(env, policy: str, steps: int) -> np.ndarray:
    """NC (E, <= steps + 1) of ``policy`` on the towels of SEEDS. The oracle stops once every towel is flat."""
    rngs = [np.random.default_rng(s) for s in SEEDS]
    state = env.reset(jnp.stack([jax.random.key(s) for s in SEEDS]))
    nc = [np.asarray(state.metrics["nc"])]
    for _ in range(steps):
        if policy == "oracle":
            if np.all(nc[-1] >= STOP_NC):
                break
            expert = np.asarray(P.flatten_action(env, state))
            a = [np.zeros(4, np.float32) if nc[-1][e] >= STOP_NC
                 else P.oracle_action(env, state, e, rngs[e], expert=expert) for e in range(env.num_envs)]
        else:
            a = [P.random_action(env, state, e, rngs[e]) for e in range(env.num_envs)]
        state = env.step(state, np.stack(a))
        nc.append(np.asarray(state.metrics["nc"]))
    return np.stack(nc, 1)


@pytest.mark.slow
def test_oracle_flattens_crumpled_towels_and_beats_random():
    # ~70-80 s on the 2-core CPU. Random flattens a coarse towel by chance surprisingly often (about 80 % of
    # 16x16 towels touch NC 0.95 within 20 random actions in benchmarks/oracle.py), so the clear gap is in how
    # fast: after 5 actions. After 20 the gap is smaller and noisier (0.10-0.19 over 6-16 seeds).
    env = simcloth.make_env("towel", num_envs=len(SEEDS), garment_params={"resolution": 16})
    oracle, random = _run(env, "oracle", STEPS), _run(env, "random", STEPS)
    oracle = np.pad(oracle, ((0, 0), (0, STEPS + 1 - oracle.shape[1])), mode="edge")  # it stopped when flat
    np.testing.assert_array_equal(oracle[:, 0], random[:, 0])  # the same towels
    assert oracle[:, 0].max() < 0.9  # they start crumpled
    reached = (oracle[:, 1:] >= 0.95).any(axis=1)
    assert reached.mean() >= 0.6, oracle.round(3)
    assert oracle[:, 5].mean() >= random[:, 5].mean() + 0.15, (oracle[:, 5].round(3), random[:, 5].round(3))
    assert oracle[:, -1].mean() >= random[:, -1].mean() + 0.05, (oracle[:, -1].round(3), random[:, -1].round(3))
