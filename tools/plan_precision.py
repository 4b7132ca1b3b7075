"""Does the planning precision change what the CEM chooses? One checkpoint, the same recorded histories and keys,
planned in float32, in bfloat16 (``compute_dtype``) and with bfloat16 activations as well (``activation_dtype``).
Every chosen action is scored by the float32 model (its predicted reward), beside the float32 plan's. One JSON
line per precision on stdout.

    python tools/plan_precision.py RUN DATASET [--split eval] [--episodes 8] [--steps 4]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from datagen.store import open_dataset  # noqa: E402
from planners.cem import CEMConfig  # noqa: E402
from planners.mpc import History, WorldModelPlanner  # noqa: E402
from worldmodel.checkpoint import load_model  # noqa: E402

PRECISIONS = {"float32": ("float32", "float32"), "bfloat16": ("bfloat16", "float32"),
              "bfloat16-activations": ("bfloat16", "bfloat16")}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run")
    p.add_argument("dataset")
    p.add_argument("--split", default="eval")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--steps", type=int, default=4, help="planning states per episode (steps 0..N-1)")
    p.add_argument("--population", type=int, default=5000)
    p.add_argument("--iterations", type=int, default=100)
    args = p.parse_args()
    ds = open_dataset(args.dataset)
    idx = ds.split(args.split)[: args.episodes]
    data = ds.load(["rgb", "depth", "mask", "action"], episodes=idx)
    cem = CEMConfig(population=args.population, iterations=args.iterations, action_limit=0.7)
    window = args.steps + 1
    ref_model = load_model(args.run)[0]
    obs = lambda t: {k: data[k][:, t] for k in ("rgb", "depth", "mask")}  # noqa: E731

    @jax.jit
    def score(images, actions, first, plan):  # the float32 model's predicted reward of each env's action
        _, ctx = ref_model.observe(images, actions, first)
        return ref_model.reward(ref_model.imagine(ctx, plan[:, None]))[:, 0]

    plans = {}
    for name, (compute, act) in PRECISIONS.items():
        model, cfg, _ = load_model(args.run, compute_dtype=compute, activation_dtype=act)
        planner = WorldModelPlanner(model, cfg, cem, window)
        hist = History(window)
        rows = []
        for t in range(args.steps):
            if t == 0:
                hist.reset(planner.images(obs(0)))
            else:
                hist.append(data["action"][:, t - 1], planner.images(obs(t)))
            img, actions, first = hist.arrays()
            plan = planner.plan(img, actions, first, jnp.asarray(data["mask"][:, t]), jax.random.key(t))
            rows.append((plan.actions, np.asarray(score(img, actions, first, jnp.asarray(plan.actions))),
                         plan.predicted_reward))
        chosen, f32_reward, own_reward = (np.stack(x) for x in zip(*rows))  # (steps, episodes, ...)
        plans[name] = chosen, f32_reward
        ref, ref_reward = plans["float32"]
        print(json.dumps({
            "precision": name, "compute_dtype": compute, "activation_dtype": act, "states": int(chosen.size // 4),
            "device": jax.devices()[0].device_kind,
            "float32_reward_of_choice": round(float(f32_reward.mean()), 4),
            "float32_reward_of_float32_choice": round(float(ref_reward.mean()), 4),
            "reward_shortfall_median": round(float(np.median(ref_reward - f32_reward)), 4),
            "own_minus_float32_prediction_rms": round(float(np.sqrt(np.mean((own_reward - f32_reward) ** 2))), 4),
            "distance_to_float32_choice_median": round(float(np.median(np.linalg.norm(chosen - ref, axis=-1))), 4),
        }), flush=True)


if __name__ == "__main__":
    main()
