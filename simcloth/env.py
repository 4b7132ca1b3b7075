"""The batched cloth-flattening environment: ``make_env`` -> ``reset`` / ``step`` / ``render``.

``reset`` and ``step`` are pure functions of (state, action, key) that run under ``jax.jit``. The physics, the
renderer and the rasteriser are Warp code entered through Warp's JAX FFI (``warp.jax_callable``); the gripper's
trajectory is planned in JAX and simulated by MuJoCo (C or MJX, see :mod:`simcloth.gripper`).

One ``step`` = one pick-and-place per env: action (pick u, pick v, place u, place v) in [-1, 1] normalised image
coordinates of the observation camera (u = column, v = row). Out-of-range actions are clipped and flagged in
``state.info["clipped"]``; NaN/Inf actions raise ``ValueError``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
import warp as wp
from flax import struct

from clothwm.config import ConfigError, check, from_dict, to_dict
from simcloth import garments, metrics
from simcloth.camera import Camera, CameraConfig
from simcloth.cloth import ClothConfig, ClothSolver
from simcloth.gripper import Gripper, GripperConfig
from simcloth.raster import TopDownRaster
from simcloth.render import BOX_STRIDE, ClothRenderer, RenderConfig
from simcloth.topology import build_springs, particle_spacing, rest_geodesics


@dataclasses.dataclass(frozen=True)
class RandomizeConfig:
    """Per-env domain randomisation (uniform ranges; equal bounds switch a factor off)."""

    scale: tuple[float, float] = (1.0, 1.0)  # size factor of the whole garment
    mass: tuple[float, float] = (1.0, 1.0)  # factor on mass_per_area
    bend_compliance: tuple[float, float] = (1.0, 1.0)  # factor (log-uniform) on the bend compliance
    table_friction: tuple[float, float] = (0.75, 0.75)
    colors: bool = False  # random front/back colours (else the fixed ones below)
    light: bool = False  # random light direction and intensity
    front_color: tuple[float, float, float] = (0.86, 0.38, 0.22)
    back_color: tuple[float, float, float] = (0.22, 0.42, 0.80)

    def __post_init__(self):
        for key in ("scale", "mass", "bend_compliance"):
            lo, hi = getattr(self, key)
            check(0 < lo <= hi, key, f"needs 0 < low <= high, got {(lo, hi)}")
        lo, hi = self.table_friction
        check(0 <= lo <= hi, "table_friction", f"needs 0 <= low <= high, got {(lo, hi)}")


@dataclasses.dataclass(frozen=True)
class CrumpleConfig:
    """REFERENCE §1's initial state: lift one random particle, hold, release, settle, re-centre."""

    lift_height: tuple[float, float] = (0.5, 1.0)  # m, uniform
    lift_speed: float = 1.0  # m/s
    hold_time: float = 0.5  # s held at the top before release
    placement_radius: float = 0.05  # m: the re-centred cloth's centroid lands uniformly within this disk
    rotate: bool = True  # random rotation about z after settling (also applied to flat starts)

    def __post_init__(self):
        lo, hi = self.lift_height
        check(0 < lo <= hi, "lift_height", f"needs 0 < low <= high, got {(lo, hi)}")
        check(self.lift_speed > 0, "lift_speed", "must be > 0")
        check(self.hold_time >= 0, "hold_time", "must be >= 0")
        check(self.placement_radius >= 0, "placement_radius", "must be >= 0")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    garment: str = "towel"
    garment_params: dict[str, float] = dataclasses.field(default_factory=dict)  # overrides of the defaults
    num_envs: int = 1
    init: Literal["crumpled", "flat"] = "crumpled"
    image_size: int = 64
    obs_supersample: int = 2  # colour rays per pixel side for observations (depth/mask use the centre ray)
    coverage_resolution: int = 400  # cells per side of the top-down metric raster ...
    coverage_half_extent: float = 0.8  # ... over this half-width of the table (m): 4 mm cells by default
    # The cloth is simulated from the descent's last control step that ends with the jaw more than this (m) plus
    # the collision distance above every particle within the fingers' reach: before it the jaw cannot touch the
    # cloth (ClothEnv._skip_approach). Set it >= the gripper's approach_height to simulate the whole descent.
    approach_margin: float = 0.01
    camera: CameraConfig = CameraConfig()
    cloth: ClothConfig = ClothConfig()
    gripper: GripperConfig = GripperConfig()
    render: RenderConfig = RenderConfig()
    randomize: RandomizeConfig = RandomizeConfig()
    crumple: CrumpleConfig = CrumpleConfig()

    def __post_init__(self):
        check(self.garment in garments.KINDS, "garment", f"{self.garment!r} is not one of {list(garments.KINDS)}")
        check(self.num_envs >= 1, "num_envs", "must be >= 1")
        check(self.image_size >= 8, "image_size", "must be >= 8")
        check(self.obs_supersample >= 1, "obs_supersample", "must be >= 1")
        check(self.coverage_resolution >= 16, "coverage_resolution", "must be >= 16")
        check(self.coverage_half_extent > 0, "coverage_half_extent", "must be > 0")
        check(self.approach_margin >= 0, "approach_margin", "must be >= 0")


