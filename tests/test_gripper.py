"""Gantry gripper: the planned primitive, the simulated jaw, MJX vs C MuJoCo, config validation."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from clothwm.config import ConfigError, from_dict
from simcloth.gripper import SEGMENTS, Gripper, GripperConfig, longest_primitive_steps

CFG = GripperConfig(backend="mujoco")
W = CFG.workspace_half_extent
SEG = {name: i for i, name in enumerate(SEGMENTS)}


def _random_actions(key, num_envs):
    k1, k2, k3 = jax.random.split(key, 3)
    pick = jax.random.uniform(k1, (num_envs, 2), minval=-0.6, maxval=0.6)
    place = jax.random.uniform(k2, (num_envs, 2), minval=-0.6, maxval=0.6)
    grasp_z = jax.random.uniform(k3, (num_envs,), minval=0.0, maxval=CFG.max_grasp_z)
    return pick, place, grasp_z


@pytest.fixture(scope="module")
def run():
    """Six envs on the C backend: four random, one corner-to-corner at the highest grasp, one pick == place."""
    pick, place, gz = _random_actions(jax.random.key(7), 4)
    pick = jnp.concatenate([pick, jnp.array([[-W, -W], [0.1, -0.2]])])
    place = jnp.concatenate([place, jnp.array([[W, W], [0.1, -0.2]])])
    gz = jnp.concatenate([gz, jnp.array([CFG.max_grasp_z, 0.0])])
    g = Gripper(CFG, num_envs=6)
    traj = jax.jit(g.trajectory)(pick, place, gz)
    p = g.plan(pick, place, gz)
    return g, (pick, place, gz), jax.tree.map(np.asarray, traj), jax.tree.map(np.asarray, p)


def _speed(tip):
    return np.linalg.norm(np.diff(tip, axis=-2), axis=-1) / CFG.control_dt


def test_mjx_matches_c_mujoco():
    pick, place, gz = _random_actions(jax.random.key(1), 3)
    c = Gripper(CFG, 3).trajectory(pick, place, gz)
    m = jax.jit(Gripper(dataclasses.replace(CFG, backend="mjx"), 3).trajectory)(pick, place, gz)
    assert float(jnp.abs(m.tip - c.tip).max()) < 1e-4
    assert float(jnp.abs(m.gap - c.gap).max()) < 1e-4
    for a, b in ((m.holding, c.holding), (m.active, c.active), (m.num_steps, c.num_steps)):
        np.testing.assert_array_equal(a, b)
    assert float(jnp.abs(m.tip[:, 1:] - m.tip[:, :1]).max()) > 0.1  # it really moved


def test_output_types_and_shapes(run):
    _, _, traj, _ = run
    T = CFG.max_steps
    assert traj.tip.shape == (6, T, 3) and traj.tip.dtype == np.float32
    assert traj.gap.shape == (6, T) and traj.gap.dtype == np.float32
    assert traj.holding.dtype == np.bool_ and traj.active.dtype == np.bool_
    assert traj.num_steps.shape == (6,) and traj.num_steps.dtype == np.int32


def test_waypoints_reached(run):
    _, (pick, place, _), traj, p = run
    pick, place = np.clip(pick, -W, W), np.clip(place, -W, W)
    for e in range(6):
        b = p.bounds[e]
        # start: open, at rest above the pick point
        np.testing.assert_allclose(traj.tip[e, 0], [*pick[e], max(CFG.approach_height, p.lift_z[e])], atol=1e-6)
        # grasp (holding rises): at the grasp height over the pick point, jaw closed
        k = b[SEG["lift"]]
        assert abs(traj.tip[e, k, 2] - p.grasp_z[e]) < 1e-3
        assert np.abs(traj.tip[e, k, :2] - pick[e]).max() < 1e-3
        assert abs(traj.gap[e, k] - CFG.closed_gap) < 1e-3
        # carrying at the lift height (after the servo caught up with the corner)
        carry = traj.tip[e, b[SEG["carry"]] + 3 : b[SEG["lower"]] + 1, 2]
        assert e == 5 or np.abs(carry - p.lift_z[e]).max() < 1e-3  # env 5 has no carry
        assert p.lift_z[e] >= max(CFG.lift_height, p.grasp_z[e] + CFG.lift_clearance) - 1e-6
        # release (holding falls): over the place point, at the place height, still closed
        k = b[SEG["open"]]
        assert np.abs(traj.tip[e, k, :2] - place[e]).max() < 2e-3
        assert abs(traj.tip[e, k, 2] - CFG.place_height) < 1e-3
        assert abs(traj.gap[e, k] - CFG.closed_gap) < 1e-3
        # end: open, retreated, still
        assert abs(traj.tip[e, -1, 2] - CFG.retreat_height) < 1e-4
        assert abs(traj.gap[e, -1] - CFG.open_gap) < 1e-4
        tail = traj.tip[e, traj.num_steps[e] + 3 :]
        assert np.abs(tail - tail[-1]).max() < 1e-4  # holds still after the primitive
    assert p.grasp_z[4] == pytest.approx(CFG.max_grasp_z) and p.lift_z[4] > CFG.lift_height


def test_tracking_during_carry(run):
    _, _, traj, p = run
    for e in range(6):
        carry = slice(p.bounds[e, SEG["carry"]], p.bounds[e, SEG["lower"]] + 1)
        err = np.linalg.norm(traj.tip[e, carry] - p.targets[e, carry, :3], axis=-1)
        assert err.max() < 0.02 * CFG.loaded_speed  # the servos trail by ~12 ms x speed (~6 mm at 0.5 m/s)
    # the lag is real (the check above is not vacuous) for the long diagonal
    carry = slice(p.bounds[4, SEG["carry"]], p.bounds[4, SEG["lower"]])
    assert np.linalg.norm(traj.tip[4, carry] - p.targets[4, carry, :3], axis=-1).max() > 1e-3


def test_speed_limits(run):
    _, _, traj, _ = run
    speed = _speed(traj.tip)  # (E, T-1): step k -> k+1
    vz = np.abs(np.diff(traj.tip[..., 2], axis=-1)) / CFG.control_dt
    holding = traj.holding[:, :-1] | traj.holding[:, 1:]
    assert speed[holding].max() <= CFG.loaded_speed * 1.01
    assert speed[holding].max() >= CFG.loaded_speed * 0.95  # the long carry really runs near the cap
    assert speed.max() <= max(CFG.loaded_speed, min(CFG.empty_speed, CFG.vertical_speed)) * 1.01
    assert vz.max() <= CFG.vertical_speed * 1.01


def test_flags_have_one_edge_each(run):
    _, _, traj, p = run
    for e in range(6):
        for flag in (traj.holding[e], traj.active[e]):
            d = np.diff(flag.astype(np.int8))
            rising, falling = int((d == 1).sum()), int((d == -1).sum())
            assert falling == 1 and rising == (0 if flag[0] else 1)
        assert traj.active[e, 0] and not traj.holding[e, 0]
        assert not traj.active[e, -1]
        assert np.all(traj.active[e][traj.holding[e]])  # holding only while active
        assert traj.num_steps[e] == p.bounds[e, -1]
        assert traj.active[e].sum() == p.bounds[e, SEG["retreat"]] < traj.num_steps[e]  # settling overlaps the retreat
    assert len(set(traj.num_steps.tolist())) > 1  # envs finish at different steps


def test_pick_equals_place_still_lifts_and_places(run):
    _, _, traj, p = run
    e = 5
    assert p.bounds[e, SEG["carry"]] == p.bounds[e, SEG["lower"]]  # no carry
    hold = traj.holding[e]
    assert traj.tip[e, hold, 2].max() > CFG.lift_height - 5e-3  # the servo rounds the up-down corner off
    assert np.abs(traj.tip[e, hold, :2] - traj.tip[e, 0, :2]).max() < 1e-4


def test_longer_moves_take_more_steps():
    dists = np.array([0.0, 0.05, 0.2, 0.4, 0.8, 1.2])
    g = Gripper(CFG, len(dists))
    pick = jnp.full((len(dists), 2), -0.6)
    steps = np.asarray(g.plan(pick, pick + jnp.array([[d, 0.0] for d in dists]), 0.01).num_steps)
    assert np.all(np.diff(steps) > 0)
    # the carry is the distance over the loaded speed, in whole control steps
    carry = np.diff(steps) / (np.diff(dists) / (CFG.loaded_speed * CFG.control_dt))
    assert np.all(np.abs(carry - 1.0) < 0.2)
    # direction does not matter
    d = 0.4 / math.sqrt(2.0)
    s2 = np.asarray(g.plan(pick, pick + jnp.array([[d, d]] * len(dists)), 0.01).num_steps)
    assert np.all(s2 == steps[3])


def test_longest_move_fits():
    g = Gripper(CFG, 4)
    corner = jnp.array([[-W, -W], [-W, -W], [-W, W], [-1.0, -1.0]])  # the last one is clamped to the corner
    gz = jnp.array([0.0, CFG.max_grasp_z, 0.03, 0.0])
    traj = g.trajectory(corner, -corner, gz)
    assert int(traj.num_steps.max()) < CFG.max_steps
    assert int(traj.num_steps.max()) <= longest_primitive_steps(CFG)
    assert int(traj.num_steps[0]) == int(traj.num_steps[3])
    assert float(jnp.abs(traj.tip[..., :2]).max()) <= W + 1e-3  # never outside the workspace
    assert float(jnp.abs(traj.tip[:, -1, 2] - CFG.retreat_height).max()) < 1e-3
    with pytest.raises(ConfigError, match="max_steps"):
        GripperConfig(max_steps=longest_primitive_steps(CFG))


def test_jit_matches_eager(run):
    g, (pick, place, gz), traj, _ = run
    eager = g.trajectory(pick, place, gz)
    np.testing.assert_array_equal(np.asarray(eager.tip), traj.tip)
    np.testing.assert_array_equal(np.asarray(eager.holding), traj.holding)


def test_threaded_c_rollout_is_identical(run):
    _, actions, traj, _ = run
    threaded = Gripper(dataclasses.replace(CFG, threads=2), 6)
    assert threaded._pool.nthread == 2
    np.testing.assert_array_equal(np.asarray(threaded.trajectory(*actions).tip), traj.tip)


def test_finger_boxes_match_the_mjcf(run):
    g, _, traj, _ = run
    m, d = g.model, mujoco.MjData(g.model)
    d.qpos[:] = [0.1, -0.2, 0.03, 0.012, 0.009]  # asymmetric fingers on purpose
    mujoco.mj_kinematics(m, d)
    tip = jnp.array([[0.1 + 0.5 * (0.009 - 0.012), -0.2, 0.03]])
    gap = jnp.array([0.021])
    boxes = np.asarray(g.finger_boxes(tip, gap))[0]
    for i, name in enumerate(("finger_left", "finger_right")):
        np.testing.assert_allclose(boxes[i], d.geom_xpos[m.geom(name).id], atol=1e-6)
        np.testing.assert_allclose(g.finger_half_extents, m.geom_size[m.geom(name).id], atol=1e-7)
    # inner faces are `gap` apart, the tip is the jaw's bottom centre
    h = g.finger_half_extents
    assert boxes[1, 0] - boxes[0, 0] - 2 * h[0] == pytest.approx(0.021, abs=1e-6)
    assert boxes[0, 2] - h[2] == pytest.approx(0.03, abs=1e-6)
    centres, half = g.draw_boxes(jnp.asarray(traj.tip), jnp.asarray(traj.gap))
    assert centres.shape == (6, CFG.max_steps, 4, 3) and half.shape == (4, 3)
    assert np.all(np.asarray(centres)[..., 2:, 2] > np.asarray(centres)[..., :2, 2])  # palm/column above fingers


def test_grasp_height_and_inputs():
    g = Gripper(CFG, 2)
    np.testing.assert_allclose(
        g.grasp_height(jnp.array([0.001, 0.02, 0.5])), [0.0, 0.02 - CFG.grasp_depth, CFG.max_grasp_z], atol=1e-7
    )
    with pytest.raises(ValueError, match="pick_xy"):
        g.trajectory(jnp.zeros((3, 2)), jnp.zeros((2, 2)), 0.0)
    with pytest.raises(ValueError, match="grasp_z"):
        g.trajectory(jnp.zeros((2, 2)), jnp.zeros((2, 2)), jnp.zeros(3))


@pytest.mark.parametrize(
    "values, key",
    [
        ({"loaded_speed": 0.0}, "loaded_speed"),
        ({"control_dt": -0.01}, "control_dt"),
        ({"closed_gap": 0.05}, "closed_gap"),
        ({"close_steps": 0}, "close_steps"),
        ({"place_height": 0.07}, "lift_height"),
        ({"retreat_height": 0.01}, "retreat_height"),
        ({"max_grasp_z": -0.1}, "max_grasp_z"),
        ({"max_steps": 100}, "max_steps"),
        ({"backend": "cuda"}, "backend"),
        ({"lift_speed": 0.1}, "lift_speed"),
        ({"mj_substeps": 1.5}, "mj_substeps"),
    ],
)
def test_bad_config_names_the_key(values, key):
    with pytest.raises(ConfigError, match=key):
        from_dict(GripperConfig, values)


def test_model_dependent_config_errors():
    with pytest.raises(ConfigError, match="mj_substeps"):
        Gripper(GripperConfig(mj_substeps=2))  # too coarse for the 150 rad/s servos
    with pytest.raises(ConfigError, match="open_gap"):
        Gripper(GripperConfig(open_gap=0.06))  # wider than the jaw opens
