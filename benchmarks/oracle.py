"""Scripted-policy quality: how fast the oracle flattens seeded crumpled towels, against the random policy.

Resets ``--episodes`` seeded crumpled towels per policy (seeds ``--seed`` .. ``--seed + episodes - 1``; every
policy sees the same towels) and runs each policy for ``--steps`` actions, each policy as one batched simulation
of ``--episodes`` envs. Prints one JSON object per policy: the fraction of episodes that reach
NC >= ``--threshold`` within the actions, the mean final NC, the mean of each episode's max NC, and the mean
number of actions to reach the threshold (over the episodes that reach it). Example:

    python benchmarks/oracle.py --episodes 16 --resolution 16
    python benchmarks/oracle.py --episodes 8 --resolution 32 --policies oracle

The oracle acts as in datagen: a null action once NC >= ``--stop-nc`` (datagen's ``oracle_stop_nc``).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from clothwm.hugepages import reexec_with_huge_pages  # noqa: E402
import simcloth  # noqa: E402
from simcloth import policies as P  # noqa: E402

POLICIES = ("oracle", "random")


def device_name() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}" if d.platform != "cpu" else f"cpu:{platform.machine()}"


def run_episodes(env, policy: str, seeds: list[int], steps: int, stop_nc: float = 0.99,
                 noise: float = 0.0) -> np.ndarray:
    """NC (len(seeds), steps + 1) of ``policy`` on the towels of ``seeds``, one batched simulation.

    Env i is reset from ``jax.random.key(seeds[i])`` (``env.num_envs == len(seeds)``) and the policy draws from
    ``np.random.default_rng(seeds[i])``.
    """
    assert env.num_envs == len(seeds), (env.num_envs, len(seeds))
    rngs = [np.random.default_rng(s) for s in seeds]
    state = env.reset(jax.numpy.stack([jax.random.key(s) for s in seeds]))
    nc = [np.asarray(state.metrics["nc"])]
    for _ in range(steps):
        if policy == "random":
            acts = [P.random_action(env, state, e, rngs[e]) for e in range(env.num_envs)]
        else:
            expert = np.asarray(P.flatten_action(env, state))
            acts = [np.zeros(4, np.float32) if nc[-1][e] >= stop_nc  # flat: the null action, as datagen's oracle
                    else P.oracle_action(env, state, e, rngs[e], noise=noise, expert=expert)
                    for e in range(env.num_envs)]
        state = env.step(state, np.stack(acts))
        nc.append(np.asarray(state.metrics["nc"]))
    return np.stack(nc, 1)


def summarize(nc: np.ndarray, threshold: float) -> dict:
    """Per-policy statistics of NC curves (episodes, steps + 1)."""
    reached = nc[:, 1:] >= threshold
    hit = reached.any(axis=1)
    first = np.argmax(reached, axis=1) + 1  # actions taken when the threshold was first reached
    return {
        "success_rate": float(hit.mean()),
        "mean_final_nc": float(nc[:, -1].mean()),
        "mean_max_nc": float(nc[:, 1:].max(axis=1).mean()),
        "mean_actions_to_threshold": float(first[hit].mean()) if hit.any() else None,
        "mean_initial_nc": float(nc[:, 0].mean()),
        "final_nc": [round(float(v), 4) for v in nc[:, -1]],
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=16, help="seeded towels per policy")
    p.add_argument("--resolution", type=int, default=16, help="towel particles per side")
    p.add_argument("--steps", type=int, default=20, help="actions per episode")
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--threshold", type=float, default=0.95, help="NC to reach")
    p.add_argument("--stop-nc", type=float, default=0.99, help="the oracle's null action from this NC on")
    p.add_argument("--noise", type=float, default=0.0, help="oracle action noise std")
    p.add_argument("--policies", nargs="+", default=list(POLICIES), choices=POLICIES)
    args = p.parse_args(argv)
    seeds = list(range(args.seed, args.seed + args.episodes))
    env = simcloth.make_env("towel", num_envs=len(seeds), garment_params={"resolution": args.resolution})
    for name in args.policies:
        t0 = time.perf_counter()
        nc = run_episodes(env, name, seeds, args.steps, args.stop_nc, args.noise)
        row = {"bench": "oracle", "policy": name, "device": device_name(), "garment": f"towel{args.resolution}",
               "episodes": args.episodes, "steps": args.steps, "threshold": args.threshold, "seed": args.seed,
               **summarize(nc, args.threshold), "wall_s": round(time.perf_counter() - t0, 1)}
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    reexec_with_huge_pages()  # as the command lines do (clothwm/hugepages.py)
    main()