def env_config(garment: str = "towel", num_envs: int = 1, init: str = "crumpled", **overrides) -> EnvConfig:
    """Config from keyword overrides; nested sections as dicts (``cloth={"substeps": 8}``) or dotted names."""
    data = to_dict(EnvConfig())
    data.update(garment=garment, num_envs=num_envs, init=init)
    for key, value in overrides.items():
        path = key.replace("__", ".").split(".")
        node = data
        for p in path[:-1]:
            if not isinstance(node.get(p), dict):
                raise ConfigError(f"{key}: {p} is not a config section")
            node = node[p]
        if isinstance(value, dict) and isinstance(node.get(path[-1]), dict) and path[-1] != "garment_params":
            node[path[-1]] = {**node[path[-1]], **value}
        elif dataclasses.is_dataclass(value):
            node[path[-1]] = to_dict(value)
        else:
            if path[-1] not in node:
                raise ConfigError(f"{key}: unknown key")
            node[path[-1]] = value
    return from_dict(EnvConfig, data)


@struct.dataclass
class State:
    """Batched env state (a pytree). Leading dimension of every array: env."""

    x: jax.Array  # (E, N, 3) particle positions, m
    v: jax.Array  # (E, N, 3) particle velocities, m/s
    params: dict[str, jax.Array]  # per-env physical and visual parameters
    obs: dict[str, jax.Array]  # rgb (E,H,W,3) uint8, depth (E,H,W) float32 m, mask (E,H,W) uint8
    goal: dict[str, jax.Array]  # rgb, mask of the flat cloth in its canonical pose
    metrics: dict[str, jax.Array]  # coverage, nc, ni, iou, keypoints_visible, success, reward
    info: dict[str, jax.Array]  # step, clipped, grasped, sim_steps, gripper tip/gap
    flat_coverage: jax.Array  # (E,) m²
    initial_coverage: jax.Array  # (E,) m²


