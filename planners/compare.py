"""Compare agents across several live evaluations of the same eval sets, e.g. models trained from different seeds.

One training seed per model says little about a world model's ranking: ``planners compare EVAL [EVAL ...]``
takes the output folders of ``planners eval`` runs on the same initial states and reports, for every pair of agent
names present in all of them, the paired difference in each run and pooled over the runs. The pooled interval is
a crossed bootstrap: runs and episodes are resampled independently, both with replacement, because the episodes
(initial states) are shared by every run while the runs (training seeds) vary the models. With few runs its
run-level part is coarse (3 runs allow 10 distinct resamples), so the per-run differences are listed beside it.
Folders that also hold ``--replay`` records of the same recorded states (``records/replay-<split>/``) are pooled
the same way on the replayed protocol's mean NC change per episode, overall and per tier of the NC the recorded
states start from.

Writes ``compare.json`` and ``compare.md`` under ``--out``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from planners.config import EvalConfig
from planners.report import (PAIRED_METRICS, PLAN_METRICS, REPLAY_METRICS, STEP_METRICS, bootstrap_means,
                             load_record, replay_by_tier, replay_tier_markdown)
from simcloth.metrics import FLAT_NC

LABELS = {"nc_final": "NC final", "nc_max": "NC max-so-far", "delta": "replayed ΔNC",
          "flat_share": "share of actions from flat cloth",
          "delta_unflat": "ΔNC per action from cloth not flat", "delta_flat": "ΔNC per action from flat cloth",
          "flat_lost": "share of actions from flat cloth that undo it",
          "predicted_unflat": "predicted reward from cloth not flat",
          "realised_unflat": "realised reward from cloth not flat",
          "predicted_flat": "predicted reward from flat cloth", "realised_flat": "realised reward from flat cloth"}


def _sets(run: Path) -> dict[str, str | None]:
    """Eval-set name -> fingerprint of one eval folder, and replay-<split> -> None for its replay records (whose
    recorded states are compared instead)."""
    sets = {p.name[len("evalset-"):-len(".json")]: json.loads(p.read_text())["fingerprint"]
            for p in sorted(run.glob("evalset-*.json"))}
    sets.update({p.name: None for p in sorted((run / "records").glob("replay-*")) if p.is_dir()})
    if not sets:
        raise FileNotFoundError(f"{run} holds no evalset-*.json nor replay records: not the output folder of "
                                "`planners eval`")
    return sets


def _agents(run: Path, set_name: str) -> list[str]:
    """Agent names with a record in ``run`` for ``set_name``, in the order of its results (or replay) JSON."""
    # <agent>.npz only: not the films (<agent>.film.npz) nor a save cut short (<agent>.tmp.npz)
    have = {p.stem for p in (run / "records" / set_name).glob("*.npz") if p.name.count(".") == 1}
    replay = set_name.startswith("replay-")
    res = run / (f"{set_name}.json" if replay else "results.json")
    table = json.loads(res.read_text()) if res.exists() else {}
    order = list(table.get("rows", {}) if replay else table.get(set_name, {}))
    return [a for a in order if a in have] + sorted(have - set(order))


def _tiers(run: Path, set_name: str) -> tuple[float, ...]:
    """The initial-NC tier boundaries a replay's table used (its JSON), else the eval config's default."""
    res = run / f"{set_name}.json"
    table = json.loads(res.read_text()) if res.exists() else {}
    return tuple(table.get("tiers", EvalConfig().tiers))


def _per_run(recs: list[dict], table: dict) -> dict[str, list[float]]:
    """Each metric of ``table`` (name -> function of a record) for each run's record."""
    return {key: [value(r) for r in recs] for key, value in table.items()}


