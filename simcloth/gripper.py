"""The gantry gripper and its pick-and-place primitive: waypoints -> servo targets -> simulated finger trajectory.

The gripper is the MuJoCo model ``assets/gripper.xml`` (x, y, z slides and two finger slides, position servos,
no contacts). Because the cloth is coupled one way (it is pushed by and attached to the fingers, never the
reverse), a whole primitive is planned and simulated up front and the cloth then follows the result:

1. :func:`plan` turns (pick, place, grasp height) into per-control-step servo targets and the holding/active
   flags, in pure JAX (batched over envs, no Python loops over envs or steps);
2. :meth:`Gripper.rollout` simulates the servos with MJX (``jax.vmap(mjx.step)`` under ``lax.scan``) or with
   C MuJoCo (``mujoco.rollout`` behind ``jax.pure_callback``); both give the same trajectory (within 1e-7 m
   measured; MJX runs in float32);
3. :meth:`Gripper.trajectory` returns the actual jaw pose per control step as a :class:`GripperTrajectory`.

Timeline: sample ``k`` is the jaw at time ``k * control_dt`` (a control-step boundary; the cloth interpolates
between consecutive samples) and sample 0 is the start pose, at rest. The primitive
starts with the jaw open and already above the pick point at the approach height -- the empty move from the
previous place point is not simulated, as the cloth does not feel it. Segments, in order: descend to the grasp
height, close, dwell, lift, carry to above the place point, lower to the place height, dwell, open, dwell, retreat
up; then the gripper holds still until the last sample. Each move's duration is its distance over its speed
limit, rounded up to whole control steps, so envs finish at different steps. The servos trail a moving target by
~3.5 mm at 0.3 m/s and settle within two control steps after a stop; the dwells let them settle before the
fingers close or open.
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
from pathlib import Path
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from clothwm.config import check

ASSET_PATH = Path(__file__).resolve().parent / "assets" / "gripper.xml"

# Segments of the primitive, in order; GripperPlan.bounds[..., i] is the sample where segment i starts.
SEGMENTS = ("descend", "close", "grip_dwell", "lift", "carry", "lower", "place_dwell", "open", "open_dwell", "retreat")
_LIFT, _OPEN, _RETREAT = SEGMENTS.index("lift"), SEGMENTS.index("open"), SEGMENTS.index("retreat")

_ENVS_PER_THREAD = 16  # C rollouts: smallest batch share that makes an extra thread worth it
# A move's step count is ceil(distance / per-step travel - _STEP_TOL): float noise must not add a step.
_STEP_TOL = 1e-3
_MAX_OMEGA_DT = 1.0  # largest servo w * timestep allowed (tracks well at 1.0; explicit stiffness fails near 2)


@dataclasses.dataclass(frozen=True)
class GripperConfig:
    """Pick-and-place primitive and servo simulation, SI units (metres, seconds).

    Heights are tip heights above the table (the tip is the bottom centre of the jaw). Speeds are caps on the
    tool's speed; a segment moves at the lowest cap that applies to it. At control_dt = 0.02 s the defaults are
    10 mm per control step loaded (the cloth substeps interpolate the jaw, 16 substeps = 0.6 mm each), 10 mm
    empty and 6 mm vertically. The benchmark (REFERENCE §1) moved 50-100 mm per control step; that drags a real
    towel at several m/s, so we move at robot-arm speeds, as fast as keeps the simulation cheap.
    """

    control_dt: float = 0.02  # s per control step (the cloth interpolates the jaw between steps)
    mj_substeps: int = 4  # MuJoCo steps per control step (5 ms: servo w * dt = 0.75)
    approach_height: float = 0.10  # start tip height, over the pick point (raised to the lift height if lower)
    grasp_depth: float = 0.003  # how far below the local cloth surface the tip goes (see Gripper.grasp_height)
    min_grasp_z: float = 0.0  # grasp heights are clamped to [min_grasp_z, max_grasp_z]
    max_grasp_z: float = 0.08
    lift_height: float = 0.06  # carry height (REFERENCE §1: 0.05-0.06 m) ...
    lift_clearance: float = 0.03  # ... but at least this far above the grasp height
    place_height: float = 0.02  # the jaw opens at this height above the place point
    retreat_height: float = 0.10  # and then rises to this height
    loaded_speed: float = 0.5  # m/s cap while holding cloth
    empty_speed: float = 0.5  # m/s cap while empty
    vertical_speed: float = 0.3  # m/s cap on any vertical move (descend, lift, lower, retreat)
    open_gap: float = 0.04  # jaw gap (between the fingers' inner faces) when open; <= the model's max opening
    closed_gap: float = 0.004  # jaw gap when closed on cloth (about one cloth thickness)
    close_steps: int = 5  # control steps the jaw takes to close
    open_steps: int = 5  # control steps the jaw takes to open
    dwell_steps: int = 2  # still steps after closing, before opening and after opening (servos settle)
    workspace_half_extent: float = 0.625  # pick/place x, y are clamped to +-this (the camera sees +-0.62 m)
    max_steps: int = 384  # T: samples per trajectory (static); must fit the longest primitive
    backend: Literal["auto", "mjx", "mujoco"] = "auto"  # auto: C MuJoCo on CPU, MJX on GPU
    threads: int = 0  # C MuJoCo rollout threads; 0 = auto (one per CPU core, at most one per 16 envs)

    def __post_init__(self):
        check(self.control_dt > 0, "control_dt", f"must be > 0, got {self.control_dt}")
        check(self.mj_substeps >= 1, "mj_substeps", f"must be >= 1, got {self.mj_substeps}")
        for key in ("loaded_speed", "empty_speed", "vertical_speed", "workspace_half_extent", "open_gap"):
            check(getattr(self, key) > 0, key, f"must be > 0, got {getattr(self, key)}")
        for key in ("grasp_depth", "min_grasp_z", "place_height", "closed_gap", "dwell_steps", "threads"):
            check(getattr(self, key) >= 0, key, f"must be >= 0, got {getattr(self, key)}")
        check(self.closed_gap < self.open_gap, "closed_gap",
              f"must be < open_gap ({self.open_gap}), got {self.closed_gap}")
        check(self.close_steps >= 1, "close_steps", f"must be >= 1, got {self.close_steps}")
        check(self.open_steps >= 1, "open_steps", f"must be >= 1, got {self.open_steps}")
        check(self.max_grasp_z >= self.min_grasp_z, "max_grasp_z",
              f"must be >= min_grasp_z ({self.min_grasp_z}), got {self.max_grasp_z}")
        check(self.lift_clearance > 0, "lift_clearance", f"must be > 0, got {self.lift_clearance}")
        check(self.lift_height > self.place_height, "lift_height",
              f"must be above place_height ({self.place_height}), got {self.lift_height}")
        check(self.lift_height > self.min_grasp_z, "lift_height",
              f"must be above min_grasp_z ({self.min_grasp_z}), got {self.lift_height}")
        check(self.approach_height > self.min_grasp_z, "approach_height",
              f"must be above min_grasp_z ({self.min_grasp_z}), got {self.approach_height}")
        check(self.retreat_height > self.place_height, "retreat_height",
              f"must be above place_height ({self.place_height}), got {self.retreat_height}")
        need = longest_primitive_steps(self) + 2  # + the final rest sample + one spare for float rounding
        check(self.max_steps >= need, "max_steps",
              f"{self.max_steps} samples cannot hold the longest primitive across the workspace; need >= {need}")

    @property
    def timestep(self) -> float:
        """The MuJoCo timestep."""
        return self.control_dt / self.mj_substeps


class GripperPlan(NamedTuple):
    """Servo targets and flags of one primitive per env (a pytree)."""

    targets: jax.Array  # (E, T, 5) float32 servo targets per sample: x, y, z (tip), left and right half-gap
    holding: jax.Array  # (E, T) bool, as in GripperTrajectory
    active: jax.Array  # (E, T) bool, as in GripperTrajectory
    num_steps: jax.Array  # (E,) int32
    bounds: jax.Array  # (E, len(SEGMENTS) + 1) int32 start sample of each segment, then the end (= num_steps)
    grasp_z: jax.Array  # (E,) float32 grasp height after clamping
    lift_z: jax.Array  # (E,) float32 carry height


class GripperTrajectory(NamedTuple):
    """The simulated jaw, per env and sample (a pytree); what the cloth follows."""

    tip: jax.Array  # (E, T, 3) float32 centre point between the fingertips (bottom of the jaw), world metres
    gap: jax.Array  # (E, T) float32 distance between the inner faces of the two fingers
    holding: jax.Array  # (E, T) bool: from the sample the jaw has closed until the sample it starts to open
    # (E, T) bool: True until the jaw has opened and dwelt, then False: the cloth settles while the open jaw
    # retreats above it (the cloth does not feel the retreat, and settling need not wait for it)
    active: jax.Array
    num_steps: jax.Array  # (E,) int32 samples until the jaw stops moving (the end of the retreat)


def _heights(cfg: GripperConfig, xp, grasp_z):
    """Clamped grasp height, carry height and start height for each env."""
    gz = xp.clip(grasp_z, cfg.min_grasp_z, cfg.max_grasp_z)
    lift = xp.maximum(cfg.lift_height, gz + cfg.lift_clearance)
    start = xp.maximum(cfg.approach_height, lift)
    return gz, lift, start


def _segment_steps(cfg: GripperConfig, xp, carry_dist, grasp_z):
    """Control steps of each segment, (..., len(SEGMENTS)); ``xp`` is numpy or jax.numpy."""
    gz, lift, start = _heights(cfg, xp, grasp_z)
    empty_v = min(cfg.empty_speed, cfg.vertical_speed) * cfg.control_dt  # metres per control step
    loaded_v = min(cfg.loaded_speed, cfg.vertical_speed) * cfg.control_dt
    carry_v = cfg.loaded_speed * cfg.control_dt

    def move(dist, per_step):
        return xp.maximum(xp.ceil(dist / per_step - _STEP_TOL), xp.zeros_like(gz))

    const = lambda n: xp.full_like(gz, float(n))  # noqa: E731
    return xp.stack([
        move(start - gz, empty_v),  # descend
        const(cfg.close_steps),  # close
        const(cfg.dwell_steps),  # grip_dwell
        move(lift - gz, loaded_v),  # lift
        move(carry_dist, carry_v),  # carry
        move(lift - cfg.place_height, loaded_v),  # lower
        const(cfg.dwell_steps),  # place_dwell
        const(cfg.open_steps),  # open
        const(cfg.dwell_steps),  # open_dwell
        move(cfg.retreat_height - cfg.place_height, empty_v),  # retreat
    ], axis=-1)


def longest_primitive_steps(cfg: GripperConfig) -> int:
    """Samples of the longest primitive: corner to opposite corner, worst grasp height (NumPy)."""
    lo, hi = cfg.min_grasp_z, cfg.max_grasp_z
    # Step counts are piecewise monotone in the grasp height with kinks where the lift/start heights switch;
    # a fine grid plus the kinks covers the maximum.
    kinks = [cfg.lift_height - cfg.lift_clearance, cfg.approach_height - cfg.lift_clearance]
    gz = np.clip(np.concatenate([np.linspace(lo, hi, 1025), kinks]), lo, hi)
    diag = 2.0 * math.sqrt(2.0) * cfg.workspace_half_extent
    steps = _segment_steps(cfg, np, np.full_like(gz, diag), gz)
    return int(steps.sum(-1).max())


def plan(cfg: GripperConfig, pick_xy, place_xy, grasp_z) -> GripperPlan:
    """Servo targets (E, T, 5) and flags for one pick-and-place per env; pure JAX, jit-able.

    ``pick_xy``, ``place_xy``: (E, 2) tip positions in world metres (clamped to the workspace); ``grasp_z``:
    (E,) tip height at the grasp (clamped to [min_grasp_z, max_grasp_z]).
    """
    w = cfg.workspace_half_extent
    pick = jnp.clip(jnp.asarray(pick_xy, jnp.float32), -w, w)
    place = jnp.clip(jnp.asarray(place_xy, jnp.float32), -w, w)
    gz_in = jnp.asarray(grasp_z, jnp.float32)
    gz, lift, start = _heights(cfg, jnp, gz_in)
    steps = _segment_steps(cfg, jnp, jnp.linalg.norm(place - pick, axis=-1), gz_in)  # (E, S)
    bounds = jnp.concatenate([jnp.zeros_like(steps[:, :1]), jnp.cumsum(steps, axis=-1)], axis=-1)

    # Waypoints at the segment bounds: (x, y, z, half-gap).
    ho, hc = 0.5 * cfg.open_gap, 0.5 * cfg.closed_gap

    def wp(xy, z, half):
        return jnp.concatenate([xy, z[:, None], jnp.full_like(z[:, None], half)], axis=-1)

    place_z = jnp.full_like(gz, cfg.place_height)
    grasped, placed = wp(pick, gz, hc), wp(place, place_z, hc)
    released = wp(place, place_z, ho)
    way = jnp.stack([
        wp(pick, start, ho), wp(pick, gz, ho), grasped, grasped, wp(pick, lift, hc), wp(place, lift, hc),
        placed, placed, released, released, wp(place, jnp.full_like(gz, cfg.retreat_height), ho),
    ], axis=1)  # (E, S + 1, 4)

    # Piecewise-linear in time: each segment contributes its fraction done times its displacement.
    k = jnp.arange(cfg.max_steps, dtype=jnp.float32)[None, :, None]  # (1, T, 1)
    frac = jnp.clip((k - bounds[:, None, :-1]) / jnp.maximum(steps[:, None, :], 1.0), 0.0, 1.0)  # (E, T, S)
    pose = way[:, :1] + jnp.einsum("ets,esd->etd", frac, jnp.diff(way, axis=1))  # (E, T, 4)
    targets = jnp.concatenate([pose, pose[..., 3:]], axis=-1)  # both fingers get the half-gap

    bounds = bounds.astype(jnp.int32)
    ks = jnp.arange(cfg.max_steps, dtype=jnp.int32)[None]
    holding = (ks >= bounds[:, _LIFT, None]) & (ks < bounds[:, _OPEN, None])
    num_steps = bounds[:, -1]
    active = ks < bounds[:, _RETREAT, None]
    return GripperPlan(targets, holding, active, num_steps, bounds, gz, lift)


def _cpu_count() -> int:
    """CPU cores this process may use (not the host's count on a shared or containerised machine)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _controls(targets: jax.Array, substeps: int) -> jax.Array:
    """Per-MuJoCo-step controls (..., (T-1) * substeps, 5): linear from sample k's targets to sample k+1's."""
    a = jnp.arange(1, substeps + 1, dtype=targets.dtype) / substeps
    lo, hi = targets[..., :-1, None, :], targets[..., 1:, None, :]
    ctrl = lo + a[:, None] * (hi - lo)
    return ctrl.reshape(*targets.shape[:-2], -1, targets.shape[-1])


class Gripper:
    """Batched gantry gripper: plans and simulates one pick-and-place per env.

    ``trajectory`` (and ``plan``, ``rollout``) are jit-able; the MuJoCo models are built once here.
    """

    def __init__(self, cfg: GripperConfig = GripperConfig(), num_envs: int = 1):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.cfg = cfg
        self.num_envs = int(num_envs)
        self.model = mujoco.MjModel.from_xml_path(str(ASSET_PATH))
        self.model.opt.timestep = cfg.timestep
        m = self.model
        self._check_model()
        self.finger_half_extents = m.geom_size[m.geom("finger_left").id].astype(np.float32).copy()
        self.max_opening = float(m.numeric("max_opening").data[0])
        # Boxes drawn in videos besides the fingers: palm and column, rigid with the tip.
        ids = [m.geom(n).id for n in ("palm", "column")]
        self._body_offsets = m.geom_pos[ids].astype(np.float32)
        self._body_half = m.geom_size[ids].astype(np.float32)
        backend = cfg.backend
        if backend == "auto":
            backend = "mujoco" if jax.default_backend() == "cpu" else "mjx"
        self.backend = backend
        if backend == "mjx":
            from mujoco import mjx  # imported lazily: MJX pulls in more than the C path needs

            self._mjx = mjx
            self._mjx_model = mjx.put_model(m, impl="jax")
            self._mjx_data = mjx.make_data(m, impl="jax")
        else:
            from mujoco import rollout as mj_rollout

            # Auto: a pool only pays off with enough envs per thread (measured: 8 envs on 2 threads ran slower
            # than on the calling thread, 64 ran up to 2.4x faster).
            threads = cfg.threads or min(_cpu_count(), self.num_envs // _ENVS_PER_THREAD)
            threads = threads if threads > 1 else 0  # 0: run on the calling thread, no pool
            self._pool = mj_rollout.Rollout(nthread=threads)
            self._datas = [mujoco.MjData(m) for _ in range(max(threads, 1))]
            data = self._datas[0]
            spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
            self._state0 = np.zeros(mujoco.mj_stateSize(m, spec))
            mujoco.mj_getState(m, data, self._state0, spec)
            q0 = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_TIME)  # FULLPHYSICS = time, qpos, qvel, ...
            self._qpos_slice = slice(q0, q0 + m.nq)
            self._lock = threading.Lock()  # one set of MjData: async dispatch must not run two rollouts at once

    def _check_model(self) -> None:
        m, cfg = self.model, self.cfg
        if m.nq != 5 or m.nu != 5:
            raise ValueError(f"{ASSET_PATH.name} must have 5 joints and 5 actuators, has {m.nq} and {m.nu}")
        data = mujoco.MjData(m)
        mujoco.mj_forward(m, data)
        mass = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, data, mass)
        kp = m.actuator_gainprm[:, 0]
        omega = float(np.max(np.sqrt(kp / np.diag(mass)[m.actuator_trnid[:, 0]])))
        need = math.ceil(omega * cfg.control_dt / _MAX_OMEGA_DT - 1e-9)
        check(omega * cfg.timestep <= _MAX_OMEGA_DT + 1e-9, "mj_substeps",
              f"{cfg.mj_substeps} is too few for the {omega:.0f} rad/s servos at control_dt={cfg.control_dt}; "
              f"need >= {need}")
        max_open = float(m.numeric("max_opening").data[0])
        check(cfg.open_gap <= max_open + 1e-12, "open_gap",
              f"must be <= the jaw's max opening {max_open} m, got {cfg.open_gap}")

    # --- primitive ---------------------------------------------------------------------------------------

    def grasp_height(self, surface_z: jax.Array) -> jax.Array:
        """Tip height for grasping cloth whose top surface at the pick point is at ``surface_z``."""
        cfg = self.cfg
        return jnp.clip(jnp.asarray(surface_z, jnp.float32) - cfg.grasp_depth, cfg.min_grasp_z, cfg.max_grasp_z)

    def plan(self, pick_xy: jax.Array, place_xy: jax.Array, grasp_z: jax.Array) -> GripperPlan:
        """Servo targets and flags; see :func:`plan`. Inputs are checked against ``num_envs``."""
        pick_xy, place_xy, grasp_z = self._check_inputs(pick_xy, place_xy, grasp_z)
        return plan(self.cfg, pick_xy, place_xy, grasp_z)

    def trajectory(self, pick_xy: jax.Array, place_xy: jax.Array, grasp_z: jax.Array) -> GripperTrajectory:
        """Simulated jaw trajectory of one pick-and-place per env (jit-able).

        pick_xy, place_xy: (E, 2) world metres; grasp_z: (E,) or scalar tip height at the grasp.
        """
        p = self.plan(pick_xy, place_xy, grasp_z)
        q = self.rollout(p.targets)
        # The jaw's centre is the x slide plus half the fingers' asymmetry (they lag a little when x accelerates).
        tip = jnp.stack([q[..., 0] + 0.5 * (q[..., 4] - q[..., 3]), q[..., 1], q[..., 2]], axis=-1)
        gap = q[..., 3] + q[..., 4]
        return GripperTrajectory(tip, gap, p.holding, p.active, p.num_steps)

    def _check_inputs(self, pick_xy, place_xy, grasp_z):
        e = self.num_envs
        pick_xy, place_xy = jnp.asarray(pick_xy, jnp.float32), jnp.asarray(place_xy, jnp.float32)
        for name, a in (("pick_xy", pick_xy), ("place_xy", place_xy)):
            if a.shape != (e, 2):
                raise ValueError(f"{name} must have shape ({e}, 2) for num_envs={e}, got {a.shape}")
        grasp_z = jnp.asarray(grasp_z, jnp.float32)
        if grasp_z.shape not in ((), (e,)):
            raise ValueError(f"grasp_z must be a scalar or have shape ({e},), got {grasp_z.shape}")
        return pick_xy, place_xy, jnp.broadcast_to(grasp_z, (e,))

    # --- simulation --------------------------------------------------------------------------------------

    def rollout(self, targets: jax.Array) -> jax.Array:
        """Joint positions (E, T, 5) float32 per sample when the servos follow ``targets`` (E, T, 5).

        Sample 0 is the start pose at rest (= targets[:, 0]); between samples the controls ramp linearly.
        """
        targets = jnp.asarray(targets, jnp.float32)
        if targets.ndim != 3 or targets.shape[-1] != 5 or targets.shape[1] < 2:
            raise ValueError(f"targets must have shape (E, T >= 2, 5), got {targets.shape}")
        ctrl = _controls(targets, self.cfg.mj_substeps)
        if self.backend == "mjx":
            q = self._rollout_mjx(targets[:, 0], ctrl)
        else:
            q = self._rollout_c(targets[:, 0], ctrl)
        return jnp.concatenate([targets[:, :1], q], axis=1)

    def _rollout_mjx(self, qpos0: jax.Array, ctrl: jax.Array) -> jax.Array:
        mjx, m, s = self._mjx, self._mjx_model, self.cfg.mj_substeps
        e = qpos0.shape[0]
        data = jax.vmap(lambda q: self._mjx_data.replace(qpos=q))(qpos0)
        # (E, (T-1)*S, 5) -> (T-1, S, E, 5): scan over control steps, then over MuJoCo steps inside each.
        ctrl = ctrl.reshape(e, -1, s, 5).transpose(1, 2, 0, 3)
        step = jax.vmap(mjx.step, in_axes=(None, 0))

        def substep(d, c):
            return step(m, d.replace(ctrl=c)), None

        def control_step(d, cs):
            # Unrolling the few substeps lets XLA fuse across them: 20 % faster on an H100, same on CPU.
            # Unrolling the outer scan too cost minutes of compile for no further gain.
            d, _ = jax.lax.scan(substep, d, cs, unroll=True)
            return d, d.qpos

        _, qpos = jax.lax.scan(control_step, data, ctrl)
        return qpos.transpose(1, 0, 2)

    def _rollout_c(self, qpos0: jax.Array, ctrl: jax.Array) -> jax.Array:
        out = jax.ShapeDtypeStruct((qpos0.shape[0], ctrl.shape[1] // self.cfg.mj_substeps, 5), jnp.float32)
        return jax.pure_callback(self._rollout_host, out, qpos0, ctrl, vmap_method="sequential")

    def _rollout_host(self, qpos0: np.ndarray, ctrl: np.ndarray) -> np.ndarray:
        """C MuJoCo rollout on the host; float64 inside, float32 out."""
        s = self.cfg.mj_substeps
        init = np.tile(self._state0, (qpos0.shape[0], 1))
        init[:, self._qpos_slice] = np.asarray(qpos0, np.float64)
        data = self._datas if len(self._datas) > 1 else self._datas[0]
        with self._lock:
            state, _ = self._pool.rollout(self.model, data, init, np.asarray(ctrl, np.float64))
        return state[:, s - 1 :: s, self._qpos_slice].astype(np.float32)

    # --- geometry ----------------------------------------------------------------------------------------

    def finger_boxes(self, tip: jax.Array, gap: jax.Array) -> jax.Array:
        """Centres (..., 2, 3) of the left (-x) and right (+x) finger boxes; half-size ``finger_half_extents``."""
        h = self.finger_half_extents
        off = 0.5 * gap[..., None] + h[0]
        side = jnp.array([-1.0, 1.0], jnp.float32)[:, None] * jnp.array([1.0, 0.0, 0.0], jnp.float32)
        lift = jnp.array([0.0, 0.0, h[2]], jnp.float32)
        return tip[..., None, :] + off[..., None] * side + lift

    def draw_boxes(self, tip: jax.Array, gap: jax.Array) -> tuple[jax.Array, np.ndarray]:
        """Axis-aligned boxes for videos: centres (..., 4, 3) and half extents (4, 3).

        Left finger, right finger, palm, column. The bridge and saddle 0.8 m up are left out (they would hide
        the cloth from a top-down camera).
        """
        fingers = self.finger_boxes(tip, gap)
        rigid = tip[..., None, :] + jnp.asarray(self._body_offsets)
        half = np.concatenate([np.stack([self.finger_half_extents] * 2), self._body_half]).astype(np.float32)
        return jnp.concatenate([fingers, rigid], axis=-2), half