class ClothEnv:
    """E cloths of one garment topology on one table, each with its own gripper."""

    def __init__(self, cfg: EnvConfig):
        self.cfg = cfg
        e = cfg.num_envs
        self.num_envs = e
        params = {**garments.default_params(cfg.garment), **cfg.garment_params}
        if "layer_gap" in params and "layer_gap" not in cfg.garment_params:
            # the layers rest one collision thickness (= the particle spacing) apart, so contacts and springs agree
            params["layer_gap"] = params["spacing"]
        self.mesh = garments.make_garment(cfg.garment, params)
        self.num_particles = n = self.mesh.num_particles
        self.is_towel = cfg.garment in ("towel", "rect")
        self.camera = Camera(cfg.camera)
        self.gripper = Gripper(cfg.gripper, num_envs=e)
        springs = build_springs(self.mesh.vertices, self.mesh.triangles)
        geo = rest_geodesics(self.mesh.vertices, self.mesh.triangles, flat_single_layer=self.is_towel)
        # Grasp box: between the open fingers' inner faces, the fingers' width, the fingers' height about the
        # tip -- but never narrower than a particle spacing, so a coarse mesh can still be pinched.
        fh = self.gripper.finger_half_extents
        spacing = particle_spacing(springs)
        # Vertically only the top layer is pinched: particles within 0.75 cloth thicknesses of the tip.
        thickness = cfg.cloth.thickness if cfg.cloth.thickness > 0 else spacing
        grasp_half = np.array([max(0.5 * cfg.gripper.open_gap, 0.75 * spacing), max(fh[1], 0.75 * spacing),
                               0.75 * thickness], np.float32)
        self.solver = ClothSolver(self.mesh.vertices, springs, e, cfg.cloth, cfg.gripper.control_dt, fh,
                                  grasp_half, geo)
        self.thickness = self.solver.thickness
        self.renderer = ClothRenderer(self.mesh.triangles, e, n, max_boxes=4, cfg=cfg.render,
                                      rest_positions=self.mesh.vertices)
        self.raster = TopDownRaster(self.mesh.triangles, e, n, half_extent=cfg.coverage_half_extent,
                                    resolution=cfg.coverage_resolution)
        kp_names = [k for k in self.mesh.keypoints if (k.startswith("corner") or not self.is_towel)]
        self.keypoint_names = tuple(kp_names)
        self.keypoint_index = np.array([self.mesh.keypoints[k] for k in kp_names], np.int32)
        self._frozen = wp.zeros(e, dtype=wp.int32)
        self._build_ffi()
        self._step_jit = jax.jit(self._step_and_path)  # the jaw's path too, for step_with_frames
        self._reset_jit = jax.jit(self._reset)
        self._render_frame_jit = jax.jit(
            lambda params, x, boxes, size, ss: self._render(x, params, size, ss, boxes)["rgb"], static_argnums=(3, 4))

    # --- Warp entry points (called by JAX through the FFI) ----------------------------------------------

    def _build_ffi(self):
        solver, renderer, raster = self.solver, self.renderer, self.raster

        def simulate(
            x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3),
            scale: wp.array(dtype=float), inv_mass: wp.array(dtype=float), stretch_alpha: wp.array(dtype=float),
            bend_alpha: wp.array(dtype=float), table_mu: wp.array(dtype=float), self_mu: wp.array(dtype=float),
            tip: wp.array2d(dtype=wp.vec3), gap: wp.array2d(dtype=float), hold: wp.array2d(dtype=wp.int32),
            active: wp.array2d(dtype=wp.int32), attach_index: wp.array(dtype=wp.int32),
            fingers_on: wp.array(dtype=wp.int32),
            x_out: wp.array(dtype=wp.vec3), v_out: wp.array(dtype=wp.vec3), steps: wp.array(dtype=wp.int32),
            grasped: wp.array(dtype=wp.int32),
        ):
            wp.copy(x_out, x)
            wp.copy(v_out, v)
            self._frozen.zero_()
            params = dict(scale=scale, inv_mass=inv_mass, stretch_alpha=stretch_alpha, bend_alpha=bend_alpha,
                          table_mu=table_mu, self_mu=self_mu)
            hook = self._on_step
            solver.simulate(x_out, v_out, params, tip, gap, hold, active, attach_index, fingers_on, self._frozen,
                            steps, grasped, on_step=None if hook is None else (lambda k: hook(k, x_out)))

        def render(
            x: wp.array(dtype=wp.vec3), front: wp.array(dtype=wp.vec3), back: wp.array(dtype=wp.vec3),
            light: wp.array(dtype=wp.vec4), boxes: wp.array3d(dtype=float), size: int, box_count: int,
            supersample: int,
            rgb: wp.array4d(dtype=wp.uint8), depth: wp.array3d(dtype=float), mask: wp.array3d(dtype=wp.uint8),
        ):
            renderer.render(x, self.camera, size, front, back, light, rgb, depth, mask,
                            boxes=boxes if box_count > 0 else None, box_count=box_count, supersample=supersample)

        def rasterize(
            x: wp.array(dtype=wp.vec3), occupancy: wp.array3d(dtype=wp.uint8), height: wp.array3d(dtype=float)
        ):
            raster.rasterize(x, occupancy, height)

        self._on_step = None
        # No CUDA graph capture: the solver reads back per-env "settled" flags every control step, which may not
        # happen inside a captured graph.
        none = wp.JaxCallableGraphMode.NONE
        self._sim_ffi = wp.jax_callable(simulate, num_outputs=4, graph_mode=none)
        self._render_ffi = wp.jax_callable(render, num_outputs=3, graph_mode=none)
        self._raster_ffi = wp.jax_callable(rasterize, num_outputs=2, graph_mode=none)

    def _simulate(self, state_x, state_v, params, traj, attach_index, fingers_on):
        e, n = self.num_envs, self.num_particles
        x_out, v_out, steps, grasped = self._sim_ffi(
            state_x.reshape(e * n, 3), state_v.reshape(e * n, 3),
            params["scale"], params["inv_mass"], params["stretch_alpha"], params["bend_alpha"],
            params["table_mu"], params["self_mu"],
            traj["tip"].astype(jnp.float32), traj["gap"].astype(jnp.float32),
            traj["holding"].astype(jnp.int32), traj["active"].astype(jnp.int32),
            attach_index.astype(jnp.int32), fingers_on.astype(jnp.int32),
            output_dims={"x_out": e * n, "v_out": e * n, "steps": e, "grasped": e},
        )
        return x_out.reshape(e, n, 3), v_out.reshape(e, n, 3), steps, grasped

    def _render(self, x, params, size: int, supersample: int, boxes=None):
        e, n = self.num_envs, self.num_particles
        box_count = 0 if boxes is None else boxes.shape[1]
        if boxes is None:
            boxes = jnp.zeros((e, 1, BOX_STRIDE), jnp.float32)
        rgb, depth, mask = self._render_ffi(
            x.reshape(e * n, 3), params["front_color"], params["back_color"], params["light"], boxes,
            size, box_count, supersample,
            output_dims={"rgb": (e, size, size, 3), "depth": (e, size, size), "mask": (e, size, size)},
        )
        return {"rgb": rgb, "depth": depth, "mask": mask}

    def _rasterize(self, x):
        e, n, r = self.num_envs, self.num_particles, self.cfg.coverage_resolution
        occ, height = self._raster_ffi(x.reshape(e * n, 3), output_dims={"occupancy": (e, r, r), "height": (e, r, r)})
        return occ, height

    # --- building blocks -----------------------------------------------------------------------------

    def _sample_params(self, key):
        """Physical and visual parameters of one env from its own key (vmapped over envs)."""
        cfg = self.cfg.randomize
        ks = jax.random.split(key, 7)
        u = lambda k, lo, hi: jax.random.uniform(k, (), minval=lo, maxval=hi)
        scale = u(ks[0], *cfg.scale)
        mass = self.cfg.cloth.mass_per_area * u(ks[1], *cfg.mass) * self.mesh.area() * scale**2
        bend = self.cfg.cloth.bend_compliance * jnp.exp(u(ks[2], *np.log(cfg.bend_compliance)))
        if cfg.colors:
            hsv = jax.random.uniform(ks[3], (2, 3), minval=jnp.array([0.0, 0.3, 0.5]), maxval=jnp.array([1.0, 0.9, 0.95]))
            hsv = hsv.at[1, 0].set(jnp.mod(hsv[0, 0] + 0.5, 1.0))  # back hue opposite the front's
            front, back = _hsv_to_rgb(hsv[0]), _hsv_to_rgb(hsv[1])
        else:
            front, back = jnp.asarray(cfg.front_color), jnp.asarray(cfg.back_color)
        if cfg.light:
            d = jnp.concatenate([jax.random.uniform(ks[4], (2,), minval=-0.6, maxval=0.6), jnp.ones((1,))])
            light = jnp.concatenate([d / jnp.linalg.norm(d), u(ks[5], 0.45, 0.85)[None]])
        else:
            light = jnp.asarray(self.cfg.render.default_light())
        f32 = lambda a: jnp.asarray(a, jnp.float32)
        return {
            "scale": f32(scale),
            "inv_mass": f32(self.num_particles / mass),
            "stretch_alpha": f32(self.cfg.cloth.stretch_compliance),
            "bend_alpha": f32(bend),
            "table_mu": f32(u(ks[6], *cfg.table_friction)),
            "self_mu": f32(self.cfg.cloth.self_friction),
            "front_color": f32(front),
            "back_color": f32(back),
            "light": f32(light),
        }

    def flat_positions(self, params) -> jax.Array:
        """(E, N, 3) flat cloth in its canonical pose, resting on the table."""
        v = jnp.asarray(self.mesh.vertices)
        base = v * params["scale"][:, None, None]
        return base + jnp.array([0.0, 0.0, 0.5 * self.thickness]) * params["scale"][:, None, None]

    def _crumple_trajectory(self, key, x0, flat):
        """One env's lift-and-drop: a single particle is lifted, held, then let go (no fingers)."""
        cfg, dt = self.cfg.crumple, self.cfg.gripper.control_dt
        lift_steps = int(math.ceil(cfg.lift_height[1] / (cfg.lift_speed * dt)))
        t = lift_steps + int(round(cfg.hold_time / dt)) + 2
        k1, k2 = jax.random.split(key)
        idx = jax.random.randint(k1, (), 0, self.num_particles)
        height = jax.random.uniform(k2, (), minval=cfg.lift_height[0], maxval=cfg.lift_height[1])
        # the particle is attached at step 1 (offset 0), then rises
        rise = jnp.minimum(jnp.maximum(jnp.arange(t, dtype=jnp.float32) - 1.0, 0.0) * cfg.lift_speed * dt, height)
        tip = x0[idx] + jnp.stack([jnp.zeros_like(rise), jnp.zeros_like(rise), rise], -1)
        steps = jnp.arange(t)
        holding = (steps >= 1) & (steps < t - 1) & ~flat
        traj = {"tip": tip, "gap": jnp.zeros((t,)), "holding": holding, "active": holding}
        return traj, jnp.where(flat, -1, idx)

    def _place(self, key, x):
        """One env's random rotation about z and placement of the centroid (REFERENCE §1: re-centre)."""
        cfg = self.cfg.crumple
        k1, k2, k3 = jax.random.split(key, 3)
        theta = jax.random.uniform(k1, (), maxval=2 * jnp.pi) if cfg.rotate else 0.0
        r = cfg.placement_radius * jnp.sqrt(jax.random.uniform(k2, ()))
        phi = jax.random.uniform(k3, (), maxval=2 * jnp.pi)
        c = x[:, :2].mean(axis=0)
        rot = jnp.array([[jnp.cos(theta), -jnp.sin(theta)], [jnp.sin(theta), jnp.cos(theta)]])
        xy = (x[:, :2] - c) @ rot.T + r * jnp.array([jnp.cos(phi), jnp.sin(phi)])
        return jnp.concatenate([xy, x[:, 2:]], -1)

    def _metrics(self, x, params, flat_coverage, initial_coverage):
        occ, height = self._rasterize(x)
        flat = self.flat_positions(params)
        fit_xy = metrics.fit_flat(jnp.asarray(self.mesh.vertices[:, :2]), x[..., :2], params["scale"])
        fit = jnp.concatenate([fit_xy, flat[..., 2:]], -1)
        fit_occ, _ = self._rasterize(fit)
        kp = x[:, self.keypoint_index]
        return metrics.flattening_metrics(
            occ, height, fit_occ, kp, self.raster.cell_area, self.raster.half_extent, flat_coverage,
            initial_coverage, self.thickness * params["scale"], self.is_towel,
        )

    def _observe(self, x, params):
        return self._render(x, params, self.cfg.image_size, self.cfg.obs_supersample)

    # --- public API ------------------------------------------------------------------------------------

    def reset(self, key: jax.Array, flat: jax.Array | None = None) -> State:
        """New episode per env: flat, or crumpled by lift-and-drop; ``flat`` (E,) bool overrides ``init``.

        ``key`` is one key (split into one per env) or an (E,) array of per-env keys; env e's episode depends
        only on its own key, so a batch equals its envs reset one by one.
        """
        keys = jnp.asarray(key)
        if not jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key):
            keys = jax.random.wrap_key_data(keys.astype(jnp.uint32))  # legacy uint32 keys
        if keys.shape == ():
            keys = jax.random.split(keys, self.num_envs)
        if keys.shape != (self.num_envs,):
            raise ValueError(f"key must be one key or {self.num_envs} keys, got shape {keys.shape}")
        if flat is None:
            flat = jnp.full((self.num_envs,), self.cfg.init == "flat")
        # Block: the Warp callbacks hold the GIL-bound host thread anyway, and an unfinished callback at
        # interpreter exit would deadlock XLA's thread-pool shutdown.
        return jax.block_until_ready(self._reset_jit(keys, jnp.asarray(flat, bool)))

    def _reset(self, keys, flat):
        e = self.num_envs
        sub = jax.vmap(lambda k: jax.random.split(k, 3))(keys)
        params = jax.vmap(self._sample_params)(sub[:, 0])
        x0 = self.flat_positions(params)
        traj, attach = jax.vmap(self._crumple_trajectory)(sub[:, 1], x0, flat)
        x, v, steps, _ = self._simulate(x0, jnp.zeros_like(x0), params, traj, attach, jnp.zeros((e,), jnp.int32))
        x = jax.vmap(self._place)(sub[:, 2], x)
        goal = self._observe(x0, params)
        occ0, _ = self._rasterize(x0)
        flat_cov = occ0.astype(bool).sum(axis=(1, 2)).astype(jnp.float32) * self.raster.cell_area
        m = self._metrics(x, params, flat_cov, jnp.zeros((e,)))
        init_cov = m["coverage"]
        m = self._metrics(x, params, flat_cov, init_cov)
        m["reward"] = jnp.zeros((e,), jnp.float32)
        tip0 = jnp.zeros((e, 3)).at[:, 2].set(self.cfg.gripper.retreat_height)
        info = {
            "step": jnp.zeros((e,), jnp.int32),
            "clipped": jnp.zeros((e,), bool),
            "grasped": jnp.zeros((e,), jnp.int32),
            "sim_steps": steps,
            "gripper_tip": tip0.astype(jnp.float32),
            "gripper_gap": jnp.full((e,), self.cfg.gripper.open_gap, jnp.float32),
        }
        return State(x=x, v=jnp.zeros_like(x), params=params, obs=self._observe(x, params),
                     goal={"rgb": goal["rgb"], "mask": goal["mask"]}, metrics=m, info=info,
                     flat_coverage=flat_cov, initial_coverage=init_cov)

    def step(self, state: State, actions: jax.Array) -> State:
        """One pick-and-place per env; ``actions`` (E, 4) in [-1, 1] (clipped and flagged when outside)."""
        actions = self._shaped(actions)
        if not isinstance(actions, jax.core.Tracer):
            check_actions(np.asarray(actions))
            return jax.block_until_ready(self._step_jit(state, actions)[0])
        jax.debug.callback(check_actions, actions)
        return self._step(state, actions)

    def _shaped(self, actions):
        actions = jnp.asarray(actions, jnp.float32)
        if actions.shape != (self.num_envs, 4):
            raise ValueError(f"actions must have shape ({self.num_envs}, 4), got {actions.shape}")
        return actions

    def _plan(self, state, actions):
        finite = jnp.all(jnp.isfinite(actions), axis=1, keepdims=True)
        safe = jnp.where(finite, actions, 0.0)  # never let a NaN reach the cloth
        clipped = jnp.any(jnp.abs(safe) > 1.0, axis=1)
        a = jnp.clip(safe, -1.0, 1.0)
        pick = self.camera.uv_to_table(a[:, :2])[:, :2]
        place = self.camera.uv_to_table(a[:, 2:])[:, :2]
        surface = self.surface_height(state.x, pick, state.params["scale"])
        traj = self.gripper.trajectory(pick, place, self.gripper.grasp_height(surface))
        return a, clipped, self._skip_approach(traj, state.x, state.params["scale"])

    def _skip_approach(self, traj, x, scale):
        """``traj`` without the leading samples in which the descending jaw is still clear of the cloth.

        A control step k moves the jaw from sample k-1 to sample k. While sample k is higher than every particle
        within reach of the fingers (their boxes at the descent's start, widened by the collision distance and
        ``approach_margin``) by that distance plus the margin, the step cannot touch the cloth, and simulating it
        would only spend time. The shifted trajectory starts at the last such sample; its tail repeats the final
        sample, where the jaw rests. Only the leading run is cut: the jaw descends straight down over the pick.
        """
        reach = self.thickness * scale + self.cfg.approach_margin  # (E,)
        boxes = self.gripper.finger_boxes(traj.tip[:, 0], traj.gap[:, 0])  # (E, 2, 3) at the start, over the pick
        d = jnp.abs(x[:, None, :, :2] - boxes[:, :, None, :2])  # (E, 2, N, 2)
        near = jnp.all(d <= self.gripper.finger_half_extents[:2] + reach[:, None, None, None], axis=-1).any(1)
        top = jnp.max(jnp.where(near, x[..., 2], 0.0), axis=-1)  # the table if nothing is near
        above = traj.tip[..., 2] > (top + reach)[:, None]  # (E, T)
        skip = jnp.maximum(jnp.cumprod(above, axis=1).sum(1) - 1, 0)  # (E,) samples to drop
        t = traj.tip.shape[1]
        idx = jnp.minimum(jnp.arange(t)[None] + skip[:, None], t - 1)  # (E, T)
        take = lambda a: jnp.take_along_axis(a, idx.reshape(idx.shape + (1,) * (a.ndim - 2)), axis=1)  # noqa: E731
        return traj._replace(tip=take(traj.tip), gap=take(traj.gap), holding=take(traj.holding),
                             active=take(traj.active), num_steps=traj.num_steps - skip)

    def _step(self, state: State, actions):
        return self._step_and_path(state, actions)[0]

    def _step_and_path(self, state: State, actions):
        """The new state and the jaw's path: tip (E, T, 3) and gap (E, T) per control step."""
        e = self.num_envs
        a, clipped, traj = self._plan(state, actions)
        tr = {"tip": traj.tip, "gap": traj.gap, "holding": traj.holding, "active": traj.active}
        x, v, steps, grasped = self._simulate(state.x, state.v, state.params, tr, jnp.full((e,), -1),
                                              jnp.ones((e,), jnp.int32))
        return self._finish(state, x, v, actions, clipped, steps, grasped, traj), (traj.tip, traj.gap)

    def _finish(self, state, x, v, actions, clipped, steps, grasped, traj):
        m = self._metrics(x, state.params, state.flat_coverage, state.initial_coverage)
        m["reward"] = metrics.reward(state.metrics["nc"], m["nc"], jnp.where(jnp.isfinite(actions), actions, 0.0))
        info = {
            "step": state.info["step"] + 1,
            "clipped": clipped,
            "grasped": grasped,
            "sim_steps": steps,
            "gripper_tip": traj.tip[:, -1],
            "gripper_gap": traj.gap[:, -1],
        }
        return state.replace(x=x, v=v, obs=self._observe(x, state.params), metrics=m, info=info)

    def surface_height(self, x, xy, scale):
        """Top cloth height (E,) near table points ``xy`` (E, 2): within the jaw's reach, else 0 (table)."""
        reach = 0.5 * self.cfg.gripper.open_gap
        d = jnp.linalg.norm(x[..., :2] - xy[:, None, :], axis=-1)
        z = jnp.where(d < reach, x[..., 2] + 0.5 * self.thickness * scale[:, None], 0.0)
        return z.max(axis=1)

    def render(self, state: State, size: int = 512, supersample: int = 2, gripper: bool = True) -> jax.Array:
        """(E, size, size, 3) uint8 frames at video resolution, with the gripper drawn."""
        boxes = self.gripper_boxes(state.info["gripper_tip"], state.info["gripper_gap"]) if gripper else None
        return self._render(state.x, state.params, size, supersample, boxes)["rgb"]

    def step_with_frames(self, state: State, actions, every: int = 2, envs=None) -> tuple[State, dict[str, np.ndarray]]:
        """``step`` that also records the cloth and jaw every ``every`` control steps, for videos.

        Returns the new state and ``positions`` (F, E', N, 3), ``tip`` (F, E', 3), ``gap`` (F, E') as NumPy arrays
        for the envs ``envs`` (default: all E). Not jit-able (it records from the host); envs that settled early
        keep their final pose.
        """
        actions = self._shaped(actions)
        check_actions(np.asarray(actions))
        frames: list[tuple[int, np.ndarray]] = []
        envs = np.arange(self.num_envs) if envs is None else np.asarray(envs, int)

        def record(k, x):
            if k % every == 0:
                frames.append((k, x.numpy().reshape(self.num_envs, self.num_particles, 3)[envs].copy()))

        self._on_step = record
        try:
            new, (tip, gap) = jax.block_until_ready(self._step_jit(state, actions))
        finally:
            self._on_step = None
        tip, gap = np.asarray(tip), np.asarray(gap)
        ks = np.minimum([k for k, _ in frames], tip.shape[1] - 1)
        return new, {
            "positions": np.stack([f for _, f in frames]),
            "tip": tip[envs][:, ks].transpose(1, 0, 2),
            "gap": gap[envs][:, ks].T,
        }

    def render_frame(self, params, positions, tip=None, gap=None, size: int = 512, supersample: int = 2):
        """Render given cloth ``positions`` (E, N, 3) (and the jaw at ``tip``/``gap``) with the env's colours."""
        boxes = None if tip is None else self.gripper_boxes(jnp.asarray(tip), jnp.asarray(gap))
        return self._render_frame_jit(params, jnp.asarray(positions, jnp.float32), boxes, size, supersample)

    def gripper_boxes(self, tip, gap):
        centres, half = self.gripper.draw_boxes(tip, gap)
        quat = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0], jnp.float32), centres.shape[:-1] + (4,))
        half = jnp.broadcast_to(jnp.asarray(half), centres.shape)
        return jnp.concatenate([centres, quat, half], -1).astype(jnp.float32)

    def set_state(self, state: State, positions) -> State:
        """A state with the cloth at stored particle ``positions`` (E, N, 3) at rest; metrics recomputed.

        The episode's flat and initial coverage stay those of ``state`` (use the state the recorded episode
        was reset to), so NC and NI mean the same as during recording.
        """
        x = jnp.asarray(positions, jnp.float32)
        if x.shape != state.x.shape:
            raise ValueError(f"positions must have shape {state.x.shape}, got {x.shape}")
        m = self._metrics(x, state.params, state.flat_coverage, state.initial_coverage)
        m["reward"] = jnp.zeros((self.num_envs,), jnp.float32)
        return state.replace(x=x, v=jnp.zeros_like(x), obs=self._observe(x, state.params), metrics=m)