def compare(runs: list, agents: list[str] | None = None, resamples: int = 10_000, seed: int = 0) -> dict:
    """Per-run and pooled paired differences between the agents that every eval folder in ``runs`` holds (or
    ``agents``, which every live set must hold; a replay compares those of them it holds)."""
    runs = [Path(r) for r in runs]
    if len(runs) < 2:
        raise ValueError("compare needs at least two eval folders")
    sets = [_sets(r) for r in runs]
    out = {"runs": [str(r) for r in runs], "resamples": resamples, "sets": {}}
    for set_name, fingerprint in sets[0].items():
        for r, s in zip(runs[1:], sets[1:]):
            if s.get(set_name, fingerprint) != fingerprint:
                raise ValueError(f"eval set '{set_name}' of {r} differs from that of {runs[0]}: "
                                 "compare only runs of the same eval config")
        if not all(set_name in s for s in sets):
            continue
        held = [set(_agents(r, set_name)) for r in runs[1:]]
        common = [a for a in _agents(runs[0], set_name) if all(a in h for h in held)]
        replay = fingerprint is None
        if agents and replay:  # a replay need not hold every agent of the live sets
            common = [a for a in agents if a in common]
        elif agents:
            missing = [a for a in agents if a not in common]
            if missing:
                raise ValueError(f"agent(s) {', '.join(missing)} lack a record for set '{set_name}' in some "
                                 f"folder; every folder holds: {', '.join(common) or 'none in common'}")
            common = list(agents)
        if not common:
            continue
        recs = {a: [load_record(r / "records" / set_name / f"{a}.npz") for r in runs] for a in common}
        metrics = REPLAY_METRICS if replay else PAIRED_METRICS
        field = "nc_before" if replay else "nc"
        shapes = {(a, str(r)): rec[field].shape for a in common for r, rec in zip(runs, recs[a])}
        if len(set(shapes.values())) > 1:
            raise ValueError(f"set '{set_name}': the records differ in episodes x steps: "
                             + ", ".join(f"{a} in {r}: {s}" for (a, r), s in shapes.items()))
        if replay and not all(np.array_equal(rec["nc_before"], recs[common[0]][0]["nc_before"])
                              for a in common for rec in recs[a]):
            raise ValueError(f"'{set_name}': the folders replayed different recorded states: compare only replays "
                             "of the same dataset split")
        rows = []
        for j, a in enumerate(common):
            for b in common[:j]:
                row = {"agent": a, "baseline": b}
                for key, value in metrics.items():
                    d = np.stack([value(ra) - value(rb) for ra, rb in zip(recs[a], recs[b])])  # (runs, episodes)
                    lo, hi = np.percentile(bootstrap_means(d, resamples, seed), [2.5, 97.5])
                    row[key] = {"per_run": [float(x) for x in d.mean(1)], "diff": float(d.mean()),
                                "ci95": [float(lo), float(hi)], "runs_higher": int((d.mean(1) > 0).sum())}
                rows.append(row)
        means = {a: {key: [float(value(r).mean()) for r in recs[a]] for key, value in metrics.items()}
                 for a in common}
        out["sets"][set_name] = entry = {"agents": means, "paired": rows}
        if replay:  # the same by the NC the recorded states start from
            deltas = {a: np.stack([r["nc_after"] - r["nc_before"] for r in recs[a]]) for a in common}
            entry["by_tier"] = replay_by_tier(deltas, recs[common[0]][0]["nc_before"], _tiers(runs[0], set_name),
                                              resamples, seed)
        else:  # the split into flattening and keeping (unpaired: see STEP_METRICS)
            for a in common:
                means[a].update(_per_run(recs[a], STEP_METRICS))
            entry["planned"] = {a: _per_run(recs[a], PLAN_METRICS) for a in common
                                if all("predicted_reward" in r for r in recs[a])}
    if not out["sets"]:
        raise ValueError("the eval folders share no eval set")
    return out


def markdown(result: dict) -> str:
    n = len(result["runs"])
    lines = ["Runs: " + ", ".join(f"{i + 1} = `{r}`" for i, r in enumerate(result["runs"])), ""]
    for set_name, s in result["sets"].items():
        every = list(next(iter(s["agents"].values())))
        keys = [k for k in every if k not in STEP_METRICS]
        labels = [LABELS[k] for k in keys]
        lines += _means_table(f"**{set_name}: mean per run**", s["agents"], keys)
        if len(keys) < len(every):
            lines += [""] + _means_table(f"**{set_name}: flattening and keeping, per run** (the agents' own "
                                         f"actions, not paired; flat: NC > {FLAT_NC})", s["agents"],
                                         [k for k in every if k in STEP_METRICS])
        if s.get("planned"):
            lines += [""] + _means_table(f"**{set_name}: the world model's reward for the actions it chose, and the "
                                         "simulator's, per run**", s["planned"], list(PLAN_METRICS))
        lines += ["", f"**{set_name}: paired differences over {n} runs** (crossed bootstrap over runs and "
                  "episodes, 95 %)", "",
                  "| agent − baseline | " + " | ".join(f"{x}, per run | pooled | 95 % interval | runs higher"
                                                      for x in labels) + " |",
                  "|---" * (1 + 4 * len(keys)) + "|"]
        for r in s["paired"]:
            cells = []
            for key in keys:
                v = r[key]
                cells += [" / ".join(f"{x:+.3f}" for x in v["per_run"]), f"{v['diff']:+.3f}",
                          f"[{v['ci95'][0]:+.3f}, {v['ci95'][1]:+.3f}]", f"{v['runs_higher']}/{n}"]
            lines.append(f"| {r['agent']} − {r['baseline']} | " + " | ".join(cells) + " |")
        lines.append("")
        if "by_tier" in s:
            lines += replay_tier_markdown(s["by_tier"], f"{set_name}: ") + [""]
    return "\n".join(lines)


def _means_table(title: str, agents: dict, keys: list[str]) -> list[str]:
    lines = [title, "", "| agent | " + " | ".join(f"{LABELS[k]}, per run | mean ± sd" for k in keys) + " |",
             "|---" * (1 + 2 * len(keys)) + "|"]
    for a, m in agents.items():
        cells = []
        for key in keys:
            f = np.array(m[key])
            cells += [" / ".join(f"{v:.3f}" for v in f), f"{f.mean():.3f} ± {f.std(ddof=1):.3f}"]
        lines.append(f"| {a} | " + " | ".join(cells) + " |")
    return lines


def write(result: dict, out) -> list[Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "compare.json", out / "compare.md"]
    files[0].write_text(json.dumps(result, indent=1))
    files[1].write_text(markdown(result))
    return files
