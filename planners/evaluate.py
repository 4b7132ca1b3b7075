"""Live closed-loop evaluation: every agent runs the same fixed eval sets in the simulator, one env per episode.

Writes, under the output directory::

    evalset-<set>.json              the initial states (key data, initial NC, tier)
    records/<set>/<agent>.npz       per-episode actions, metrics at every observation, planning times (MPC: +
                                    the imagined next observation and predicted reward of every action)
    records/<set>/<agent>.json      what produced the record (agent spec, checkpoint step, config fingerprint)
    records/<set>/<agent>.film.npz  the video episodes' cloth and jaw poses during the run (first set only)
    results.json / .csv / .md       per agent and set: final and max-so-far NC, NI, IoU, success, ms/action
    nc_per_step.png                 mean NC per step, all agents
    videos/<agent>-<set>-ep<i>.mp4  real episode (pick -> place arrows, NC) beside the imagined next observation

Rerunning the same command reuses every record whose producer is unchanged.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from clothwm.config import to_dict
from planners import report
from planners.agents import MPCAgent, check_spec, make_agent
from planners.config import EvalConfig
from planners.evalset import build_set, env_for, set_keys
from planners.film import Film

METRICS = ("nc", "ni", "iou", "coverage", "success", "reward", "keypoints_visible")


def observation(state) -> dict:
    return {**state.obs, "state": state}


def run_episodes(env, agent, state, steps: int, key, desc: str = "", progress: bool = True,
                 film: Film | None = None) -> dict:
    """Run ``agent`` for ``steps`` actions from the batched ``state``; the per-episode record (NumPy arrays).

    With ``film``, the poses of its episodes are recorded into it along the way (same physics as without).
    """
    obs = observation(state)
    agent.reset(obs)
    hist = {m: [np.asarray(state.metrics[m])] for m in METRICS}
    actions, plan_s, imagined, predicted = [], [], [], []
    if film is not None:
        film.start(state)
    for t in tqdm(range(steps), desc=desc, unit="step", disable=not progress, leave=False):
        t0 = time.perf_counter()
        a, info = agent.act(obs, jax.random.fold_in(key, t))
        a = np.asarray(a, np.float32)
        plan_s.append(time.perf_counter() - t0)
        if film is None:
            state = env.step(state, a)
        else:
            state = film.step(env, state, a)
        obs = observation(state)
        actions.append(a)
        if "imagined" in info:
            imagined.append(info["imagined"])
        if "predicted_reward" in info:
            predicted.append(np.asarray(info["predicted_reward"], np.float32))
        for m in METRICS:
            hist[m].append(np.asarray(state.metrics[m]))
    rec = {m: np.stack(v, 1) for m, v in hist.items()}
    rec["actions"] = np.stack(actions, 1)
    rec["plan_ms"] = np.asarray(plan_s) * 1e3 / env.num_envs  # per action: batch time shared by its envs
    if imagined:
        rec["imagined"] = np.stack(imagined, 1)
    if predicted:  # (E, T): the model's reward for each chosen action, beside the realised rec["reward"][:, 1:]
        rec["predicted_reward"] = np.stack(predicted, 1)
    return rec


def record_producer(cfg: EvalConfig, agent, **source) -> dict:
    """What a record depends on: the agent (with its checkpoint and planner) and ``source``, what it was run on."""
    out = {"agent": agent.name, **source, "steps": cfg.steps}
    if isinstance(agent, MPCAgent):
        out.update(checkpoint=str(Path(agent.checkpoint).absolute()), checkpoint_step=agent.step,
                   cem=to_dict(cfg.cem), compute_dtype=agent.compute_dtype)
        if agent.activation_dtype != "float32":  # named only when set, so older records stay reusable
            out["activation_dtype"] = agent.activation_dtype
    return out


def reusable_record(path: Path, producer: dict):
    """The record at ``path`` if the same ``producer`` wrote it, else None."""
    meta = path.with_suffix(".json")
    if not (path.exists() and meta.exists()):
        return None
    if json.loads(meta.read_text()).get("producer") != producer:
        return None
    return report.load_record(path)


def save_record(path: Path, rec: dict, producer: dict, **meta) -> None:
    """``rec`` to ``path`` (atomically) and its producer with ``meta`` beside it, as <name>.json."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **rec)
    tmp.replace(path)
    path.with_suffix(".json").write_text(json.dumps({"producer": producer, **meta}, indent=1))


def agent_names(specs) -> list[str]:
    names = [check_spec(s) for s in specs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"agent names must be unique, repeated: {', '.join(dup)}")
    return names


def evaluate(cfg: EvalConfig, agents: list[str], out, progress: bool = True, videos: bool = True,
             log=print) -> dict:
    """Run every agent on every eval set (reusing finished records); write results, plot and videos."""
    out = Path(out)
    names = agent_names(agents)
    window = cfg.steps + 1
    results: dict[str, dict] = {}
    curves: dict[str, dict] = {}
    pairs: dict[str, list[dict]] = {}
    for si, s in enumerate(cfg.sets):
        evalset = build_set(cfg, si, out / f"evalset-{s.name}.json", log=log)
        env = env_for(cfg, si, len(evalset["keys"]))
        state0 = None
        results[s.name], curves[s.name], recs = {}, {}, {}
        for spec, name in zip(agents, names):
            agent = make_agent(spec, env, cfg.cem, window, cfg.precision)
            made_by = record_producer(cfg, agent, evalset=evalset["fingerprint"])
            path = out / "records" / s.name / f"{name}.npz"
            rec = reusable_record(path, made_by)
            if rec is None:
                if state0 is None:
                    state0 = env.reset(set_keys(evalset))
                t0 = time.time()
                key = jax.random.fold_in(jax.random.key(cfg.seed), 1000 + si)
                film = Film(cfg.video.episodes, cfg.video.every) if videos and si == 0 else None
                rec = run_episodes(env, agent, state0, cfg.steps, key, desc=f"{s.name}/{name}", progress=progress,
                                   film=film)
                save_record(path, rec, made_by, tier=evalset["tier"], initial_nc=evalset["initial_nc"])
                if film is not None:
                    film.save(path.with_suffix(".film.npz"))
                log(f"  {s.name}/{name}: {len(evalset['keys'])} episodes x {cfg.steps} actions in "
                    f"{time.time() - t0:.0f} s, final NC {rec['nc'][:, -1].mean():.3f}")
            else:
                log(f"  {s.name}/{name}: reusing {path}")
            results[s.name][name] = report.summarise(rec, evalset["tier"])
            curves[s.name][name] = rec["nc"].mean(0)
            recs[name] = rec
        pairs[s.name] = report.paired(recs, seed=cfg.seed)
    files = report.write(results, curves, out, pairs)
    if videos:
        from planners.video import render_videos

        files += render_videos(cfg, out, names, reuse=True, log=log)
    for line in report.markdown(results, pairs).splitlines():
        log(line)
    log("wrote " + ", ".join(str(f) for f in files))
    return results