def check_actions(actions) -> None:
    """Raise ValueError naming the envs whose action has a NaN or Inf."""
    a = np.asarray(actions)
    bad = ~np.all(np.isfinite(a), axis=-1)
    if bad.any():
        raise ValueError(f"action of env(s) {np.nonzero(bad)[0].tolist()} is not finite: {a[bad].tolist()}")


def _hsv_to_rgb(hsv):
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    k = jnp.mod(jnp.array([5.0, 3.0, 1.0]) + h[..., None] * 6.0, 6.0)
    return v[..., None] - v[..., None] * s[..., None] * jnp.clip(jnp.minimum(k, 4.0 - k), 0.0, 1.0)


def make_env(garment: str | None = None, num_envs: int | None = None, init: str | None = None,
             config: EnvConfig | None = None, **overrides: Any) -> ClothEnv:
    """Build a batched env. ``overrides`` set EnvConfig fields (nested sections as dicts or dotted keys).

    Without ``config`` the defaults are a crumpled towel in one env; with it, arguments left as None keep the
    config's values.
    """
    base = to_dict(config if config is not None else EnvConfig())
    given = {k: v for k, v in (("garment", garment), ("num_envs", num_envs), ("init", init)) if v is not None}
    if config is not None and not given and not overrides:
        return ClothEnv(config)
    data = {**base, **given}
    for key, value in overrides.items():  # a section given as a dict updates that section, not replaces it
        if isinstance(value, dict) and isinstance(data.get(key), dict) and key != "garment_params":
            value = {**data[key], **value}
        data[key] = value
    return ClothEnv(env_config(**data))
