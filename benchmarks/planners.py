"""Planner speed: ms per action of the full CEM (5000 x 100, horizon 1) through the full-size RSSM and TSSM, and
the wall time of a live evaluation (episodes x steps) per agent.

Prints one JSON object per measurement; compilation is timed separately. Models are freshly initialised (speed
does not depend on the weights).

    python benchmarks/planners.py --models rssm tssm                       # ms/action, 1 env
    python benchmarks/planners.py --models rssm --envs 40 --repeats 3      # one batched step for 40 envs
    python benchmarks/planners.py --live --episodes 40 --steps 20          # live eval wall time per agent
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from clothwm.hugepages import reexec_with_huge_pages  # noqa: E402
from planners.cem import CEMConfig  # noqa: E402
from planners.mpc import History, WorldModelPlanner  # noqa: E402
from worldmodel.config import load_config  # noqa: E402
from worldmodel.models import build_model  # noqa: E402
from worldmodel.synthetic import episodes  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "worldmodel"


def _device():
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '?')}"


def bench_plan(name: str, envs: int, cem: CEMConfig, observed: int, repeats: int, overrides=(),
               profile: str | None = None, warmup: int | None = None) -> dict:
    cfg = load_config(CONFIGS / f"{name}.yaml", list(overrides))
    planner = WorldModelPlanner(build_model(cfg.model), cfg, cem, window=21)
    eps = episodes(n=envs, T=observed, size=64, seed=0)
    hist = History(21)
    obs = lambda t: {k: eps[k][:, t] for k in ("rgb", "depth", "mask")}  # noqa: E731
    hist.reset(planner.images(obs(0)))
    for t in range(1, observed):
        hist.append(eps["action"][:, t - 1], planner.images(obs(t)))
    img, act, first = hist.arrays()
    masks = jnp.asarray(eps["mask"][:, -1])
    t0 = time.perf_counter()
    planner.plan(img, act, first, masks, jax.random.key(0))
    compile_s = time.perf_counter() - t0
    warmup = (0 if jax.default_backend() == "cpu" else 10) if warmup is None else warmup  # as in worldmodel.py
    for i in range(warmup):
        planner.plan(img, act, first, masks, jax.random.key(1000 + i))
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        planner.plan(img, act, first, masks, jax.random.key(i + 1))
        times.append(time.perf_counter() - t0)
    if profile:  # one more step under XLA's profiler (a Perfetto trace: per-op device time)
        with jax.profiler.trace(f"{profile}/{name}-{envs}", create_perfetto_trace=True):
            planner.plan(img, act, first, masks, jax.random.key(repeats + 1))
    step_ms = 1e3 * float(np.median(times))
    return {"bench": "plan", "model": name, "envs": envs, "population": cem.population,
            "iterations": cem.iterations, "horizon": cem.horizon, "unroll": cem.unroll, "observed_steps": observed,
            "compile_s": round(compile_s, 2), "step_ms_median": round(step_ms, 2),
            "ms_per_action": round(step_ms / envs, 2), "repeats": repeats, "warmup": warmup, "device": _device(),
            "compute_dtype": cfg.model.compute_dtype, "activation_dtype": cfg.model.activation_dtype,
            "xla_flags": os.environ.get("XLA_FLAGS", "")}


def bench_live(agent_names, episodes_n: int, steps: int, cem: CEMConfig, resolution: int,
               overrides=()) -> list[dict]:
    # Here, not at the top: timing the planner alone needs no simulator (nor warp).
    from planners.agents import MPCAgent, OracleAgent, ScriptedAgent
    from planners.evaluate import run_episodes
    from simcloth import make_env, policies

    garment = {} if resolution == 64 else {"garment_params": {"resolution": resolution}}
    env = make_env("towel", num_envs=episodes_n, init="crumpled", **garment)
    t0 = time.perf_counter()
    state = env.reset(jax.random.key(0))
    reset_s = time.perf_counter() - t0
    out = []
    for name in agent_names:
        if name in ("rssm", "tssm"):
            cfg = load_config(CONFIGS / f"{name}.yaml", list(overrides))
            agent = MPCAgent.from_model(name, build_model(cfg.model), cfg, cem, steps + 1)
        elif name == "oracle":
            agent = OracleAgent(env)
        else:
            agent = ScriptedAgent(name, env, policies.random_action)
        t0 = time.perf_counter()
        rec = run_episodes(env, agent, state, steps, jax.random.key(1), progress=False)
        wall = time.perf_counter() - t0
        out.append({"bench": "live", "agent": name, "episodes": episodes_n, "steps": steps,
                    "resolution": resolution, "reset_s": round(reset_s, 2), "wall_s": round(wall, 2),
                    "plan_ms_per_action_median": round(float(np.median(rec["plan_ms"])), 2),
                    "final_nc": round(float(rec["nc"][:, -1].mean()), 3), "device": _device(),
                    "compute_dtype": getattr(agent, "compute_dtype", None)})
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", nargs="+", default=["rssm", "tssm"])
    p.add_argument("--envs", type=int, nargs="+", default=[1])
    p.add_argument("--population", type=int, default=5000)
    p.add_argument("--iterations", type=int, default=100)
    p.add_argument("--horizon", type=int, default=1)
    p.add_argument("--unroll", type=int, default=1, help="CEM iterations per compiled loop trip (cem.unroll)")
    p.add_argument("--observed", type=int, default=10, help="observed history length when planning")
    p.add_argument("--repeats", type=int, default=5, help="timed planning steps (the median is reported)")
    p.add_argument("--warmup", type=int, default=None,
                   help="untimed planning steps after compiling (default: 10 on an accelerator, 0 on the CPU)")
    p.add_argument("--live", action="store_true", help="time a live evaluation instead")
    p.add_argument("--agents", nargs="+", default=["random", "oracle", "rssm", "tssm"])
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--resolution", type=int, default=64, help="towel particles per side (live)")
    p.add_argument("--profile", metavar="DIR", help="also trace one planning step into DIR (jax.profiler)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="world-model config override, e.g. model.compute_dtype=bfloat16")
    args = p.parse_args()
    cem = CEMConfig(population=args.population, iterations=args.iterations, horizon=args.horizon,
                    unroll=args.unroll)
    if args.live:
        for row in bench_live(args.agents, args.episodes, args.steps, cem, args.resolution, args.set):
            print(json.dumps(row), flush=True)
        return
    for name in args.models:
        for envs in args.envs:
            print(json.dumps(bench_plan(name, envs, cem, args.observed, args.repeats, args.set,
                                        args.profile, args.warmup)), flush=True)


if __name__ == "__main__":
    reexec_with_huge_pages()  # as the command lines do (clothwm/hugepages.py)
    main()
