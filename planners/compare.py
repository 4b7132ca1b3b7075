"""Compare agents across several live evaluations of the same eval sets, e.g. models trained from different seeds.

One training seed per model says little about a world model's ranking: ``planners compare EVAL [EVAL ...]``
takes the output folders of ``planners eval`` runs on the same initial states and reports, for every pair of agent
names present in all of them, the paired difference in each run and pooled over the runs. The pooled interval is
a crossed bootstrap: runs and episodes are resampled independently, both with replacement, because the episodes
(initial states) are shared by every run while the runs (training seeds) vary the models. With few runs its
run-level part is coarse (3 runs allow 10 distinct resamples), so the per-run differences are listed beside it.

Writes ``compare.json`` and ``compare.md`` under ``--out``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from planners.report import PAIRED_METRICS, bootstrap_means, load_record


def _sets(run: Path) -> dict[str, str]:
    """Eval-set name -> fingerprint of one eval folder."""
    sets = {p.name[len("evalset-"):-len(".json")]: json.loads(p.read_text())["fingerprint"]
            for p in sorted(run.glob("evalset-*.json"))}
    if not sets:
        raise FileNotFoundError(f"{run} holds no evalset-*.json: not the output folder of `planners eval`")
    return sets


def _agents(run: Path, set_name: str) -> list[str]:
    """Agent names with a record in ``run`` for ``set_name``, in the order of its results.json when present."""
    # <agent>.npz only: not the films (<agent>.film.npz) nor a save cut short (<agent>.tmp.npz)
    have = {p.stem for p in (run / "records" / set_name).glob("*.npz") if p.name.count(".") == 1}
    res = run / "results.json"
    order = list(json.loads(res.read_text()).get(set_name, {})) if res.exists() else []
    return [a for a in order if a in have] + sorted(have - set(order))


def compare(runs: list, agents: list[str] | None = None, resamples: int = 10_000, seed: int = 0) -> dict:
    """Per-run and pooled paired differences between the agents that every eval folder in ``runs`` holds."""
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
        if agents:
            missing = [a for a in agents if a not in common]
            if missing:
                raise ValueError(f"agent(s) {', '.join(missing)} lack a record for set '{set_name}' in some "
                                 f"folder; every folder holds: {', '.join(common) or 'none in common'}")
            common = list(agents)
        recs = {a: [load_record(r / "records" / set_name / f"{a}.npz") for r in runs] for a in common}
        shapes = {(a, str(r)): rec["nc"].shape for a in common for r, rec in zip(runs, recs[a])}
        if len(set(shapes.values())) > 1:
            raise ValueError(f"set '{set_name}': the records differ in episodes x steps: "
                             + ", ".join(f"{a} in {r}: {s}" for (a, r), s in shapes.items()))
        rows = []
        for j, a in enumerate(common):
            for b in common[:j]:
                row = {"agent": a, "baseline": b}
                for key, value in PAIRED_METRICS.items():
                    d = np.stack([value(ra) - value(rb) for ra, rb in zip(recs[a], recs[b])])  # (runs, episodes)
                    lo, hi = np.percentile(bootstrap_means(d, resamples, seed), [2.5, 97.5])
                    row[key] = {"per_run": [float(x) for x in d.mean(1)], "diff": float(d.mean()),
                                "ci95": [float(lo), float(hi)], "runs_higher": int((d.mean(1) > 0).sum())}
                rows.append(row)
        means = {a: {key: [float(value(r).mean()) for r in recs[a]] for key, value in PAIRED_METRICS.items()}
                 for a in common}
        out["sets"][set_name] = {"agents": means, "paired": rows}
    if not out["sets"]:
        raise ValueError("the eval folders share no eval set")
    return out


def markdown(result: dict) -> str:
    n = len(result["runs"])
    lines = ["Runs: " + ", ".join(f"{i + 1} = `{r}`" for i, r in enumerate(result["runs"])), ""]
    for set_name, s in result["sets"].items():
        lines += [f"**{set_name}: mean NC per run**", "",
                  "| agent | final, per run | final, mean ± sd | max-so-far, per run | max-so-far, mean ± sd |",
                  "|---|---|---|---|---|"]
        for a, m in s["agents"].items():
            f, x = np.array(m["nc_final"]), np.array(m["nc_max"])
            lines.append(f"| {a} | {' / '.join(f'{v:.3f}' for v in f)} | {f.mean():.3f} ± {f.std(ddof=1):.3f} | "
                         f"{' / '.join(f'{v:.3f}' for v in x)} | {x.mean():.3f} ± {x.std(ddof=1):.3f} |")
        lines += ["", f"**{set_name}: paired differences over {n} runs** (crossed bootstrap over runs and "
                  "episodes, 95 %)", "",
                  "| agent − baseline | NC final, per run | pooled | 95 % interval | runs higher | "
                  "NC max, per run | pooled | 95 % interval | runs higher |", "|---|---|---|---|---|---|---|---|---|"]
        for r in s["paired"]:
            cells = []
            for key in ("nc_final", "nc_max"):
                v = r[key]
                cells += [" / ".join(f"{x:+.3f}" for x in v["per_run"]), f"{v['diff']:+.3f}",
                          f"[{v['ci95'][0]:+.3f}, {v['ci95'][1]:+.3f}]", f"{v['runs_higher']}/{n}"]
            lines.append(f"| {r['agent']} − {r['baseline']} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def write(result: dict, out) -> list[Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "compare.json", out / "compare.md"]
    files[0].write_text(json.dumps(result, indent=1))
    files[1].write_text(markdown(result))
    return files
