"""simcloth speed: transitions/s, particle-substeps/s and rendered frames/s against num_envs.

Prints one JSON object per measurement (medians over repeats, after a warm-up that compiles Warp kernels and
the jitted step). Example:

    python benchmarks/sim.py --garments towel32 towel64 longsleeve --envs 1 4 --repeats 3

A transition is one pick-and-place (one ``env.step``) of one env, including its settle, rendering the 64x64
observation and the metrics. Actions are random picks on the cloth (the centre of a random particle) and random
places nearby, so every step moves cloth.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
import yaml

from clothwm.hugepages import reexec_with_huge_pages
import simcloth

GARMENTS = {
    "towel32": ("towel", {"resolution": 32}),
    "towel64": ("towel", {"resolution": 64}),
    "longsleeve": ("longsleeve", {}),
    "tiny": ("towel", {"resolution": 12}),
}


def device_name() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}" if d.platform != "cpu" else f"cpu:{platform.processor() or platform.machine()}"


def actions_on_cloth(env, state, key):
    """Pick the projection of a random particle, place up to 0.15 m away (normalised coords)."""
    e, n = env.num_envs, env.num_particles
    k1, k2 = jax.random.split(key)
    idx = jax.random.randint(k1, (e,), 0, n)
    pick = env.camera.point_to_uv(state.x[jnp.arange(e), idx])
    place = pick + jax.random.uniform(k2, (e, 2), minval=-0.25, maxval=0.25)
    return jnp.clip(jnp.concatenate([pick, place], -1), -0.69, 0.69)


def kernel_times(env, state, key) -> dict:
    """GPU time per Warp kernel (ms, summed over launches) of one more step, from Warp's CUDA activity timing."""
    import warp as wp

    wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    jax.block_until_ready(env.step(state, actions_on_cloth(env, state, key)).x)
    total = {}
    for r in wp.timing_end():
        total[r.name] = total.get(r.name, 0.0) + r.elapsed
    return {k: round(v, 2) for k, v in sorted(total.items(), key=lambda kv: -kv[1])[:15]}


def bench(name: str, num_envs: int, self_collision: bool, repeats: int, render_size: int, cloth: dict,
          timing: bool = False, overrides: dict | None = None) -> dict:
    kind, params = GARMENTS[name]
    env = simcloth.make_env(kind, num_envs=num_envs, garment_params=params,
                            cloth={"self_collision": self_collision, **cloth}, **(overrides or {}))
    key = jax.random.key(0)
    t = time.perf_counter()
    state = env.reset(key)
    jax.block_until_ready(state.x)
    reset_s = time.perf_counter() - t
    t = time.perf_counter()
    state = env.step(state, actions_on_cloth(env, state, key))  # warm-up: compiles the jitted step
    jax.block_until_ready(state.x)
    warmup_s = time.perf_counter() - t
    step_times, substeps = [], []
    for r in range(repeats):
        a = actions_on_cloth(env, state, jax.random.fold_in(key, r + 1))
        t = time.perf_counter()
        state = env.step(state, a)
        jax.block_until_ready(state.x)
        step_times.append(time.perf_counter() - t)
        substeps.append(int(np.asarray(state.info["sim_steps"]).sum()) * env.cfg.cloth.substeps)
    render = jax.jit(lambda s: env._render(s.x, s.params, render_size, 1)["rgb"])
    jax.block_until_ready(render(state))
    render_times = []
    for _ in range(max(3, repeats)):
        t = time.perf_counter()
        jax.block_until_ready(render(state))
        render_times.append(time.perf_counter() - t)
    step = statistics.median(step_times)
    extra = {"kernel_ms": kernel_times(env, state, jax.random.fold_in(key, repeats + 1))} if timing else {}
    return {
        "bench": "sim",
        "device": device_name(),
        "garment": name,
        "particles": env.num_particles,
        "num_envs": num_envs,
        "self_collision": self_collision,
        "solver": env.solver.mode,  # what cloth.solver (default "auto") chose here
        "substeps_per_control_step": env.cfg.cloth.substeps,
        "self_collision_every": env.cfg.cloth.self_collision_every,
        "transitions_per_s": num_envs / step,
        "median_step_s": step,
        "particle_substeps_per_s": statistics.median(s * env.num_particles / t for s, t in zip(substeps, step_times)),
        "control_steps_per_transition": statistics.median(substeps) / num_envs / env.cfg.cloth.substeps,
        "render_size": render_size,
        "frames_per_s": num_envs / statistics.median(render_times),
        "reset_s": reset_s,
        "first_step_s": warmup_s,
        "repeats": repeats,
        "overrides": {**{f"cloth.{k}": v for k, v in cloth.items()}, **(overrides or {})},
        **extra,
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--garments", nargs="+", default=["towel32"], choices=sorted(GARMENTS))
    p.add_argument("--envs", nargs="+", type=int, default=[1, 4])
    p.add_argument("--self-collision", nargs="+", default=["on", "off"], choices=["on", "off"])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--render-size", type=int, default=64)
    p.add_argument("--cloth", nargs="*", default=[], metavar="KEY=VALUE",
                   help="ClothConfig overrides, e.g. substeps=12 self_collision_every=2")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="EnvConfig overrides, dotted for sections, e.g. approach_margin=1.0 gripper.close_steps=3")
    p.add_argument("--kernel-timing", action="store_true", help="add GPU ms per Warp kernel of one more step")
    args = p.parse_args(argv)
    pairs = lambda items: {k: yaml.safe_load(v) for k, v in (item.split("=", 1) for item in items)}  # noqa: E731
    cloth, overrides = pairs(args.cloth), pairs(args.set)
    for g in args.garments:
        for sc in args.self_collision:
            for e in args.envs:
                print(json.dumps(bench(g, e, sc == "on", args.repeats, args.render_size, cloth,
                                       args.kernel_timing, overrides)), flush=True)


if __name__ == "__main__":
    reexec_with_huge_pages()  # as the command lines do (clothwm/hugepages.py)
    main()
