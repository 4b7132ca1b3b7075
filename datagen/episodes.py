"""The simcloth segment producer: runs the episodes of one segment in the simulator with the policy mix.

Episode j of the dataset is drawn only from its own seed (``cfg.episode_seed(j)``): the garment kind, whether it
starts flat, its policy, the simulator's reset key and the policy's random numbers. Episodes of one garment kind
in a segment run as one batch; simcloth's batches equal their envs stepped alone, so a segment's bytes do not
depend on how episodes are grouped. Alignment: observation t and ``action[t]`` lead to observation t+1 and
``reward[t]`` (docs/dataset.md).
"""

from __future__ import annotations

import functools

import jax
import numpy as np

from datagen.config import POLICIES, DatagenConfig


@functools.lru_cache(maxsize=8)
def _env(kind: str, num_envs: int, image_size: int, sim_items: tuple):
    import simcloth

    return simcloth.make_env(kind, num_envs=num_envs, image_size=image_size, **_thaw(sim_items))


def _freeze(d):
    return tuple(sorted((k, _freeze(v) if isinstance(v, dict) else v) for k, v in d.items()))


def _thaw(items):
    return {k: _thaw(v) if isinstance(v, tuple) and v and isinstance(v[0], tuple) else v for k, v in items}


def _plan_episode(cfg: DatagenConfig, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    kinds = cfg.garment_kinds
    weights = np.array([g.weight for g in cfg.garments])
    mix = cfg.policy.mix
    names = list(mix)
    return {
        "garment": int(rng.choice(len(kinds), p=weights / weights.sum())),
        "flat": bool(rng.random() < cfg.flat_fraction),
        "policy": names[int(rng.choice(len(names), p=np.array([mix[n] for n in names]) / sum(mix.values())))],
        "rng": rng,
    }


def _act(env, state, policy: str, rng, cfg: DatagenConfig, e: int, fold_mode: list, expert) -> tuple:
    """Env e's action under its episode policy: (action (4,), name of the policy that chose it)."""
    from simcloth import policies as P

    pc = cfg.policy
    nc = float(state.metrics["nc"][e])
    if policy == "mixed":
        policy = ("random", "random_on_mask", "corner_biased", "noisy_oracle")[int(rng.integers(4))]
    if policy == "flatten_then_fold":
        fold_mode[e] = fold_mode[e] or nc >= pc.fold_start_nc
        policy = "fold" if fold_mode[e] else "oracle"
    noise = {"noisy_oracle": pc.noisy_oracle_std, "oracle_sim2real_noise": pc.sim2real_std}.get(policy, 0.0)
    if policy in ("oracle", "noisy_oracle", "oracle_sim2real_noise"):
        if nc >= pc.oracle_stop_nc:
            a = np.zeros(4, np.float32)  # flat: a null action (pick and place the same table point)
        else:
            a = P.oracle_action(env, state, e, rng, noise=noise, expert=expert)
    else:
        fn = {"random": P.random_action, "random_on_mask": P.random_on_mask_action,
              "corner_biased": P.corner_biased_action, "fold": P.random_fold_action}[policy]
        a = fn(env, state, e, rng)
    return a, ("flatten_then_fold" if policy == "fold" else policy)


def produce_segment(cfg: DatagenConfig, index: int) -> dict[str, np.ndarray]:
    """All fields of the episodes of segment ``index`` (leading dim = episodes), see docs/dataset.md."""
    from simcloth import policies as P

    seeds = cfg.episode_seeds(index)
    plans = [_plan_episode(cfg, int(s)) for s in seeds]
    n, t = len(seeds), cfg.observations
    out: dict[str, list] = {k: [None] * n for k in ("rgb", "depth", "mask", "goal_rgb", "goal_mask", "action",
                                                    "reward", "nc", "coverage", "ni", "success", "policy")}
    if cfg.store_particles:
        out["particles"] = [None] * n
    params = [None] * n
    sim = _freeze(cfg.sim)
    for g, kind in enumerate(cfg.garment_kinds):
        members = [i for i, p in enumerate(plans) if p["garment"] == g]
        if not members:
            continue
        env = _env(kind, len(members), cfg.image_size, sim)
        keys = jax.numpy.stack([jax.random.key(int(seeds[i])) for i in members])
        state = env.reset(keys, flat=np.array([plans[i]["flat"] for i in members]))
        frames = {k: [] for k in ("rgb", "depth", "mask", "nc", "coverage", "ni", "success")}
        positions, actions, rewards, chosen = [], [], [], []
        fold_mode = [False] * len(members)

        def record(s):
            for k in frames:
                frames[k].append(np.asarray(s.obs[k] if k in s.obs else s.metrics[k]))
            if cfg.store_particles:
                positions.append(np.asarray(s.x))

        record(state)
        for _ in range(cfg.episode_steps):
            expert = np.asarray(P.flatten_action(env, state))
            acts, names = zip(*(_act(env, state, plans[i]["policy"], plans[i]["rng"], cfg, e, fold_mode, expert)
                                for e, i in enumerate(members)))
            a = np.stack(acts).astype(np.float32)
            state = env.step(state, a)
            actions.append(a)
            rewards.append(np.asarray(state.metrics["reward"]))
            chosen.append([POLICIES.index(nm) for nm in names])
            record(state)
        for e, i in enumerate(members):
            for k in frames:
                out[k][i] = np.stack([f[e] for f in frames[k]])
            out["goal_rgb"][i] = np.asarray(state.goal["rgb"][e])
            out["goal_mask"][i] = np.asarray(state.goal["mask"][e])
            out["action"][i] = np.stack([a[e] for a in actions])
            out["reward"][i] = np.stack([r[e] for r in rewards])
            out["policy"][i] = np.array([c[e] for c in chosen], np.int8)
            if cfg.store_particles:
                out["particles"][i] = np.stack([p[e] for p in positions])
            params[i] = {"kind": kind, **{k: float(v) for k, v in env.mesh.params.items()},
                         "scale": float(state.params["scale"][e])}
    arrays = {k: np.stack(v) for k, v in out.items()}
    arrays["success"] = arrays["success"].astype(bool)
    arrays["terminal"] = np.zeros((n, t), bool)
    arrays["terminal"][:, -1] = True
    arrays["garment"] = np.array([p["garment"] for p in plans], np.int8)
    arrays["seed"] = seeds.astype(np.int64)
    arrays["garment_params"] = params
    return arrays
