"""Fixed eval sets: seeded crumpled initial states every agent faces, chosen by initial NC.

Candidate ``i`` of set ``s`` is the simulator reset from ``fold_in(fold_in(key(seed), s), i)``; the set stores the
chosen candidates' key data, so the same initial states come back from the keys alone (bit-identical on CPU).
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np

from clothwm.config import to_dict
from planners.config import EvalConfig, EvalSetConfig, tier_names
from simcloth import make_env


def env_for(cfg: EvalConfig, set_index: int, num_envs: int):
    garment = cfg.sets[set_index].garment or cfg.garment
    return make_env(garment, num_envs=num_envs, init="crumpled", **cfg.sim)


def candidate_keys(cfg: EvalConfig, set_index: int, n: int):
    base = jax.random.fold_in(jax.random.key(cfg.seed), set_index)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(np.arange(n))


def select(nc: np.ndarray, episodes: int, how: str) -> np.ndarray:
    """Indices of the chosen candidates (ascending initial NC)."""
    order = np.argsort(nc, kind="stable")
    if how == "hardest":
        return order[:episodes]
    ranks = np.unique(np.round(np.linspace(0, len(nc) - 1, episodes)).astype(int))
    return order[ranks]


def _fingerprint(cfg: EvalConfig, s: EvalSetConfig) -> dict:
    return {"garment": s.garment or cfg.garment, "seed": cfg.seed, "sim": to_dict(cfg.sim), "set": to_dict(s)}


def build_set(cfg: EvalConfig, set_index: int, path: Path | None = None, log=print) -> dict:
    """The eval set (cached as JSON at ``path``): key data, initial NC and tier of every episode."""
    s = cfg.sets[set_index]
    fp = _fingerprint(cfg, s)
    if path is not None and path.exists():
        cached = json.loads(path.read_text())
        if cached.get("fingerprint") == fp:
            return cached
    log(f"eval set {s.name!r}: resetting {s.candidates} seeded {fp['garment']} candidates ...")
    env = env_for(cfg, set_index, s.candidates)
    keys = candidate_keys(cfg, set_index, s.candidates)
    state = env.reset(keys)
    nc = np.asarray(state.metrics["nc"], np.float64)
    chosen = select(nc, s.episodes, s.select)
    names = tier_names(cfg.tiers)
    tiers = np.searchsorted(np.asarray(cfg.tiers), nc[chosen], side="right")
    data = np.asarray(jax.random.key_data(keys))
    out = {
        "fingerprint": fp,
        "name": s.name,
        "candidates": chosen.tolist(),
        "keys": data[chosen].tolist(),
        "initial_nc": nc[chosen].round(4).tolist(),
        "tier": [names[t] for t in tiers],
    }
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(out, indent=1))
    return out


def set_keys(evalset: dict):
    return jax.random.wrap_key_data(np.asarray(evalset["keys"], np.uint32))
