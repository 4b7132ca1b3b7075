"""The dissertation's protocol made physical (its Table 5.5): act once from each recorded state of a dataset.

For every episode of a dataset split written with ``store_particles: true`` and every step t, the simulator is set
to the recorded particles (``ClothEnv.set_state``), the agent sees the recorded history o_0..o_t and a_0..a_{t-1}
and chooses an action, the simulator executes it once, and the NC after it is measured. The episode's parameters
(size, stiffness, colours) come back from its seed: the env is reset with the key datagen used.

Each agent's NC before and after its actions go to ``records/replay-<split>/<agent>.npz`` (reused on a rerun while
its producer is unchanged, as the live eval's records), which ``planners compare`` pools over training seeds.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from datagen.store import open_dataset
from planners import report
from planners.agents import MPCAgent, make_agent
from planners.config import EvalConfig
from planners.evaluate import agent_names, record_producer, reusable_record, save_record
from simcloth import make_env

FIELDS = ["rgb", "depth", "mask", "action", "nc", "coverage", "particles", "seed", "garment"]


def load_replay_data(dataset, split: str, episodes: int | None):
    ds = open_dataset(dataset)
    if "particles" not in ds.fields:
        raise ValueError(f"{dataset}: stored without particle positions; --replay needs a dataset generated with "
                         "store_particles: true")
    idx = ds.split(split)
    if episodes is not None:
        idx = idx[:episodes]
    if len(idx) == 0:
        raise ValueError(f"{dataset}: split {split!r} has no episodes")
    return ds, ds.load(FIELDS, episodes=idx)


def replay_agent(env, base, agent, data, key, progress: bool = True, desc: str = "") -> np.ndarray:
    """NC after the agent's action from every recorded state: (E, T)."""
    steps = data["action"].shape[1]
    obs_at = lambda t: {k: data[k][:, t] for k in ("rgb", "depth", "mask")}
    out = np.zeros((env.num_envs, steps), np.float32)
    for t in tqdm(range(steps), desc=desc, unit="state", disable=not progress, leave=False):
        state = env.set_state(base, data["particles"][:, t])
        obs = {**obs_at(t), "state": state}
        agent.reset(obs)
        if isinstance(agent, MPCAgent):
            images = [agent.planner.images(obs_at(k)) for k in range(t + 1)]
            actions = [np.zeros_like(data["action"][:, 0])] + [data["action"][:, k] for k in range(t)]
            agent.condition(images, actions)
        a, _ = agent.act(obs, jax.random.fold_in(key, t))
        out[:, t] = np.asarray(env.step(state, np.asarray(a, np.float32)).metrics["nc"])
    return out


def replay_evaluate(cfg: EvalConfig, agents: list[str], dataset, out, split: str = "eval",
                    episodes: int | None = None, progress: bool = True, log=print) -> dict:
    """Per agent: mean NC before and after its one action over all recorded states; writes replay-<split>.*"""
    names = agent_names(agents)
    ds, data = load_replay_data(dataset, split, episodes)
    dcfg = ds.manifest["config"]
    out = Path(out)
    groups = []  # per garment: its episodes, env and the envs' base state (parameters from the episode seeds)
    for g in np.unique(data["garment"]):
        sel = np.nonzero(data["garment"] == g)[0]
        part = {k: v[sel] for k, v in data.items()}
        env = make_env(ds.garments[int(g)], num_envs=len(sel), image_size=dcfg["image_size"], **dcfg["sim"])
        keys = jax.numpy.stack([jax.random.key(int(s)) for s in part["seed"]])
        base = env.reset(keys).replace(initial_coverage=jax.numpy.asarray(part["coverage"][:, 0]))
        groups.append((int(g), part, env, base))
        log(f"replay: {len(sel)} {ds.garments[int(g)]} episodes x {part['action'].shape[1]} recorded states")
    before = np.concatenate([part["nc"][:, :-1] for _, part, _, _ in groups])
    recorded = np.concatenate([part["nc"][:, 1:] for _, part, _, _ in groups])
    source = {"replay": {"dataset": str(Path(dataset).absolute()), "split": split, "episodes": len(before)},
              "seed": cfg.seed}
    after = {}
    for spec, name in zip(agents, names):
        def build(part, env):
            return make_agent(spec, env, cfg.cem, part["action"].shape[1] + 1, cfg.precision)

        first = build(groups[0][1], groups[0][2])  # the producer's agent; the other garments' only when run
        made_by = record_producer(cfg, first, **source)
        path = out / "records" / f"replay-{split}" / f"{name}.npz"
        rec = reusable_record(path, made_by)
        if rec is None:
            parts = []
            for i, (g, part, env, base) in enumerate(groups):
                agent = first if i == 0 else build(part, env)
                key = jax.random.fold_in(jax.random.key(cfg.seed), 2000 + g)
                parts.append(replay_agent(env, base, agent, part, key, progress, desc=f"replay/{name}"))
            rec = {"nc_before": before, "nc_after": np.concatenate(parts)}
            save_record(path, rec, made_by)
        else:
            log(f"  replay/{name}: reusing {path}")
        after[name] = rec["nc_after"]
    rows = {"dataset actions": _row(before, recorded)}
    rows.update({name: _row(before, after[name]) for name in names})
    # agents compared on the same recorded states; episodes resampled whole (its states are not independent)
    pairs = report.paired({n: {"nc_before": before, "nc_after": a} for n, a in after.items()}, seed=cfg.seed,
                          metrics=report.REPLAY_METRICS)
    deltas = {n: (a - before)[None] for n, a in {"dataset actions": recorded, **after}.items()}
    by_tier = report.replay_by_tier(deltas, before, cfg.tiers, seed=cfg.seed, unpaired=("dataset actions",))
    (out / f"replay-{split}.json").write_text(json.dumps({"dataset": str(dataset), "split": split,
                                                          "episodes": int(before.shape[0]), "rows": rows,
                                                          "paired": pairs, "tiers": list(cfg.tiers),
                                                          "by_tier": by_tier}, indent=1))
    md = ["| agent | states | NC before | NC after | mean ΔNC | improved |", "|---|---|---|---|---|---|"]
    md += [f"| {n} | {r['states']} | {r['nc_before']:.3f} | {r['nc_after']:.3f} | {r['delta']:+.3f} | "
           f"{r['improved']:.1%} |" for n, r in rows.items()]
    if pairs:
        md += ["", "| agent − baseline | mean ΔNC | 95 % interval (episodes resampled) | episodes higher |",
               "|---|---|---|---|"]
        md += [f"| {r['agent']} − {r['baseline']} | {r['delta']['diff']:+.3f} | [{r['delta']['ci95'][0]:+.3f}, "
               f"{r['delta']['ci95'][1]:+.3f}] | {r['delta']['higher']:.0%} |" for r in pairs]
    md += [""] + report.replay_tier_markdown(by_tier)
    (out / f"replay-{split}.md").write_text("\n".join(md) + "\n")
    for line in md:
        log(line)
    log(f"wrote {out / f'replay-{split}.json'}, {out / f'replay-{split}.md'}")
    return rows


def _row(before: np.ndarray, after: np.ndarray) -> dict:
    return {"states": int(before.size), "nc_before": float(before.mean()), "nc_after": float(after.mean()),
            "delta": float((after - before).mean()), "improved": float((after > before + 1e-3).mean())}
